"""Machine-readable observation layouts.

An algorithm that intervenes on object properties must know where they are in the flat
observation, and which entries do not change within an episode (properties, goal, object size):
those are inputs to a dynamics model but are never predicted, so a counterfactual value stays
exactly fixed during a model rollout. Clocks (e.g. the time left) change by a known constant per
step: a model copies them forward exactly and ends a rollout where the real episode is truncated.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np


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
    :param clocks: size-1 fields that change by a constant per env step, a mapping (or pairs)
        name -> ``(step, end)`` in observation units: the change per step, and the value at which
        the episode is truncated (``None``: never). E.g. a time left of ``T`` s at ``dt`` s per step
        is ``(-dt, 0.0)``. Neither constant nor a property. Stored as pairs, so the layout stays
        hashable.
    """

    fields: tuple[tuple[str, int], ...]
    constant: frozenset[str] = field(default_factory=frozenset)
    properties: tuple[str, ...] = ()
    clocks: tuple[tuple[str, tuple[float, float | None]], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "fields", tuple((str(n), int(s)) for n, s in self.fields))
        object.__setattr__(self, "constant", frozenset(self.constant))
        object.__setattr__(self, "properties", tuple(self.properties))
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

    @classmethod
    def build(
        cls,
        fields: Sequence[tuple[str, int]],
        constant: Iterable[str] = (),
        properties: Iterable[str] = (),
        clocks: Mapping[str, tuple[float, float | None]] | None = None,
    ) -> ObservationLayout:
        """Build a layout; properties are added to the constant set automatically."""
        properties = tuple(properties)
        return cls(tuple(fields), frozenset(constant) | frozenset(properties), properties, tuple(dict(clocks or {}).items()))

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

    @property
    def clock_indices(self) -> dict[int, tuple[float, float | None]]:
        """``observation index -> (step, end)`` of every clock."""
        return {self.index(n): spec for n, spec in self.clocks}

    @property
    def constant_mask(self) -> np.ndarray:
        """Boolean mask over the observation: True where the entry is constant within an episode."""
        mask = np.zeros(self.size, dtype=bool)
        for n in self.constant:
            mask[self.slice(n)] = True
        return mask

    def to_dict(self) -> dict:
        """A JSON-friendly description: ``{"fields": {name: [start, stop]}, "constant": [...], "properties": [...],
        "clocks": {name: [step, end]}}``."""
        return {
            "fields": {n: [sl.start, sl.stop] for n, sl in self.slices.items()},
            "constant": sorted(self.constant),
            "properties": list(self.properties),
            "clocks": {n: list(spec) for n, spec in self.clocks},
        }
