"""``counterfactual_space="auto"``: the property space ``M`` built from the data.

The paper's ``M`` is known in advance: the unseen test range, or the rarely seen tail values. An
operator who does not know which objects are rare can let the real replay buffer say it: at every
refit, :func:`auto_distributions` reads the property values the buffer holds and builds, per property,

- when the values cluster on a few distinct values (at most ``max_distinct``, each seen in two
  episodes or more on average, so that a continuous property sampled in few episodes is not taken
  for a discrete one: the unbalanced case), a
  :class:`~sb3_causaldyna_envs.Choice` over them with probabilities proportional to
  ``frequency ** -temperature``: with the default temperature 1, inversely proportional to how often
  each value occurs, so that the rare objects are imagined most (a 90/5/5 buffer gives 2.6/48.7/48.7%);
  temperature 0 draws them uniformly;
- otherwise (a continuous property: the out-of-distribution case), a :class:`RangeExtension`: values
  beyond the observed range ``[low, high]`` on both sides, by ``extension`` times the range: in log
  space for a positive property (``[low / (1 + f), low)`` and ``(high, high (1 + f)]``: masses and
  frictions scale multiplicatively, and the lower side stays positive), linearly otherwise
  (``[low - f (high - low), low)`` and ``(high, high + f (high - low)]``); each side half the draws.

Imagining values the data never showed asks the model to extrapolate in ``m``; how far it can is what
the ensemble's disagreement on counterfactual branches (``model/disagreement_counterfactual`` beside
``model/disagreement_factual``) measures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sb3_causaldyna_envs.properties import Choice, PropertyDistribution

#: Defaults of the ``counterfactual_space="auto"`` options (see :func:`auto_distributions`).
DEFAULT_MAX_DISTINCT = 10
DEFAULT_TEMPERATURE = 1.0
DEFAULT_EXTENSION = 1.0


@dataclass(frozen=True)
class RangeExtension(PropertyDistribution):
    """Values just outside an observed range ``[low, high]``, on both sides, half the draws each.

    :param low: smallest observed value.
    :param high: largest observed value (>= ``low``).
    :param extension: how far beyond each end, as a multiple of the range (or of ``1 + extension`` in
        log space).
    :param log_scale: extend multiplicatively (for a positive property): ``[low / (1 + f), low)`` and
        ``(high, high (1 + f)]``, uniform in log space; otherwise linearly by ``f (high - low)``.
    """

    low: float
    high: float
    extension: float = DEFAULT_EXTENSION
    log_scale: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.high >= self.low):
            raise ValueError(f"RangeExtension(low={self.low}, high={self.high}): needs finite low <= high")
        if not (math.isfinite(self.extension) and self.extension > 0):
            raise ValueError(f"RangeExtension(extension={self.extension!r}): must be finite and > 0")
        if self.log_scale and self.low <= 0:
            raise ValueError(f"RangeExtension(low={self.low}, log_scale=True): a log-scale extension needs low > 0")

    def _sides(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``(start, end)`` of the lower and the upper side, in the sampling space (log or linear)."""
        if self.log_scale:
            lo, hi, width = math.log(self.low), math.log(self.high), math.log1p(self.extension)
        else:
            lo, hi, width = self.low, self.high, self.extension * (self.high - self.low)
        return (lo - width, lo), (hi, hi + width)

    def sample(self, rng: np.random.Generator, size: int | None = None) -> float | np.ndarray:
        n = 1 if size is None else int(size)
        (a0, a1), (b0, b1) = self._sides()
        upper = rng.random(n) < 0.5
        u = rng.random(n)
        x = np.where(upper, b0 + u * (b1 - b0), a0 + u * (a1 - a0))
        values = np.exp(x) if self.log_scale else x
        return float(values[0]) if size is None else values

    @property
    def support(self) -> tuple[float, float]:
        (a0, _), (_, b1) = self._sides()
        return (math.exp(a0), math.exp(b1)) if self.log_scale else (a0, b1)

    def values_to_check(self) -> tuple[float, ...]:
        return self.support


def auto_distribution(
    values: np.ndarray,
    n_episodes: int,
    max_distinct: int = DEFAULT_MAX_DISTINCT,
    temperature: float = DEFAULT_TEMPERATURE,
    extension: float = DEFAULT_EXTENSION,
) -> PropertyDistribution:
    """``M`` for one property from the values the real data holds (one per transition).

    :param values: the property's physical values in the buffer (any order; repeats count).
    :param n_episodes: how many episodes the values come from (an episode has one value).
    :param max_distinct: at most this many distinct values, recurring in two episodes or more on
        average (``n_episodes >= 2 * distinct``), make the property discrete (a ``Choice``).
    :param temperature: a discrete value's weight is ``frequency ** -temperature`` (1: inverse frequency).
    :param extension: a continuous property's range is extended by this factor on each side.
    :raises ValueError: for no values or non-finite ones.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        raise ValueError("counterfactual_space='auto' needs property values in the replay buffer; it holds none")
    if not np.isfinite(values).all():
        raise ValueError("counterfactual_space='auto': the replay buffer holds non-finite property values")
    distinct, counts = np.unique(values, return_counts=True)
    if distinct.size == 1 or (distinct.size <= max_distinct and n_episodes >= 2 * distinct.size):
        weights = (counts / counts.sum()) ** (-float(temperature))
        return Choice(tuple(distinct.tolist()), tuple((weights / weights.sum()).tolist()))
    low, high = float(distinct[0]), float(distinct[-1])
    return RangeExtension(low, high, float(extension), log_scale=low > 0)


def logged_values(name: str, dist: PropertyDistribution) -> dict[str, float]:
    """What SB3's logger records of property ``name``'s ``M`` (keys short enough for its console output):
    a ``Choice``'s weight per value (``"mass=0.25"``), a ``RangeExtension``'s observed range
    (``"mass_low"``, ``"mass_high"``: the draws lie beyond it, see :func:`describe`)."""
    if isinstance(dist, Choice):
        return {f"{name}={v:.6g}": float(p) for v, p in zip(dist.values, dist.probs, strict=True)}
    if isinstance(dist, RangeExtension):
        return {f"{name}_low": dist.low, f"{name}_high": dist.high}
    return {}


def describe(dist: PropertyDistribution) -> str:
    """One line for the logs: the values and weights of a ``Choice``, the sides of a ``RangeExtension``."""
    if isinstance(dist, Choice):
        return "Choice(" + ", ".join(f"{v:.6g}: {p:.3f}" for v, p in zip(dist.values, dist.probs, strict=True)) + ")"
    if isinstance(dist, RangeExtension):
        (a0, a1), (b0, b1) = dist._sides()
        f = math.exp if dist.log_scale else float
        return f"RangeExtension([{f(a0):.6g}, {f(a1):.6g}) | ({f(b0):.6g}, {f(b1):.6g}]{' log' if dist.log_scale else ''})"
    return repr(dist)
