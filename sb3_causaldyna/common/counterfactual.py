"""The counterfactual property space ``M`` and the intervention of the paper's Alg. 1 on branch start states.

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

from sb3_causaldyna_envs.properties import PropertyDistribution


@dataclass(frozen=True)
class CounterfactualSpace:
    """Observation indices and counterfactual distributions of the intervened properties.

    :param indices: property name -> index in the observation.
    :param distributions: property name -> distribution of ``m_CF`` in physical units (same keys as
        ``indices``; with ``counterfactual_space="auto"`` empty until CausalDyna's first refit builds them).
    :param observation_maps: property name -> ``(scale, offset)`` of the env's physical -> observed map
        (``observed = physical * scale + offset``); properties not named are observed as they are.
    """

    indices: Mapping[str, int]
    distributions: Mapping[str, PropertyDistribution]
    observation_maps: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.distributions)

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

    def to_physical(self, name: str, observed: np.ndarray) -> np.ndarray:
        """Physical values (float64) of observed values of property ``name``; the inverse of :meth:`to_observation`."""
        observed = np.asarray(observed, dtype=np.float64)
        if name not in self.observation_maps:
            return observed
        scale, offset = self.observation_maps[name]
        return (observed - offset) / scale

    def intervene(self, obs: th.Tensor, rng: np.random.Generator) -> th.Tensor:
        """Return a copy of ``obs`` (``[n, obs_dim]``) with every property replaced by a fresh draw from ``M``."""
        out = obs.clone()
        for name, dist in self.distributions.items():
            values = self.to_observation(name, dist.sample(rng, size=obs.shape[0]))
            out[:, self.indices[name]] = th.as_tensor(values.astype(np.float32), device=obs.device, dtype=obs.dtype)
        return out


__all__ = ["CounterfactualSpace"]
