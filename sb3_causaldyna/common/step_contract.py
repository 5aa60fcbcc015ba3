"""A clear error where an env breaks Gymnasium's step contract, before SB3's wrappers fail on it.

SB3's ``Monitor`` turns a reward of shape ``(1,)`` into ``TypeError: only 0-dimensional arrays can be converted
to Python scalars``, and ``DummyVecEnv`` an observation of the wrong shape into a numpy broadcast error: neither
names the env's step as the cause. :class:`StepContract` sits innermost (under the ``Monitor`` that
``_wrap_env`` adds) and names what the step returned against what the spaces declare.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class StepContract(gym.Wrapper):
    """Check each ``reset``'s and ``step``'s observation shape and that each reward is a scalar.

    The checks are a shape comparison and an ``ndim`` per call: negligible beside a physics step.

    :param env: the env, as given by the user (not yet wrapped by SB3).
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        #: the observation shape a Box space declares (other spaces are not checked)
        self._shape = env.observation_space.shape if isinstance(env.observation_space, gym.spaces.Box) else None

    def _check_obs(self, obs: Any, where: str) -> None:
        if self._shape is not None and np.shape(obs) != self._shape:
            raise ValueError(
                f"{where} returned an observation of shape {np.shape(obs)}, but the env's observation_space is "
                f"{self.observation_space} (shape {self._shape}): the env breaks its own observation space"
            )

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self._check_obs(obs, "env.reset()")
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._check_obs(obs, "env.step()")
        if np.ndim(reward) != 0:
            raise ValueError(
                f"env.step() returned reward={reward!r} of shape {np.shape(reward)}: Gymnasium's step returns a scalar "
                "reward (a Python or numpy number); return float(reward)"
            )
        return obs, reward, terminated, truncated, info


__all__ = ["StepContract"]
