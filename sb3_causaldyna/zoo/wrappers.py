"""Env wrappers of the zoo: the evaluation env of ``--optimize`` (the test distribution, scored by FSR), and the
recorder of episode FSRs that ``causaldyna-enjoy`` reports."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_causaldyna.evaluation.fractional_success import LAST_N_STEPS, episode_fractional_success


class CounterfactualFSRWrapper(gym.Wrapper):
    """Draw the properties of every episode from the env's test distribution and score it by its FSR.

    What CausalDyna is for is performance on property values the training distribution rarely or
    never shows, so a study must rank hyperparameters there:

    - at every ``reset()`` each property of ``env.unwrapped.test_distributions`` (the unseen range
      of the out-of-distribution presets, the tail values of the unbalanced ones) is drawn from that
      distribution, with the env's own seeded generator (``reset(options={name: distribution})``);
      properties given explicitly in ``options`` win;
    - the reward of every step is 0 except the last one of an episode, which is the episode's
      fractional success (mean of ``info["fractional_success"]`` over its last ``last_n`` steps, as
      :func:`~sb3_causaldyna.evaluation.episode_fractional_success` computes it); if an inner
      :class:`~stable_baselines3.common.monitor.Monitor` reports ``info["episode"]``, its ``"r"`` is
      replaced by that FSR too.

    So the "mean reward" of SB3's ``evaluate_policy`` -- and rl-zoo3's ``TrialEvalCallback``, which
    reports it to Optuna for pruning and returns the last one as the objective -- is the mean FSR on
    the test distribution, without changing rl-zoo3's objective or callbacks. Use it for evaluation
    only: the reward it returns is not a training signal.

    :param env: an env following the :class:`~sb3_causaldyna_envs.PropertyEnv` contract (wrapped or not).
    :param last_n: steps averaged at the end of each episode (the paper's 20).
    :param records: list to append ``{<property>: value, ..., "fsr": fsr}`` to at every episode end
        (default: a new list, :attr:`records`).
    """

    def __init__(self, env: gym.Env, last_n: int = LAST_N_STEPS, records: list[dict[str, float]] | None = None):
        super().__init__(env)
        test = getattr(env.unwrapped, "test_distributions", None)
        if not test:
            raise ValueError(
                f"{type(env.unwrapped).__name__} declares no test_distributions: there is no test distribution to evaluate on"
            )
        self.test_distribution = dict(test)
        self.last_n = int(last_n)
        self.records: list[dict[str, float]] = records if records is not None else []
        self._successes: list[float] = []
        self._properties: dict[str, float] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = {**self.test_distribution, **(options or {})}
        obs, info = self.env.reset(seed=seed, options=options)
        self._successes = []
        self._properties = {name: float(self.env.unwrapped.properties[name]) for name in self.test_distribution}
        return obs, info

    def step(self, action: Any):
        obs, _, terminated, truncated, info = self.env.step(action)
        self._successes.append(float(info["fractional_success"]))
        if not (terminated or truncated):
            return obs, 0.0, terminated, truncated, info
        fsr = episode_fractional_success(self._successes, self.last_n)
        self.records.append({**self._properties, "fsr": fsr})
        info = {**info, "episode_fractional_success": fsr}
        if "episode" in info:
            # evaluate_policy trusts Monitor's episode return over the step rewards
            info["episode"] = {**info["episode"], "r": fsr}
        return obs, fsr, terminated, truncated, info


class EpisodeFSRRecorder(VecEnvWrapper):
    """Collect the fractional success of every episode a VecEnv finishes (``info["episode_fractional_success"]``).

    ``causaldyna-enjoy`` wraps rl-zoo3's test env with it and reports the mean of
    :attr:`episode_fsr`, the paper's metric, beside rl-zoo3's mean reward.

    :param venv: the VecEnv (its envs follow the property-env contract; episodes without the key are skipped).
    """

    KEY = "episode_fractional_success"

    def __init__(self, venv: VecEnv):
        super().__init__(venv)
        self.episode_fsr: list[float] = []

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for done, info in zip(dones, infos, strict=True):
            if done and self.KEY in info:
                self.episode_fsr.append(float(info[self.KEY]))
        return obs, rewards, dones, infos

    def summary(self) -> str | None:
        """``Mean fractional success: m +/- s (n episodes)``, or ``None`` when no episode reported one."""
        if not self.episode_fsr:
            return None
        values = np.asarray(self.episode_fsr)
        return f"Mean fractional success: {values.mean():.2f} +/- {values.std():.2f} ({len(values)} episodes)"
