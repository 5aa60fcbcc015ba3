"""Scalar metrics of the paper: AUCRatio (Eq. 2) and the seen/unseen, head/tail FSR summaries."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import pandas as pd

from sb3_causaldyna.evaluation.protocols import sweep_value_groups

AUC_METHODS = ("previous", "linear")


def auc_ratio(steps: Sequence[float], fsr: Sequence[float], n_steps: int | None = None, method: str = "previous") -> float:
    """AUCRatio of a learning curve (paper Eq. 2): ``(1 / N) * sum_{n=1..N} f(n)``.

    The curve is known only at its evaluation points; ``f`` between them is either

    - ``"previous"`` (default): piecewise constant, ``f(n)`` = the FSR of the latest evaluation at a
      step ``<= n`` (the policy as last measured). Steps before the first evaluation take its value;
    - ``"linear"``: linearly interpolated between evaluation points, constant beyond the ends.

    The sum is taken literally over the integer steps ``1..N``, so the result is the step-weighted
    mean of ``f`` over ``[0, N]``. With an evaluation at step 0 and ``"previous"``, that evaluation
    (the untrained policy) counts for steps ``1..s_1 - 1``. An AUCRatio of 1 means a perfect policy
    from the first step.

    :param steps: env steps of the evaluations (increasing).
    :param fsr: FSR at those steps.
    :param n_steps: ``N`` (default: the last evaluation step).
    :param method: ``"previous"`` or ``"linear"``.
    """
    steps = np.asarray(steps, dtype=float)
    fsr = np.asarray(fsr, dtype=float)
    if steps.ndim != 1 or steps.shape != fsr.shape or len(steps) == 0:
        raise ValueError(f"steps and fsr must be 1-d of the same non-zero length; got {steps.shape} and {fsr.shape}")
    if np.any(np.diff(steps) <= 0):
        raise ValueError("steps must be strictly increasing")
    if method not in AUC_METHODS:
        raise ValueError(f"method={method!r} is unknown; allowed are {list(AUC_METHODS)}")
    n_steps = int(steps[-1]) if n_steps is None else int(n_steps)
    if n_steps < 1:
        raise ValueError(f"n_steps={n_steps!r} must be >= 1")
    n = np.arange(1, n_steps + 1, dtype=float)
    # "previous": the latest evaluation at or before n (before the first one: the first one)
    latest = np.clip(np.searchsorted(steps, n, side="right") - 1, 0, None)
    f = np.interp(n, steps, fsr) if method == "linear" else fsr[latest]
    return float(f.mean())


def summarize_sweep(sweep: pd.DataFrame, env: gym.Env, protocol: str) -> dict[str, float]:
    """Group FSR of a sweep: ``{"seen", "unseen"}`` (ood) or ``{"head", "tail"}`` (unbalanced).

    Each group's FSR is the mean over its values of the per-value mean FSR (every value counts the
    same, as the paper's "average performance in the unseen value range"). A group without values is NaN.

    :param sweep: the output of :func:`~sb3_causaldyna.evaluation.sweep_fractional_success`.
    :param env: the env it was run on (its training distribution decides the groups).
    :param protocol: ``"ood"`` or ``"unbalanced"``.
    """
    per_value = sweep.groupby("value")["fsr"].mean()
    name = str(sweep["property"].iloc[0])
    masks = sweep_value_groups(env, name, per_value.index.to_numpy(), protocol)
    return {group: float(per_value[mask].mean()) if mask.any() else float("nan") for group, mask in masks.items()}


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population standard deviation over seeds, ignoring NaN (``(nan, nan)`` when empty)."""
    arr = np.asarray(values, dtype=float)
    arr = arr[~np.isnan(arr)]
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std())
