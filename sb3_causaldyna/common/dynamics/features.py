"""Input features of the world model: a declared transform of each property's physical value.

A mass acts on the dynamics as ``F / m``: fed ``1 / m``, a network has a linear dependence to learn
and to extrapolate, instead of a hyperbola it saw only a piece of. The env declares the transform per
property (``ObservationLayout.property_features``); the observation, the replay buffer and the
counterfactual intervention keep the physical value through the layout's map: only what the
ensemble sees as its input changes.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch as th

from sb3_causaldyna_envs.layout import PROPERTY_FEATURES

#: ``kind -> f(physical)``, in torch; the names are :data:`~sb3_causaldyna_envs.layout.PROPERTY_FEATURES`.
_TRANSFORMS = {"identity": lambda x: x, "inverse": th.reciprocal, "log": th.log}
assert set(_TRANSFORMS) == set(PROPERTY_FEATURES)


class InputFeatures:
    """Replaces observation entries by a transform of their physical value.

    :param features: observation index -> ``(kind, scale, offset)``, where ``observed = physical *
        scale + offset`` (the layout's map; ``(kind, 1.0, 0.0)`` for entries observed in physical
        units) and ``kind`` is one of :data:`~sb3_causaldyna_envs.layout.PROPERTY_FEATURES`.
        ``"identity"`` entries are left out (nothing to do).
    """

    def __init__(self, features: Mapping[int, tuple[str, float, float]] | None = None):
        items = sorted((int(i), (str(k), float(a), float(b))) for i, (k, a, b) in (features or {}).items())
        for i, (kind, scale, _) in items:
            if kind not in _TRANSFORMS:
                raise ValueError(f"property feature of entry {i}: {kind!r}; allowed are {list(PROPERTY_FEATURES)}")
            if scale == 0:
                raise ValueError(f"property feature of entry {i}: scale 0 has no inverse map to physical values")
        self.spec = {i: spec for i, spec in items if spec[0] != "identity"}
        self._tensors: dict[th.device, tuple[th.Tensor, th.Tensor, th.Tensor]] = {}

    def _on(self, device: th.device) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        if device not in self._tensors:
            idx = th.as_tensor(list(self.spec), dtype=th.long, device=device)
            scale = th.as_tensor([a for _, a, _ in self.spec.values()], dtype=th.float32, device=device)
            offset = th.as_tensor([b for _, _, b in self.spec.values()], dtype=th.float32, device=device)
            self._tensors[device] = (idx, scale, offset)
        return self._tensors[device]

    def __call__(self, obs: th.Tensor) -> th.Tensor:
        """``obs`` ``[n, obs_dim]`` with the declared entries replaced by their features (a new tensor;
        ``obs`` itself is returned when there is nothing to replace)."""
        if not self.spec:
            return obs
        idx, scale, offset = self._on(obs.device)
        physical = (obs[:, idx] - offset) / scale
        columns = [_TRANSFORMS[kind](physical[:, j : j + 1]) for j, (kind, _, _) in enumerate(self.spec.values())]
        out = obs.clone()
        out[:, idx] = th.cat(columns, 1).to(obs.dtype)
        return out


__all__ = ["InputFeatures"]
