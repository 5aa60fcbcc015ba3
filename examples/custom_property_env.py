"""A property env of your own, with its ObservationLayout, trained with CausalDyna.

CausalDyna needs to know three things about an env: where the time-invariant object properties
sit in the observation (and which entries never change within an episode), which property values
to imagine (``M``), and the reward of an imagined transition. ``sb3_causaldyna_envs.PropertyEnv``
is the contract that declares them (see ``sb3_causaldyna_envs/base.py``); this file follows it with
a block sliding on a line whose observed friction damps its motion::

    python examples/custom_property_env.py                    # 10k env steps: a minute or two
    python examples/custom_property_env.py --timesteps 600    # a smoke run: seconds

The budget can also come from the environment: ``CAUSALDYNA_EXAMPLE_TIMESTEPS=600``.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_checker import check_env

from sb3_causaldyna import CausalDyna
from sb3_causaldyna.evaluation import summarize_sweep, sweep_fractional_success
from sb3_causaldyna_envs import ObservationLayout, PropertyEnv, PropertyPreset, Uniform
from sb3_causaldyna_envs.base import episode_end_info


class SlidingBlockEnv(PropertyEnv):
    """Push a block along a line onto a goal; the observed friction coefficient damps its velocity.

    Dynamics (``dt = 0.1``): ``v' = v + dt (F - drag * friction * v)``, ``x' = clip(x + dt v', -1, 1)``
    with ``F = max_force * action``. On more friction the block is slower to start and to stop, so a
    policy that ignores the friction misses the goal.

    :param preset: ``"ood"`` (train on friction U[0.5, 1.0], test and imagine U[1.0, 2.0]) or ``None``.
    :param episode_steps: steps per episode (truncation only).
    :param properties: overrides of the training distribution, e.g. ``friction=Uniform(0.5, 0.8)``.
    """

    dt: ClassVar[float] = 0.1
    max_force: ClassVar[float] = 2.0
    drag: ClassVar[float] = 2.0
    half_width: ClassVar[float] = 0.1
    success_threshold: ClassVar[float] = 0.9

    # The layout: name -> size in observation order. The goal and the friction are constant within an
    # episode: the dynamics model copies them through instead of predicting them, so a counterfactual
    # friction stays exactly what was imagined for all K steps of a rollout. Properties are size-1
    # fields and are constant by definition (build() adds them to the constant set).
    observation_layout = ObservationLayout.build(
        [("time_left", 1), ("position", 1), ("velocity", 1), ("goal", 1), ("friction", 1)],
        constant=["goal"],
        properties=["friction"],
    )
    # Every property in the observation with its value when no preset or argument sets it.
    default_properties: ClassVar[dict[str, float]] = {"friction": 0.75}
    # A preset is a training distribution, a test distribution (env.unwrapped.test_distributions:
    # what evaluations on the test distribution draw from, and CausalDyna's default M through
    # counterfactual_space="env") and the sweep grid (env.unwrapped.evaluation_values, read by
    # sweep_fractional_success).
    presets: ClassVar[dict[str, PropertyPreset]] = {
        "ood": PropertyPreset(
            train={"friction": Uniform(0.5, 1.0)},
            test={"friction": Uniform(1.0, 2.0)},
            evaluation_values={"friction": (0.5, 0.75, 1.0, 1.25, 1.5, 2.0)},
        )
    }
    default_preset = "ood"

    def __init__(self, preset: str | None = "ood", episode_steps: int = 30, **properties: Any):
        super().__init__(preset=preset, **properties)
        if isinstance(episode_steps, bool) or not isinstance(episode_steps, (int, np.integer)) or episode_steps < 1:
            raise ValueError(f"episode_steps={episode_steps!r}: must be an integer >= 1")
        self.episode_steps = int(episode_steps)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.observation_layout.size,), np.float32)
        self._slices = self.observation_layout.slices
        self._x = self._v = self._goal = 0.0
        self._t = 0
        self._successes: list[float] = []

    def _obs(self) -> np.ndarray:
        time_left = (self.episode_steps - self._t) * self.dt
        return np.array([time_left, self._x, self._v, self._goal, self.properties["friction"]], dtype=np.float32)

    def _success(self, obs: np.ndarray) -> np.ndarray:
        """Fractional success of a batch of observations: the overlap of block and goal over the goal's width."""
        gap = np.abs(obs[:, self._slices["position"]] - obs[:, self._slices["goal"]])[:, 0]
        return np.clip(2.0 * self.half_width - gap, 0.0, None) / (2.0 * self.half_width)

    def _reset_simulation(self, properties: dict[str, float]) -> tuple[np.ndarray, dict]:
        # PropertyEnv.reset() has drawn the properties (or taken reset(options={"friction": v})).
        self._t, self._successes = 0, []
        self._x, self._v = float(self.np_random.uniform(-0.2, 0.2)), 0.0
        self._goal = float(self.np_random.choice([-1.0, 1.0]) * self.np_random.uniform(0.4, 0.8))
        obs = self._obs()
        return obs, {"fractional_success": float(self._success(obs[None])[0]), **properties}

    def step(self, action: np.ndarray):
        action = self._check_action(action)  # refuses non-finite or wrongly shaped actions
        obs = self._obs()
        force = self.max_force * float(np.clip(action, -1.0, 1.0)[0])
        self._v += self.dt * (force - self.drag * self.properties["friction"] * self._v)
        self._x = float(np.clip(self._x + self.dt * self._v, -1.0, 1.0))
        self._t += 1
        next_obs = self._obs()
        reward = float(self.compute_transition_reward(obs[None], np.asarray(action, np.float32)[None], next_obs[None])[0])
        success = float(self._success(next_obs[None])[0])
        self._successes.append(success)
        truncated = self._t >= self.episode_steps
        info = {"fractional_success": success, **self.properties}
        if truncated:  # is_success and the paper's episode score, on the last step
            info.update(episode_end_info(self._successes, self.success_threshold))
        return next_obs, reward, False, truncated, info

    def compute_transition_reward(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """The reward of a batch of transitions from the observations alone, as ``step()`` computes it:
        CausalDyna scores its imagined transitions with it (else it would learn a reward head)."""
        obs, next_obs = np.asarray(obs), np.asarray(next_obs)
        goal = obs[:, self._slices["goal"]]
        before = np.abs(obs[:, self._slices["position"]] - goal)[:, 0]
        after = np.abs(next_obs[:, self._slices["position"]] - goal)[:, 0]
        return (5.0 * (before - after) + self._success(next_obs)).astype(np.float32)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--timesteps",
        type=int,
        default=int(os.environ.get("CAUSALDYNA_EXAMPLE_TIMESTEPS", 10_000)),
        help="env steps to train (default: $CAUSALDYNA_EXAMPLE_TIMESTEPS or 10000)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=5, help="episodes per friction value in the final sweep")
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        parser.error(f"--timesteps={args.timesteps}: must be >= 1")
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes}: must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    th.set_num_threads(1)

    env = SlidingBlockEnv()
    check_env(env)  # SB3's checker: spaces, seeding, step/reset signatures
    layout = env.observation_layout
    print("layout:", {name: (sl.start, sl.stop) for name, sl in layout.slices.items()})
    print("constant entries:", np.flatnonzero(layout.constant_mask).tolist(), "properties:", layout.property_indices)
    print("test distributions (CausalDyna's default M):", env.test_distributions)

    # CausalDyna reads the layout, the test distributions (its default M) and compute_transition_reward from env.unwrapped.
    model = CausalDyna(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        learning_starts=min(300, args.timesteps // 2),
        batch_size=128,
        gradient_steps=1,
        gamma=0.95,
        policy_kwargs=dict(net_arch=[64, 64]),
        counterfactual_ratio=0.2,
        rollout_length=5,
        model_train_freq=250,
        model_kwargs=dict(ensemble_size=3, n_elites=2, net_arch=(64, 64)),
        seed=args.seed,
    )
    model.learn(args.timesteps)

    eval_env = SlidingBlockEnv()
    sweep = sweep_fractional_success(model, eval_env, n_episodes=args.episodes, seed=1_000)
    print(sweep.groupby("value")["fsr"].mean().rename("mean FSR").to_string())
    groups = summarize_sweep(sweep, eval_env, "ood")
    print(", ".join(f"FSR {group} {fsr:.3f}" for group, fsr in groups.items()))
    return groups


if __name__ == "__main__":
    main()
