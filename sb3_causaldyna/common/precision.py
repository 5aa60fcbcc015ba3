"""Reduced-precision compute (``precision="bfloat16"``): autocast, with float32 output layers.

Autocast runs the matrix products in bfloat16, whose 8-bit mantissa rounds a Q-value of 25 to a
multiple of 0.125. The networks' output layers (the critics' Q heads, the actor's mean and
log-std heads, the ensemble's mean/log-variance head) are small, so they run in float32 on float32
inputs: the hidden layers get bfloat16's speed, the outputs keep float32's resolution.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator

import torch as th
from torch import nn
from torch.nn import functional as F

#: Allowed values of ``precision`` and the compute dtype each stands for (None: plain float32).
PRECISIONS: dict[str, th.dtype | None] = {"float32": None, "bfloat16": th.bfloat16}


def autocast(device: th.device | str, dtype: th.dtype | None) -> contextlib.AbstractContextManager:
    """``torch.autocast`` to ``dtype`` on ``device``'s type, or nothing when ``dtype`` is None."""
    if dtype is None:
        return contextlib.nullcontext()
    return th.autocast(th.device(device).type, dtype=dtype)


def float32_forward(x: th.Tensor, forward) -> th.Tensor:
    """``forward(x)`` in float32 even inside an autocast region (``x`` cast up first)."""
    if not th.is_autocast_enabled(x.device.type):
        return forward(x)
    with th.autocast(x.device.type, enabled=False):
        return forward(x.float())


def _float32_linear(layer: nn.Linear, x: th.Tensor) -> th.Tensor:
    return float32_forward(x, lambda v: F.linear(v, layer.weight, layer.bias))


@contextlib.contextmanager
def float32_layers(layers: Iterable[nn.Module]) -> Iterator[None]:
    """Within the block, the given ``nn.Linear`` layers compute in float32 under autocast (their
    ``forward`` is overridden on the instance and restored afterwards; other modules are ignored)."""
    patched = [layer for layer in layers if type(layer) is nn.Linear and "forward" not in vars(layer)]
    for layer in patched:
        layer.forward = _float32_linear.__get__(layer)  # bound: forward(x) -> _float32_linear(layer, x)
    try:
        yield
    finally:
        for layer in patched:
            del layer.forward


def sac_output_layers(policy) -> list[nn.Module]:
    """The output layers of an SB3 SAC policy: the actor's ``mu``/``log_std`` and each Q-network's
    (critic and target) last module."""
    layers = [getattr(policy.actor, "mu", None), getattr(policy.actor, "log_std", None)]
    for critic in (policy.critic, policy.critic_target):
        layers += [q_net[-1] for q_net in getattr(critic, "q_networks", []) if isinstance(q_net, nn.Sequential)]
    return [layer for layer in layers if layer is not None]


__all__ = ["PRECISIONS", "autocast", "float32_forward", "float32_layers", "sac_output_layers"]
