"""Reading SB3's (real) ``ReplayBuffer`` as the model fit needs it."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer


def real_terminal_count(buffer: ReplayBuffer) -> int:
    """Number of true terminal transitions in an SB3 ``ReplayBuffer``: done, and not a time-out
    (when the buffer tells time-outs apart)."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    dones = buffer.dones[:n] > 0
    if getattr(buffer, "handle_timeout_termination", False):
        dones &= buffer.timeouts[:n] == 0
    return int(dones.sum())


def real_episode_count(buffer: ReplayBuffer) -> int:
    """Number of episodes, whole or in part, that the transitions of an SB3 ``ReplayBuffer`` come from:
    the episode ends it holds (terminations and time-outs), plus, per env, the episode still running at
    its newest transition."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    if n == 0:
        return 0
    dones = buffer.dones[:n] > 0
    newest = (buffer.pos - 1) % buffer.buffer_size
    return int(dones.sum() + (~dones[newest]).sum())


def real_transitions(buffer: ReplayBuffer) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All transitions stored in an SB3 ``ReplayBuffer``, flattened over envs:
    ``(obs, actions, next_obs, rewards)`` as ``[N, dim]`` arrays (rewards ``[N]``)."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    obs = buffer.observations[:n].reshape(n * buffer.n_envs, -1)
    next_obs = buffer.next_observations[:n].reshape(n * buffer.n_envs, -1)
    actions = buffer.actions[:n].reshape(n * buffer.n_envs, -1)
    rewards = buffer.rewards[:n].reshape(-1)
    return obs, actions, next_obs, rewards


__all__ = ["real_episode_count", "real_terminal_count", "real_transitions"]
