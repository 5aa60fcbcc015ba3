"""Evaluation of policies on object-property envs: FSR sweeps, learning curves, AUCRatio and the paper's plots.

- :func:`sweep_fractional_success` -- FSR per property value (paper Fig. 3 / 5 data);
- :class:`FractionalSuccessCallback` -- FSR learning curves on the training and test distributions;
- :func:`auc_ratio` -- sample efficiency, paper Eq. 2;
- :func:`compare_seeds` -- two methods' per-seed values: sample SD, exact Mann-Whitney U, Welch's t and interval;
- :mod:`sb3_causaldyna.evaluation.plots` -- the figures (imported on demand: it loads matplotlib).
"""

from sb3_causaldyna.evaluation.callbacks import FractionalSuccessCallback, make_eval_env
from sb3_causaldyna.evaluation.experimental_protocols import (
    PROTOCOLS,
    EvaluationPlan,
    head_and_tail,
    infer_protocol,
    learning_curve_plan,
    sweep_value_groups,
    training_support,
    varied_property,
)
from sb3_causaldyna.evaluation.fractional_success import (
    LAST_N_STEPS,
    episode_fractional_success,
    evaluate_plan,
    run_episode,
    sweep_fractional_success,
)
from sb3_causaldyna.evaluation.metrics import (
    MIN_SEEDS_FOR_COMPARISON,
    SeedComparison,
    SeedStatistics,
    auc_ratio,
    compare_seeds,
    mean_std,
    seed_statistics,
    summarize_sweep,
    support_group_fsr,
)

__all__ = [
    "LAST_N_STEPS",
    "MIN_SEEDS_FOR_COMPARISON",
    "PROTOCOLS",
    "EvaluationPlan",
    "FractionalSuccessCallback",
    "SeedComparison",
    "SeedStatistics",
    "auc_ratio",
    "compare_seeds",
    "episode_fractional_success",
    "evaluate_plan",
    "head_and_tail",
    "infer_protocol",
    "learning_curve_plan",
    "make_eval_env",
    "mean_std",
    "run_episode",
    "seed_statistics",
    "summarize_sweep",
    "support_group_fsr",
    "sweep_fractional_success",
    "sweep_value_groups",
    "training_support",
    "varied_property",
]
