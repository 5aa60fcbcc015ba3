"""Machine-readable observation layouts.

An algorithm that intervenes on object properties must know where they are in the flat
observation, and which entries do not change within an episode (properties, goal, object size):
those are inputs to a dynamics model but are never predicted, so a counterfactual value stays
exactly fixed during a model rollout.

A layout also holds the map between an entry's physical value (kg, m, rad, friction coefficient)
and its observed value. Envs that normalise their observations from fixed bounds (CausalWorld's
default: ``observed = 2 (x - low) / (high - low) - 1``) declare that map here, so that anything
which writes a physical value into an observation (a counterfactual mass, say) writes exactly what
the env itself would observe for it.

Clocks (e.g. the time left) change by a known constant per step: a model copies them forward
exactly and ends a rollout where the real episode is truncated.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

#: The transforms a layout may declare for a property as the world model's input feature
#: (``property_features``): the model sees ``f(physical value)`` instead of the observed entry.
#: ``"inverse"`` suits a mass, through which a force acts as ``F / m``; ``"log"`` a scale.
PROPERTY_FEATURES: tuple[str, ...] = ("identity", "inverse", "log")


def parse_clock(spec: object, where: str) -> tuple[float, float | None]:
    """Check a clock's ``(step, end)``: a finite non-zero change per step, and a finite end value or ``None``.

    :param spec: the value to check.
    :param where: what it is, for the message (e.g. ``"clocks['time_left']"``).
    :raises ValueError: naming ``where`` and the value.
    """
    try:
        step, end = spec  # type: ignore[misc]
        step, end = float(step), None if end is None else float(end)
    except (TypeError, ValueError):
        step, end = math.nan, None
    if not (math.isfinite(step) and step != 0) or (end is not None and not math.isfinite(end)):
        raise ValueError(f"{where}={spec!r}: expected (step, end) with a finite non-zero step and a finite end or None")
    return step, end


@dataclass(frozen=True)
class ObservationLayout:
    """Names and sizes of the entries of a flat observation vector, in order.

    :param fields: ``(name, size)`` pairs in observation order.
    :param constant: names of the fields that stay constant within an episode.
    :param properties: names of the size-1 fields holding time-invariant object properties
        (a subset of ``constant``).
    :param bounds: fields observed normalised to ``[-1, 1]``: name -> ``(low, high)`` physical
        bounds (scalars or one value per entry); ``observed = 2 (x - low) / (high - low) - 1``, not
        clipped. Fields not named are observed in physical units.
    :param clocks: size-1 fields that change by a constant per env step, a mapping (or pairs)
        name -> ``(step, end)`` in observation units: the change per step, and the value at which
        the episode is truncated (``None``: never). E.g. a time left of ``T`` s at ``dt`` s per step
        is ``(-dt, 0.0)``. Neither constant nor a property. Stored as pairs, so the layout stays
        hashable.
    :param property_features: property name -> the transform of its physical value that a world
        model takes as input (one of :data:`PROPERTY_FEATURES`; undeclared properties:
        ``"identity"``). The observation itself is unchanged: this is a hint to models, e.g. a mass
        enters the dynamics as ``1 / m``. Stored as pairs.
    :param derived: fields whose value is an exact function of the other time-varying entries of the
        same observation (e.g. fingertip positions of the joint positions, by forward kinematics). A
        world model need not predict them: the env's ``compute_derived_entries(obs)`` recomputes them
        from a predicted observation. Neither constant nor a clock.
    """

    fields: tuple[tuple[str, int], ...]
    constant: frozenset[str] = field(default_factory=frozenset)
    properties: tuple[str, ...] = ()
    bounds: tuple[tuple[str, tuple[tuple[float, ...], tuple[float, ...]]], ...] = ()
    clocks: tuple[tuple[str, tuple[float, float | None]], ...] = ()
    property_features: tuple[tuple[str, str], ...] = ()
    derived: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "fields", tuple((str(n), int(s)) for n, s in self.fields))
        object.__setattr__(self, "constant", frozenset(self.constant))
        object.__setattr__(self, "properties", tuple(self.properties))
        object.__setattr__(self, "bounds", self._check_bounds(self.bounds))
        names = [n for n, _ in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"fields: duplicate names in {names}")
        sizes = dict(self.fields)
        for n in self.constant:
            if n not in sizes:
                raise ValueError(f"constant: unknown field {n!r}; fields are {names}")
        for n in self.properties:
            if n not in sizes or sizes[n] != 1:
                raise ValueError(f"properties: {n!r} must be a field of size 1")
            if n not in self.constant:
                raise ValueError(f"properties: {n!r} must also be listed as constant")
        clocks = []
        for n, spec in dict(self.clocks).items():
            if n not in sizes or sizes[n] != 1 or n in self.constant:
                raise ValueError(f"clocks: {n!r} must be a field of size 1 that is not constant")
            clocks.append((str(n), parse_clock(spec, f"clocks[{n!r}]")))
        object.__setattr__(self, "clocks", tuple(clocks))
        features = []
        for n, kind in dict(self.property_features).items():
            if n not in self.properties:
                raise ValueError(f"property_features: {n!r} is not a property; properties are {list(self.properties)}")
            if kind not in PROPERTY_FEATURES:
                raise ValueError(f"property_features[{n!r}]={kind!r}: allowed are {list(PROPERTY_FEATURES)}")
            features.append((str(n), str(kind)))
        object.__setattr__(self, "property_features", tuple(features))
        object.__setattr__(self, "derived", tuple(str(n) for n in self.derived))
        clock_names = {n for n, _ in self.clocks}
        for n in self.derived:
            if n not in sizes or n in self.constant or n in clock_names:
                raise ValueError(f"derived: {n!r} must be a field that is neither constant nor a clock; fields are {names}")

    def _check_bounds(self, bounds) -> tuple[tuple[str, tuple[tuple[float, ...], tuple[float, ...]]], ...]:
        """Bounds as a hashable ``((name, (lows, highs)), ...)`` with one finite ``low < high`` per entry."""
        items = bounds.items() if isinstance(bounds, Mapping) else bounds
        sizes = dict(self.fields)
        out = []
        for name, (low, high) in items:
            if name not in sizes:
                raise ValueError(f"bounds: unknown field {name!r}; fields are {[n for n, _ in self.fields]}")
            lows = np.broadcast_to(np.asarray(low, dtype=np.float64), (sizes[name],))
            highs = np.broadcast_to(np.asarray(high, dtype=np.float64), (sizes[name],))
            if not (np.isfinite(lows).all() and np.isfinite(highs).all() and (highs > lows).all()):
                raise ValueError(f"bounds[{name!r}]=({low!r}, {high!r}): needs finite low < high for every entry")
            out.append((str(name), (tuple(map(float, lows)), tuple(map(float, highs)))))
        return tuple(out)

    @classmethod
    def build(
        cls,
        fields: Sequence[tuple[str, int]],
        constant: Iterable[str] = (),
        properties: Iterable[str] = (),
        bounds: Mapping[str, tuple[Any, Any]] | None = None,
        clocks: Mapping[str, tuple[float, float | None]] | None = None,
        property_features: Mapping[str, str] | None = None,
        derived: Iterable[str] = (),
    ) -> ObservationLayout:
        """Build a layout; properties are added to the constant set automatically."""
        properties = tuple(properties)
        return cls(
            tuple(fields),
            frozenset(constant) | frozenset(properties),
            properties,
            tuple((bounds or {}).items()),
            tuple(dict(clocks or {}).items()),
            tuple(dict(property_features or {}).items()),
            tuple(derived),
        )

    def with_bounds(self, bounds: Mapping[str, tuple[Any, Any]] | None) -> ObservationLayout:
        """The same fields observed with other normalisation bounds (``None`` or ``{}``: physical units)."""
        return replace(self, bounds=tuple((bounds or {}).items()))

    @property
    def size(self) -> int:
        """Length of the observation vector."""
        return sum(s for _, s in self.fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fields)

    def slice(self, name: str) -> slice:
        """The slice of ``name`` in the observation."""
        start = 0
        for n, s in self.fields:
            if n == name:
                return slice(start, start + s)
            start += s
        raise KeyError(f"unknown observation field {name!r}; fields are {list(self.names)}")

    def index(self, name: str) -> int:
        """The index of a size-1 field."""
        sl = self.slice(name)
        if sl.stop - sl.start != 1:
            raise KeyError(f"field {name!r} has size {sl.stop - sl.start}, not 1")
        return sl.start

    @property
    def slices(self) -> dict[str, slice]:
        """``name -> slice`` for every field."""
        return {n: self.slice(n) for n in self.names}

    @property
    def property_indices(self) -> dict[str, int]:
        """``property name -> observation index``."""
        return {n: self.index(n) for n in self.properties}

    def property_feature(self, name: str) -> str:
        """The declared input-feature transform of property ``name`` (``"identity"`` if none is declared)."""
        return dict(self.property_features).get(name, "identity")

    @property
    def clock_indices(self) -> dict[int, tuple[float, float | None]]:
        """``observation index -> (step, end)`` of every clock."""
        return {self.index(n): spec for n, spec in self.clocks}

    @property
    def derived_indices(self) -> list[int]:
        """Observation indices of the derived fields, in order."""
        return [i for n in self.derived for i in range(self.slice(n).start, self.slice(n).stop)]

    @property
    def constant_mask(self) -> np.ndarray:
        """Boolean mask over the observation: True where the entry is constant within an episode."""
        mask = np.zeros(self.size, dtype=bool)
        for n in self.constant:
            mask[self.slice(n)] = True
        return mask

    # ------------------------------------------------------------------ physical <-> observed
    @cached_property
    def _affine(self) -> tuple[np.ndarray, np.ndarray]:
        """``(scale, offset)`` over the whole observation: ``observed = physical * scale + offset``."""
        scale, offset = np.ones(self.size), np.zeros(self.size)
        for name, (lows, highs) in self.bounds:
            sl = self.slice(name)
            low, high = np.asarray(lows), np.asarray(highs)
            scale[sl] = 2.0 / (high - low)
            offset[sl] = -2.0 * low / (high - low) - 1.0
        scale.flags.writeable = offset.flags.writeable = False
        return scale, offset

    @property
    def scale(self) -> np.ndarray:
        """Per-entry scale of the physical -> observed map (ones where observed in physical units)."""
        return self._affine[0]

    @property
    def offset(self) -> np.ndarray:
        """Per-entry offset of the physical -> observed map (zeros where observed in physical units)."""
        return self._affine[1]

    @property
    def normalized(self) -> bool:
        """True when some entries are observed normalised (not in physical units)."""
        return bool(self.bounds)

    def to_observation(self, physical: np.ndarray) -> np.ndarray:
        """Observed values (float64) of physical observation vectors ``[..., size]``."""
        physical = np.asarray(physical, dtype=np.float64)
        return physical * self.scale + self.offset if self.bounds else physical

    def to_physical(self, observed: np.ndarray) -> np.ndarray:
        """Physical values (float64) of observation vectors ``[..., size]``; the inverse of :meth:`to_observation`."""
        observed = np.asarray(observed, dtype=np.float64)
        return (observed - self.offset) / self.scale if self.bounds else observed

    def property_to_observation(self, name: str, value: np.ndarray | float) -> np.ndarray:
        """Observed value(s) (float64) of a property's physical value(s), e.g. a counterfactual mass in kg.

        Computed in float64 with the same operations as :meth:`to_observation`, so the float32 cast of
        the result equals bit for bit what the env observes for that value.
        """
        i = self.index(name)
        value = np.asarray(value, dtype=np.float64)
        return value * self.scale[i] + self.offset[i] if self.bounds else value

    def property_from_observation(self, name: str, observed: np.ndarray | float) -> np.ndarray:
        """Physical value(s) (float64) of a property's observed value(s)."""
        i = self.index(name)
        observed = np.asarray(observed, dtype=np.float64)
        return (observed - self.offset[i]) / self.scale[i] if self.bounds else observed
