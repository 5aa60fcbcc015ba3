"""Evaluation of policies on object-property envs: FSR sweeps, learning curves, AUCRatio and the paper's plots.

- :func:`sweep_fractional_success` -- FSR per property value (paper Fig. 3 / 5 data);
- :class:`FractionalSuccessCallback` -- FSR learning curves on the training and test distributions;
- :func:`auc_ratio` -- sample efficiency, paper Eq. 2;
- :mod:`sb3_causaldyna.evaluation.plots` -- the figures (imported on demand: it loads matplotlib).
"""

from sb3_causaldyna.evaluation.callbacks import FractionalSuccessCallback, make_eval_env
from sb3_causaldyna.evaluation.fractional_success import (
    LAST_N_STEPS,
    episode_fractional_success,
    evaluate_plan,
    run_episode,
    sweep_fractional_success,
)
from sb3_causaldyna.evaluation.metrics import auc_ratio, mean_std, summarize_sweep
from sb3_causaldyna.evaluation.protocols import (
    PROTOCOLS,
    EvaluationPlan,
    head_and_tail,
    infer_protocol,
    learning_curve_plan,
    sweep_value_groups,
    training_support,
    varied_property,
)

__all__ = [
    "LAST_N_STEPS",
    "PROTOCOLS",
    "EvaluationPlan",
    "FractionalSuccessCallback",
    "auc_ratio",
    "episode_fractional_success",
    "evaluate_plan",
    "head_and_tail",
    "infer_protocol",
    "learning_curve_plan",
    "make_eval_env",
    "mean_std",
    "run_episode",
    "summarize_sweep",
    "sweep_fractional_success",
    "sweep_value_groups",
    "training_support",
    "varied_property",
]
