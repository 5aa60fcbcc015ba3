"""The real/model mix of SAC's batches: ``real_ratio`` of every batch from the real buffer, the rest from the model buffer."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_causaldyna.common.model_buffer import ModelReplayBuffer
from sb3_causaldyna.common.samples import concat_samples, split_samples


class MixedReplayView:
    """Stands in for ``replay_buffer`` during ``SAC.train``: each ``sample(batch_size)`` draws
    ``round(real_ratio * batch_size)`` real and the rest model transitions, concatenated (real rows
    first). Every other attribute is the real buffer's.

    :param real: the real replay buffer.
    :param model: the model buffer (batches are real data only while it is empty).
    :param real_ratio: share of real transitions in a batch, in (0, 1].
    :param gamma: discount, for the ``discounts`` field when the real buffer is n-step.
    """

    def __init__(self, real: ReplayBuffer, model: ModelReplayBuffer, real_ratio: float, gamma: float):
        self.real, self.model, self.real_ratio, self.gamma = real, model, real_ratio, gamma

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)

    def split(self, batch_size: int) -> tuple[int, int]:
        """Number of real and model transitions in a batch."""
        if self.model.size() == 0:
            return batch_size, 0
        n_real = int(round(self.real_ratio * batch_size))
        return n_real, batch_size - n_real

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        return self.sample_batches(1, batch_size, env)[0]

    def sample_batches(self, n_batches: int, batch_size: int, env: VecNormalize | None = None) -> list[ReplayBufferSamples]:
        """``n_batches`` mixed batches with one draw per buffer (the same distribution as ``n_batches``
        calls of :meth:`sample`: indices are i.i.d. uniform in both), each with the real/model split."""
        n_real, n_model = self.split(batch_size)
        real = split_samples(self.real.sample(n_real * n_batches, env=env), n_batches)
        if n_model == 0:
            return real
        model = split_samples(self.model.sample(n_model * n_batches, env=env), n_batches)
        return [concat_samples(r, m, self.gamma) for r, m in zip(real, model, strict=True)]


__all__ = ["MixedReplayView"]
