"""The fused SAC update (:mod:`~sb3_causaldyna.common.fused_sac.update`) and the Adam kernel it steps
(:mod:`~sb3_causaldyna.common.fused_sac.adam`)."""

from sb3_causaldyna.common.fused_sac.adam import OPTIMIZER_IMPLS, AdamKernelStep, set_optimizer_impl
from sb3_causaldyna.common.fused_sac.update import fast_path_supported, fused_sac_train, sample_batches

__all__ = ["OPTIMIZER_IMPLS", "AdamKernelStep", "fast_path_supported", "fused_sac_train", "sample_batches", "set_optimizer_impl"]
