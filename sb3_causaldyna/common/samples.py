"""Operations on SB3's ``ReplayBufferSamples``: one draw split into batches, real and model rows joined."""

from __future__ import annotations

import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples


def split_samples(data: ReplayBufferSamples, n: int) -> list[ReplayBufferSamples]:
    """``data`` split into ``n`` equal consecutive batches (its rows must be a multiple of ``n``)."""
    fields = [None if f is None else f.chunk(n) for f in data]
    return [ReplayBufferSamples(*(None if f is None else f[i] for f in fields)) for i in range(n)]


def concat_samples(real: ReplayBufferSamples, model: ReplayBufferSamples, gamma: float) -> ReplayBufferSamples:
    """One batch of real rows followed by model rows. Model transitions are one-step, so where the
    real buffer is n-step (``discounts`` set) their discount is ``gamma``."""
    discounts = None
    if real.discounts is not None:
        n_model = model.observations.shape[0]
        discounts = th.cat([real.discounts, th.full((n_model, 1), gamma, device=real.discounts.device)])
    return ReplayBufferSamples(
        th.cat([real.observations, model.observations]),
        th.cat([real.actions, model.actions]),
        th.cat([real.next_observations, model.next_observations]),
        th.cat([real.dones, model.dones]),
        th.cat([real.rewards, model.rewards]),
        discounts,
    )


__all__ = ["concat_samples", "split_samples"]
