"""The counterfactual property space ``M`` and the intervention of the paper's Alg. 1.

A :class:`CounterfactualSpace` knows where each property lives in the observation, which
distribution its counterfactual values come from (in physical units: kg, friction coefficient) and
how the env maps a physical value to its observed value (an env that normalises its observations
declares the map on its :class:`~sb3_causaldyna_envs.ObservationLayout`);
:meth:`CounterfactualSpace.intervene` replaces ``m`` by ``m_CF`` in a batch of start states, writing
exactly what the env would observe for ``m_CF``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch as th

from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.properties import DistributionLike, PropertyDistribution, as_distribution


@dataclass(frozen=True)
class CounterfactualSpace:
    """Observation indices and counterfactual distributions of the intervened properties.

    :param indices: property name -> index in the observation.
    :param distributions: property name -> distribution of ``m_CF`` in physical units (same keys as ``indices``).
    :param observation_maps: property name -> ``(scale, offset)`` of the env's physical -> observed map
        (``observed = physical * scale + offset``); properties not named are observed as they are.
    """

    indices: Mapping[str, int]
    distributions: Mapping[str, PropertyDistribution]
    observation_maps: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.distributions)

    def __setstate__(self, state: dict) -> None:
        # spaces pickled before observation_maps existed (models saved by earlier versions) observe as they are
        object.__setattr__(self, "__dict__", {"observation_maps": {}, **state})

    def to_observation(self, name: str, values: np.ndarray) -> np.ndarray:
        """Observed values (float64) of physical values of property ``name``.

        The same float64 operations as :meth:`ObservationLayout.to_observation`, so the float32 cast
        equals bit for bit what the env observes after ``reset(options={name: value})``.
        """
        values = np.asarray(values, dtype=np.float64)
        if name not in self.observation_maps:
            return values
        scale, offset = self.observation_maps[name]
        return values * scale + offset

    def intervene(self, obs: th.Tensor, rng: np.random.Generator) -> th.Tensor:
        """Return a copy of ``obs`` (``[n, obs_dim]``) with every property replaced by a fresh draw from ``M``."""
        out = obs.clone()
        for name, dist in self.distributions.items():
            values = self.to_observation(name, dist.sample(rng, size=obs.shape[0]))
            out[:, self.indices[name]] = th.as_tensor(values.astype(np.float32), device=obs.device, dtype=obs.dtype)
        return out


def build_counterfactual_space(
    spec: str | Mapping[str, DistributionLike] | None,
    property_indices: Mapping[str, int] | None,
    env_indices: Mapping[str, int] | None,
    env_space: Mapping[str, PropertyDistribution] | None,
    obs_dim: int,
    layout: ObservationLayout | None = None,
) -> CounterfactualSpace | None:
    """Resolve the user's ``counterfactual_space`` / ``property_indices`` against what the env declares.

    :param spec: ``"env"`` (the env's declared space), ``None`` (no intervention) or an explicit
        ``name -> distribution`` mapping.
    :param property_indices: explicit ``name -> observation index`` (overrides the env's layout).
    :param env_indices: the env's ``name -> index`` (``None`` if it declares none).
    :param env_space: the env's declared counterfactual space (``None`` if it declares none).
    :param obs_dim: observation width, to check indices.
    :param layout: the env's observation layout, whose physical -> observed map the intervention
        uses (``None``: properties are observed in physical units).
    :return: the resolved space, or ``None`` when no property is known (the algorithm then acts as MBPO).
    """
    if spec is None:
        return None
    indices = dict(env_indices or {})
    if property_indices is not None:
        if not isinstance(property_indices, Mapping):
            raise ValueError(f"property_indices={property_indices!r}: expected a mapping name -> observation index")
        indices = {str(k): v for k, v in property_indices.items()}
    for name, idx in indices.items():
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= int(idx) < obs_dim:
            raise ValueError(f"property_indices[{name!r}]={idx!r}: must be an integer index in [0, {obs_dim - 1}]")
    if len(set(int(i) for i in indices.values())) != len(indices):
        raise ValueError(f"property_indices={indices!r}: indices overlap; each property needs its own observation entry")
    if isinstance(spec, str):
        if spec != "env":
            raise ValueError(f"counterfactual_space={spec!r}: allowed are 'env', None or a mapping name -> distribution")
        if not env_space:
            return None
        dists = dict(env_space)
    elif isinstance(spec, Mapping):
        dists = {str(n): as_distribution(v, str(n), f"counterfactual_space[{n!r}]") for n, v in spec.items()}
    else:
        raise ValueError(f"counterfactual_space={spec!r}: allowed are 'env', None or a mapping name -> distribution")
    missing = sorted(set(dists) - set(indices))
    if missing:
        raise ValueError(
            f"counterfactual_space names property {missing[0]!r}, whose observation index is unknown; "
            f"known properties are {sorted(indices)} (give property_indices={{{missing[0]!r}: index}})"
        )
    if not dists:
        return None
    maps = {}
    if layout is not None and layout.normalized:
        maps = {n: (float(layout.scale[indices[n]]), float(layout.offset[indices[n]])) for n in dists}
    return CounterfactualSpace({n: int(indices[n]) for n in dists}, dists, maps)
