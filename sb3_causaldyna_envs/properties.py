"""Distributions over time-invariant object properties (mass, friction, ...).

A property is drawn once per episode at ``reset()`` and then held fixed. The same classes describe
the training distribution of an env and the counterfactual property space ``M`` of CausalDyna, so
both sides share one vocabulary:

- :class:`Fixed` -- one value;
- :class:`Uniform` -- ``U[low, high]``;
- :class:`Choice` -- a finite set of values with probabilities (unbalanced head/tail mixes).

:func:`as_distribution` also accepts the plain forms a YAML file or a command line can carry
(a number, ``{"low": a, "high": b}``, ``{"values": [...], "probs": [...]}``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Allowed domain of each known property: (name of the rule, predicate).
PROPERTY_DOMAINS: dict[str, tuple[str, Any]] = {
    "mass": ("a finite value > 0", lambda v: math.isfinite(v) and v > 0),
    "friction": ("a finite value >= 0", lambda v: math.isfinite(v) and v >= 0),
}


#: The observation's number format holds a property value intact only as 0 or within these magnitudes.
_F32_TINY, _F32_MAX = float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max)


class PropertyDistribution(ABC):
    """A distribution of one scalar property."""

    @abstractmethod
    def sample(self, rng: np.random.Generator, size: int | None = None) -> float | np.ndarray:
        """Draw one value (``size=None``) or an array of ``size`` values."""

    @property
    @abstractmethod
    def support(self) -> tuple[float, float]:
        """Smallest and largest value the distribution can produce."""

    @abstractmethod
    def values_to_check(self) -> tuple[float, ...]:
        """Values that must all lie in a property's domain for the distribution to be valid."""

    def validate(self, name: str, parameter: str | None = None) -> PropertyDistribution:
        """Raise ``ValueError`` if any value this distribution can produce is invalid for ``name``, or is
        not representable in the float32 observation (it overflows, or underflows to a denormal or 0).

        :param name: the property name (``"mass"``, ``"friction"``, ...).
        :param parameter: the parameter to name in the error (defaults to ``name``).
        :return: ``self``, for chaining.
        """
        parameter = parameter or name
        for value in self.values_to_check():
            problem = _float32_problem(float(value))
            if problem is not None:
                rule = f" ({PROPERTY_DOMAINS[name][0]})" if name in PROPERTY_DOMAINS else ""
                raise ValueError(
                    f"{parameter}={self!r}: the value {value!r} of property {name!r} {problem}; allowed is 0 or a "
                    f"magnitude in [{_F32_TINY:.4g}, {_F32_MAX:.4g}]{rule}, as the observation is float32"
                )
        if name not in PROPERTY_DOMAINS:
            return self
        rule, ok = PROPERTY_DOMAINS[name]
        for value in self.values_to_check():
            if not ok(float(value)):
                raise ValueError(f"{parameter}={self!r}: the value {value!r} is invalid for property {name!r}; allowed is {rule}")
        return self


@dataclass(frozen=True)
class Fixed(PropertyDistribution):
    """Always the same value.

    :param value: the property value.
    """

    value: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _finite("value", self.value))

    def sample(self, rng: np.random.Generator, size: int | None = None) -> float | np.ndarray:
        return self.value if size is None else np.full(size, self.value)

    @property
    def support(self) -> tuple[float, float]:
        return (self.value, self.value)

    def values_to_check(self) -> tuple[float, ...]:
        return (self.value,)


@dataclass(frozen=True)
class Uniform(PropertyDistribution):
    """``U[low, high]``.

    :param low: lower bound (inclusive).
    :param high: upper bound; must be >= ``low``.
    """

    low: float
    high: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "low", _finite("low", self.low))
        object.__setattr__(self, "high", _finite("high", self.high))
        if self.high < self.low:
            raise ValueError(f"Uniform(low={self.low}, high={self.high}): high must be >= low")

    def sample(self, rng: np.random.Generator, size: int | None = None) -> float | np.ndarray:
        out = rng.uniform(self.low, self.high, size=size)
        return float(out) if size is None else out

    @property
    def support(self) -> tuple[float, float]:
        return (self.low, self.high)

    def values_to_check(self) -> tuple[float, ...]:
        return (self.low, self.high)


@dataclass(frozen=True)
class Choice(PropertyDistribution):
    """A finite set of values drawn with given probabilities.

    :param values: the values (at least one).
    :param probs: their probabilities (non-negative, summing to 1); uniform when omitted.
    """

    values: tuple[float, ...]
    probs: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        values = tuple(_finite("values", v) for v in np.atleast_1d(np.asarray(self.values, dtype=float)))
        if not values:
            raise ValueError("Choice(values=()): at least one value is required")
        if self.probs is None:
            probs = tuple(1.0 / len(values) for _ in values)
        else:
            probs = tuple(float(p) for p in np.atleast_1d(np.asarray(self.probs, dtype=float)))
            if len(probs) != len(values):
                raise ValueError(f"Choice(probs={probs}): needs one probability per value ({len(values)} values)")
            if any((not math.isfinite(p)) or p < 0 for p in probs):
                raise ValueError(f"Choice(probs={probs}): probabilities must be finite and >= 0")
            if abs(sum(probs) - 1.0) > 1e-6:
                raise ValueError(f"Choice(probs={probs}): probabilities must sum to 1 (they sum to {sum(probs):.6g})")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "probs", probs)

    def sample(self, rng: np.random.Generator, size: int | None = None) -> float | np.ndarray:
        idx = rng.choice(len(self.values), size=size, p=np.asarray(self.probs))
        values = np.asarray(self.values)
        return float(values[idx]) if size is None else values[idx]

    @property
    def support(self) -> tuple[float, float]:
        return (min(self.values), max(self.values))

    def values_to_check(self) -> tuple[float, ...]:
        return self.values


DistributionLike = PropertyDistribution | float | int | Mapping[str, Any]


def as_distribution(spec: DistributionLike, name: str = "property", parameter: str | None = None) -> PropertyDistribution:
    """Turn a user-given specification into a validated :class:`PropertyDistribution`.

    Accepted: a distribution object; a number (:class:`Fixed`); ``{"value": v}``;
    ``{"low": a, "high": b}`` (:class:`Uniform`); ``{"values": [...], "probs": [...]}`` (:class:`Choice`).

    :param spec: the specification.
    :param name: the property it is for (its domain is checked).
    :param parameter: the parameter name to quote in errors.
    """
    parameter = parameter or name
    if isinstance(spec, PropertyDistribution):
        dist = spec
    elif isinstance(spec, bool):
        raise ValueError(f"{parameter}={spec!r}: expected a number or a distribution, not a bool")
    elif isinstance(spec, (int, float, np.floating, np.integer)):
        if not math.isfinite(float(spec)):
            raise ValueError(f"{parameter}={spec!r}: must be a finite number")
        dist = Fixed(float(spec))
    elif isinstance(spec, Mapping):
        keys = set(spec)
        try:
            if keys == {"value"}:
                dist = Fixed(spec["value"])
            elif keys == {"low", "high"}:
                dist = Uniform(spec["low"], spec["high"])
            elif keys in ({"values"}, {"values", "probs"}):
                dist = Choice(tuple(spec["values"]), None if spec.get("probs") is None else tuple(spec["probs"]))
            else:
                raise ValueError(
                    f"{parameter}={dict(spec)!r}: unknown keys {sorted(keys)}; allowed forms are "
                    "{'value': v}, {'low': a, 'high': b}, {'values': [...], 'probs': [...]}"
                )
        except (TypeError, ValueError) as exc:
            if str(exc).startswith(parameter):
                raise
            raise ValueError(f"{parameter}={dict(spec)!r}: {exc}") from exc
    elif isinstance(spec, Sequence) and not isinstance(spec, str):
        raise ValueError(
            f"{parameter}={spec!r}: a bare sequence is ambiguous; use {{'low': a, 'high': b}} for a range "
            "or {'values': [...], 'probs': [...]} for a set of values"
        )
    else:
        raise ValueError(f"{parameter}={spec!r}: expected a number, a PropertyDistribution or a dict form")
    return dist.validate(name, parameter)


def _float32_problem(value: float) -> str | None:
    """Why ``value`` does not survive the float32 observation intact (``None`` when it does)."""
    magnitude = abs(value)
    if magnitude > _F32_MAX:
        return "overflows float32 (it would be observed as inf)"
    if 0 < magnitude < _F32_TINY:
        # A denormal loses precision, and below ~1.4e-45 it is observed as 0 (a mass of 0, 1 / m = inf).
        return "is below float32's smallest normal value (it would be observed as a denormal or as 0)"
    return None


def _finite(field: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{field}={value!r} is not a number") from exc
    if not math.isfinite(out):
        raise ValueError(f"{field}={value!r} must be finite")
    return out
