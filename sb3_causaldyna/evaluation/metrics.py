"""Scalar metrics of the paper (AUCRatio, Eq. 2; the seen/unseen, head/tail FSR summaries) and statistics over seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pandas as pd

from sb3_causaldyna.common.checks import check_budget, non_finite_entries
from sb3_causaldyna.evaluation.experimental_protocols import support_position, sweep_value_groups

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
    # NaN would pass the ordering test below (every comparison with NaN is False) and turn the area into NaN.
    for name, values in (("steps", steps), ("fsr", fsr)):
        bad = non_finite_entries(name, values)
        if bad:
            raise ValueError(f"{name} has non-finite entries {', '.join(bad)}; every entry must be a finite number")
    if np.any(np.diff(steps) <= 0):
        raise ValueError(f"steps={steps.tolist()!r} must be strictly increasing")
    if method not in AUC_METHODS:
        raise ValueError(f"method={method!r} is unknown; allowed are {list(AUC_METHODS)}")
    if n_steps is None:
        if steps[-1] < 1 or not float(steps[-1]).is_integer():
            raise ValueError(f"steps[-1]={steps[-1]!r} is the default n_steps and must be a whole number >= 1; give n_steps")
        n_steps = int(steps[-1])
    else:
        # A budget of env steps: 2.5 would otherwise be truncated to 2 without a word.
        n_steps = check_budget("n_steps", n_steps)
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
    return _group_means(per_value, sweep_value_groups(env, name, per_value.index.to_numpy(), protocol))


def support_group_fsr(sweep: pd.DataFrame, support: tuple[float, float]) -> dict[str, float]:
    """Group FSR of an out-of-distribution sweep from the training support alone (no env needed).

    Groups: ``seen`` (inside ``support``), ``unseen`` (every value outside it, as :func:`summarize_sweep`),
    ``unseen_below`` and ``unseen_above`` (outside it on either side; the paper's test range is the
    values above: heavier objects, higher friction). Each is the mean over its values of the
    per-value mean FSR; a group without values is NaN.

    :param sweep: rows ``value, fsr`` (one seed; per episode or per value).
    :param support: ``(low, high)`` of the training distribution.
    """
    per_value = sweep.groupby("value")["fsr"].mean()
    position = support_position(per_value.index.to_numpy(), *support)
    masks = {"seen": position == 0, "unseen": position != 0, "unseen_below": position < 0, "unseen_above": position > 0}
    return _group_means(per_value, masks)


def _group_means(per_value: pd.Series, masks: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean per-value FSR of each group (every value counts the same); NaN for an empty group."""
    return {group: float(per_value[mask].mean()) if mask.any() else float("nan") for group, mask in masks.items()}


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and **sample** standard deviation (``ddof=1``) over seeds, ignoring NaN.

    ``(nan, nan)`` when no value is left; the standard deviation is NaN for a single value (a sample
    SD needs two). The sample SD, not the population SD, is what a spread "over seeds" estimates: the
    seeds are a sample of the training outcomes.
    """
    stats = seed_statistics(values)
    return stats.mean, stats.sd


#: Fewer seeds per method than this and a comparison between methods is not reported as meaningful.
MIN_SEEDS_FOR_COMPARISON = 3


@dataclass(frozen=True)
class SeedStatistics:
    """The values of one measure over seeds, with their mean and sample standard deviation.

    :param values: the finite values, one per seed (NaN dropped).
    """

    values: tuple[float, ...]

    @property
    def n(self) -> int:
        """Number of seeds."""
        return len(self.values)

    @property
    def mean(self) -> float:
        """Mean over seeds (NaN without values)."""
        return float(np.mean(self.values)) if self.values else float("nan")

    @property
    def sd(self) -> float:
        """Sample standard deviation (``ddof=1``; NaN below two values)."""
        return float(np.std(self.values, ddof=1)) if self.n >= 2 else float("nan")

    def format(self, digits: int = 3) -> str:
        """``"mean ± SD"`` (the sample SD), ``"mean (no SD: n=1)"``, or ``"n/a"`` without values."""
        if self.n == 0:
            return "n/a"
        if self.n == 1:
            return f"{self.mean:.{digits}f} (no SD: n=1)"
        return f"{self.mean:.{digits}f} ± {self.sd:.{digits}f}"


def seed_statistics(values: Sequence[float]) -> SeedStatistics:
    """:class:`SeedStatistics` of ``values``, NaN (and ``None``) dropped."""
    arr = np.asarray([np.nan if v is None else v for v in values], dtype=float)
    return SeedStatistics(tuple(float(v) for v in arr[np.isfinite(arr)]))


@dataclass(frozen=True)
class SeedComparison:
    """Two methods' values of one measure over seeds, compared (method ``a`` minus method ``b``).

    Every test field is NaN when :attr:`meaningful` is false (fewer than
    :data:`MIN_SEEDS_FOR_COMPARISON` seeds for either method): no interval, test or percentage is
    computed from so few seeds.

    :param a: the first method's values.
    :param b: the second method's values.
    :param confidence: level of the interval on the difference of means.
    :param difference: ``mean(a) - mean(b)``.
    :param ci_low: lower end of Welch's interval on the difference of means.
    :param ci_high: upper end of that interval.
    :param relative: ``difference / |mean(b)|`` (NaN where ``mean(b)`` is 0).
    :param u_statistic: the Mann-Whitney U of ``a``.
    :param u_pvalue: its two-sided p-value, exact (the permutation distribution of U, with midranks
        where values tie).
    :param u_min_pvalue: the smallest two-sided p-value the exact test can give at these seed counts
        (without ties): with 3 vs 3 seeds it is 0.1, so no difference can reach p < 0.05.
    :param welch_t: Welch's t statistic (unequal variances).
    :param welch_df: its Welch-Satterthwaite degrees of freedom.
    :param welch_pvalue: its two-sided p-value (NaN when both samples have no spread).
    """

    a: SeedStatistics
    b: SeedStatistics
    confidence: float
    difference: float
    ci_low: float
    ci_high: float
    relative: float
    u_statistic: float
    u_pvalue: float
    u_min_pvalue: float
    welch_t: float
    welch_df: float
    welch_pvalue: float

    @property
    def meaningful(self) -> bool:
        """Whether both methods have at least :data:`MIN_SEEDS_FOR_COMPARISON` seeds."""
        return min(self.a.n, self.b.n) >= MIN_SEEDS_FOR_COMPARISON


def compare_seeds(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> SeedComparison:
    """Compare two methods' per-seed values: difference of means with Welch's interval, an exact
    Mann-Whitney U test and Welch's t test, all two-sided.

    The rank test assumes nothing about the distribution of outcomes over seeds (they are often
    bimodal: a seed learns or it does not), which is why it, not the t test, should decide a claim.

    :param a: the first method's values, one per seed (NaN dropped).
    :param b: the second method's values.
    :param confidence: level of the interval, in (0, 1).
    :return: a :class:`SeedComparison`; its tests are NaN below :data:`MIN_SEEDS_FOR_COMPARISON` seeds.
    """
    from scipy import stats

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence!r} must be in (0, 1)")
    sa, sb = seed_statistics(a), seed_statistics(b)
    difference = sa.mean - sb.mean
    nan = float("nan")
    if min(sa.n, sb.n) < MIN_SEEDS_FOR_COMPARISON:
        return SeedComparison(sa, sb, confidence, difference, nan, nan, nan, nan, nan, nan, nan, nan, nan)
    x, y = np.asarray(sa.values), np.asarray(sb.values)
    ties = len(np.unique(np.concatenate([x, y]))) < x.size + y.size
    # exact either way: scipy's exact U distribution assumes no ties, so with ties the permutation
    # distribution of U (midranks) is enumerated in full (at most C(n_a + n_b, n_a) splits)
    method = stats.PermutationMethod(n_resamples=np.inf) if ties else "exact"
    u = stats.mannwhitneyu(x, y, alternative="two-sided", method=method)
    u_min = min(1.0, 2.0 / math.comb(x.size + y.size, x.size))
    if sa.sd == 0.0 and sb.sd == 0.0:  # Welch's t is undefined without spread
        t = df = p = low = high = nan
    else:
        welch = stats.ttest_ind(x, y, equal_var=False)
        interval = welch.confidence_interval(confidence)
        t, df, p, low, high = (float(welch.statistic), float(welch.df), float(welch.pvalue), interval.low, interval.high)
    relative = difference / abs(sb.mean) if sb.mean != 0 else nan
    return SeedComparison(
        sa, sb, confidence, difference, float(low), float(high), relative, float(u.statistic), float(u.pvalue), u_min, t, df, p
    )
