"""Branched model rollouts (the rollout step of MBPO, and of CausalDyna's Alg. 1).

:func:`branched_rollouts` runs ``K`` model steps from every start state, the policy acting, and
hands every step's transitions to ``store``. A branch ends after a transition that terminates or
truncates (a clock reaches its end), or at a prediction the model env drops; the others go on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch as th

from sb3_causaldyna.common.model_env import ModelEnv, ModelStep


class RolloutStep(NamedTuple):
    """The transitions one model step adds to a refit's rollouts."""

    #: The valid transitions of the step (see :class:`~sb3_causaldyna.common.model_env.ModelStep`).
    step: ModelStep
    #: ``[m]`` True for transitions of counterfactual branches.
    counterfactual: th.Tensor
    #: ``[m]`` index of the branch (row of the start states) each transition belongs to.
    branch: th.Tensor


@dataclass(frozen=True)
class RolloutCounts:
    """What a refit's rollouts stored."""

    #: Transitions stored.
    transitions: int
    #: Of those, transitions of counterfactual branches.
    counterfactual: int
    #: Of those, terminal transitions (``done = 1``).
    terminated: int
    #: Of those, transitions where a clock reached its end (``done = 0``).
    truncated: int
    #: Planned steps not run because their branch had terminated or truncated before.
    ended_early: int
    #: Branches whose first prediction was valid (stored); the others stored nothing.
    started: int = 0
    #: Of those, counterfactual branches.
    started_counterfactual: int = 0


def branched_rollouts(
    model_env: ModelEnv,
    policy: Callable[[th.Tensor], th.Tensor],
    start_states: th.Tensor,
    horizon: int,
    store: Callable[[RolloutStep], None],
    n_counterfactual: int = 0,
    chunk_size: int = 4096,
) -> RolloutCounts:
    """Run a branch of ``horizon`` model steps from each row of ``start_states``.

    Branches run in chunks of ``chunk_size`` through all their steps, so that a chunk's activations
    stay in the CPU cache. At every step a chunk's rows are shuffled (one ``torch.randperm``) before
    the policy acts, which gives each sample a random elite of the model env.

    :param model_env: the fitted model as an env.
    :param policy: actions ``[n, action_dim]`` (in [-1, 1]) for states ``[n, obs_dim]``.
    :param start_states: ``[N, obs_dim]`` start states, one branch each.
    :param horizon: ``K``, steps per branch.
    :param store: called with every step's transitions, in order.
    :param n_counterfactual: the first ``n_counterfactual`` branches are counterfactual (their
        transitions are flagged so).
    :param chunk_size: branches run together.
    """
    device = start_states.device
    n = start_states.shape[0]
    # Counted as tensors: no device synchronisation per step.
    zero = th.zeros((), dtype=th.long, device=device)
    stored, stored_cf, terminated, truncated, ended_early = zero, zero, zero, zero, zero
    started, started_cf = zero, zero
    for lo in range(0, n, chunk_size):
        state = start_states[lo : lo + chunk_size]
        branch = th.arange(lo, lo + state.shape[0], device=device)
        for step in range(horizon):
            order = th.randperm(state.shape[0], device=device)
            state, branch = state[order], branch[order]
            out = model_env.step(state, policy(state))
            if out.kept is not None:
                branch = branch[out.kept]
            counterfactual = branch < n_counterfactual
            store(RolloutStep(out, counterfactual, branch))
            stored = stored + out.obs.shape[0]
            stored_cf = stored_cf + counterfactual.sum()
            if step == 0:
                started, started_cf = started + out.obs.shape[0], started_cf + counterfactual.sum()
            ended = out.terminated | out.truncated
            terminated = terminated + out.terminated.sum()
            truncated = truncated + out.truncated.sum()
            ended_early = ended_early + ended.sum() * (horizon - 1 - step)
            alive = ~ended
            state, branch = out.next_obs[alive], branch[alive]
            if state.shape[0] == 0:
                break
    return RolloutCounts(
        int(stored), int(stored_cf), int(terminated), int(truncated), int(ended_early), int(started), int(started_cf)
    )


__all__ = ["RolloutCounts", "RolloutStep", "branched_rollouts"]
