"""What each observation entry is to the world model: a property, a constant, a clock, or predicted;
and the counterfactual space ``M`` over the properties.

:func:`resolve_observation_roles` answers it once, from the env's
:class:`~sb3_causaldyna_envs.ObservationLayout` (``env.unwrapped.observation_layout``) and test
distributions (``env.unwrapped.test_distributions``) and from what the user gave
(``property_indices``, ``constant_indices``, ``clock_indices``, ``counterfactual_space``), which
overrides the env. Properties and constants are inputs the model copies through unchanged; clocks
are carried forward by their known step; everything else is predicted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from sb3_causaldyna.common.counterfactual import CounterfactualSpace
from sb3_causaldyna_envs.layout import PROPERTY_FEATURES, ObservationLayout, parse_clock
from sb3_causaldyna_envs.properties import DistributionLike, PropertyDistribution, as_distribution

#: ``counterfactual_space="env"``: M is the env's test distributions.
FROM_ENV = "env"
#: ``counterfactual_space="auto"``: M is built from the real data at every refit (:mod:`sb3_causaldyna.causaldyna.auto_space`).
AUTO = "auto"


@dataclass(frozen=True)
class ObservationRoles:
    """The resolved roles of the observation entries.

    :param property_indices: property name -> observation index.
    :param constant_mask: True for the entries constant within an episode (properties included).
    :param clocks: observation index -> ``(step, end)`` of the clock entries, in observation units.
    :param counterfactual_space: ``M`` (``None``: none asked for, or none known).
    :param property_features: observation index -> ``(kind, scale, offset)`` of every property: the
        transform the world model applies to its physical value (``"identity"`` where none is asked
        for) and the map ``observed = physical * scale + offset``; see
        :class:`~sb3_causaldyna.common.dynamics.features.InputFeatures`.
    :param derived: observation indices of the layout's derived entries the world model recomputes
        instead of predicting (empty unless asked for).
    """

    property_indices: dict[str, int]
    constant_mask: np.ndarray
    clocks: dict[int, tuple[float, float | None]]
    counterfactual_space: CounterfactualSpace | None = None
    property_features: dict[int, tuple[str, float, float]] = field(default_factory=dict)
    derived: list[int] = field(default_factory=list)

    @property
    def input_features(self) -> dict[int, tuple[str, float, float]]:
        """The properties whose transform is not the identity."""
        return {i: f for i, f in self.property_features.items() if f[0] != "identity"}


def resolve_observation_roles(
    obs_dim: int,
    layout: ObservationLayout | None,
    property_indices: Mapping[str, int] | None = None,
    constant_indices: Sequence[int] | None = None,
    clock_indices: Mapping[int, tuple[float, float | None]] | None = None,
    counterfactual_space: str | Mapping[str, DistributionLike] | None = None,
    test_distributions: Mapping[str, PropertyDistribution] | None = None,
    property_features: str | Mapping[str, str] | None = None,
    derived_entries: str | None = None,
) -> ObservationRoles:
    """Resolve the roles of the observation entries against what the env declares.

    :param obs_dim: observation width.
    :param layout: the env's layout (``None`` if it declares none). Its property indices are used
        as they are; its constant entries, clocks and physical -> observed map only if it has
        ``obs_dim`` entries (a wrapper may have changed the observation).
    :param property_indices: explicit ``name -> observation index`` (overrides the layout's).
    :param constant_indices: explicit constant entries (default: the layout's); the properties are
        always constant.
    :param clock_indices: explicit ``index -> (step, end)`` clocks (default: the layout's).
    :param counterfactual_space: ``M``: ``"env"`` (the env's ``test_distributions``), ``"auto"``
        (every known property, with no distributions yet: CausalDyna builds them from the real data at
        every refit), ``None`` (no intervention: MBPO) or an explicit ``name -> distribution`` mapping
        (physical units).
    :param test_distributions: the env's test distributions (``None`` if it declares none).
    :param property_features: the world model's input feature of each property: ``"env"`` (what the
        layout declares; none without a layout), ``None`` (the observed values as they are) or a mapping
        property name -> one of :data:`~sb3_causaldyna_envs.layout.PROPERTY_FEATURES`.
    :param derived_entries: ``"env"``: the layout's derived entries are recomputed, not predicted
        (none without a layout of ``obs_dim`` entries); ``None``: every time-varying entry is predicted.
    :raises ValueError: naming the parameter, the value and what is allowed.
    """
    full_layout = layout if layout is not None and layout.size == obs_dim else None
    indices = _property_indices(property_indices, layout, obs_dim)
    space = _counterfactual_space(counterfactual_space, indices, test_distributions, full_layout)
    mask = np.zeros(obs_dim, dtype=bool)
    if constant_indices is not None:
        bad = [i for i in constant_indices if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < obs_dim]
        if bad:
            raise ValueError(
                f"constant_indices={list(constant_indices)!r}: index {bad[0]!r} must be an integer observation index in "
                f"[0, {obs_dim - 1}]"
            )
        mask[list(constant_indices)] = True
    elif full_layout is not None:
        mask |= full_layout.constant_mask
    for idx in indices.values():
        mask[idx] = True
    clocks = _clocks(clock_indices, full_layout, mask)
    if (mask | np.isin(np.arange(obs_dim), list(clocks))).all():
        raise ValueError(
            "constant_indices: every observation entry is constant or a clock; nothing is left for the model to predict"
        )
    check_model_options(property_features, derived_entries)
    features = _input_features(property_features, indices, full_layout)
    derived = (
        [i for i in full_layout.derived_indices if not mask[i] and i not in clocks] if derived_entries and full_layout else []
    )
    return ObservationRoles(indices, mask, clocks, space, features, derived)


def check_model_options(property_features: str | Mapping[str, str] | None, derived_entries: str | None) -> None:
    """Refuse a ``property_features`` or ``derived_entries`` value that no env could accept (the property
    names are checked against the env by :func:`resolve_observation_roles`).

    :raises ValueError: naming the ``model_kwargs`` key, the value and what is allowed.
    """
    spec = property_features
    if isinstance(spec, str) and spec != FROM_ENV:
        raise ValueError(
            f"model_kwargs['property_features']={spec!r}: allowed are {FROM_ENV!r} (the env layout's property_features), None "
            f"or a mapping property name -> one of {list(PROPERTY_FEATURES)}"
        )
    if isinstance(spec, Mapping):
        for name, kind in spec.items():
            if kind not in PROPERTY_FEATURES:
                raise ValueError(
                    f"model_kwargs['property_features'][{str(name)!r}]={kind!r}: allowed are {list(PROPERTY_FEATURES)}"
                )
    elif not (spec is None or isinstance(spec, str)):
        raise ValueError(
            f"model_kwargs['property_features']={spec!r}: expected {FROM_ENV!r}, None or a mapping property name -> transform"
        )
    if derived_entries not in (None, FROM_ENV):
        raise ValueError(
            f"model_kwargs['derived_entries']={derived_entries!r}: allowed are {FROM_ENV!r} (the env layout's derived entries) or None"
        )


def _input_features(
    spec: str | Mapping[str, str] | None, indices: Mapping[str, int], layout: ObservationLayout | None
) -> dict[int, tuple[str, float, float]]:
    """``property_features`` resolved to ``observation index -> (kind, scale, offset)`` of every property."""
    if spec is None:
        kinds = {}
    elif isinstance(spec, str):  # FROM_ENV (check_model_options)
        kinds = {n: layout.property_feature(n) for n in indices} if layout is not None else {}
    else:
        kinds = {str(n): k for n, k in spec.items()}
        for name in kinds:
            if name not in indices:
                raise ValueError(
                    f"model_kwargs['property_features'] names {name!r}, which is not a known property; known are {sorted(indices)}"
                )
    out = {}
    for name in indices:
        kind, i = kinds.get(name, "identity"), indices[name]
        scale, offset = (float(layout.scale[i]), float(layout.offset[i])) if layout is not None else (1.0, 0.0)
        out[i] = (kind, scale, offset)
    return out


def _property_indices(
    property_indices: Mapping[str, int] | None, layout: ObservationLayout | None, obs_dim: int
) -> dict[str, int]:
    if property_indices is None:
        indices = dict(layout.property_indices) if layout is not None else {}
    elif not isinstance(property_indices, Mapping):
        raise ValueError(f"property_indices={property_indices!r}: expected a mapping name -> observation index")
    else:
        indices = {str(k): v for k, v in property_indices.items()}
    for name, idx in indices.items():
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= int(idx) < obs_dim:
            raise ValueError(f"property_indices[{name!r}]={idx!r}: must be an integer index in [0, {obs_dim - 1}]")
    if len(set(int(i) for i in indices.values())) != len(indices):
        raise ValueError(f"property_indices={indices!r}: indices overlap; each property needs its own observation entry")
    return {name: int(idx) for name, idx in indices.items()}


def _counterfactual_space(
    spec: str | Mapping[str, DistributionLike] | None,
    indices: Mapping[str, int],
    test_distributions: Mapping[str, PropertyDistribution] | None,
    layout: ObservationLayout | None,
) -> CounterfactualSpace | None:
    """``M`` from ``counterfactual_space``; ``None`` when none is asked for or none is known."""
    allowed = (
        f"allowed are {FROM_ENV!r} (the env's test distributions), {AUTO!r} (built from the replay buffer), "
        "None or a mapping name -> distribution"
    )
    if spec is None:
        return None
    names = None
    if isinstance(spec, str):
        if spec not in (FROM_ENV, AUTO):
            raise ValueError(f"counterfactual_space={spec!r}: {allowed}")
        if spec == AUTO:
            # every property; its distribution comes from the data, at the first refit
            dists, names = {}, list(indices)
        elif not test_distributions:
            return None
        else:
            dists = dict(test_distributions)
    elif isinstance(spec, Mapping):
        if not spec:
            # Names no property: CausalDyna would train as MBPO, which is a choice to make by name.
            raise ValueError(
                f"counterfactual_space={spec!r}: an empty mapping names no property; give name -> distribution, "
                f"{FROM_ENV!r}, {AUTO!r}, or None (no intervention: MBPO, or counterfactual_ratio=0)"
            )
        dists = {str(n): as_distribution(v, str(n), f"counterfactual_space[{n!r}]") for n, v in spec.items()}
    else:
        raise ValueError(f"counterfactual_space={spec!r}: {allowed}")
    missing = sorted(set(dists) - set(indices))
    if missing:
        raise ValueError(
            f"counterfactual_space names property {missing[0]!r}, whose observation index is unknown; "
            f"known properties are {sorted(indices)} (give property_indices={{{missing[0]!r}: index}})"
        )
    names = list(dists) if names is None else names
    if not names:
        return None
    maps = {}
    if layout is not None and layout.normalized:
        maps = {n: (float(layout.scale[indices[n]]), float(layout.offset[indices[n]])) for n in names}
    return CounterfactualSpace({n: indices[n] for n in names}, dists, maps)


def _clocks(
    clock_indices: Mapping[int, tuple[float, float | None]] | None, layout: ObservationLayout | None, constant_mask: np.ndarray
) -> dict[int, tuple[float, float | None]]:
    """``clock_indices`` if given (checked against the observation), else the layout's clocks."""
    obs_dim = constant_mask.shape[0]
    if clock_indices is None:
        return dict(layout.clock_indices) if layout is not None else {}
    if not isinstance(clock_indices, Mapping):
        raise ValueError(f"clock_indices={clock_indices!r}: expected a mapping observation index -> (step, end)")
    clocks = {}
    for idx, spec in clock_indices.items():
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= int(idx) < obs_dim:
            raise ValueError(f"clock_indices: key {idx!r} must be an observation index in [0, {obs_dim - 1}]")
        if constant_mask[int(idx)]:
            raise ValueError(f"clock_indices: index {idx} is also a constant or property entry; a clock changes every step")
        clocks[int(idx)] = parse_clock(spec, f"clock_indices[{idx}]")
    return clocks


__all__ = ["AUTO", "FROM_ENV", "ObservationRoles", "resolve_observation_roles"]
