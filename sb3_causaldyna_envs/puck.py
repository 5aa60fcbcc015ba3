"""A small, fast env whose dynamics depend on an observed mass: a puck pushed to a goal.

It exists so that the algorithms can be tested and compared in seconds: everything that makes the
TriFinger tasks interesting for CausalDyna (an observed, per-episode mass that scales how an
action moves the object; a goal; fractional success as box overlap; a dense reward computable from
observations) is here, in pure numpy, with no physics engine.

Dynamics (``dt = 0.1`` s): ``v' = v + dt * (F / m - drag * v)``, ``p' = clip(p + dt * v', -1, 1)``,
with the force ``F = max_force * action``. A heavier puck accelerates and brakes more slowly, so a
policy that ignores the mass overshoots or undershoots.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from sb3_causaldyna_envs.base import PropertyEnv, PropertyPreset, episode_end_info
from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.overlap import box_overlap_fraction
from sb3_causaldyna_envs.properties import Choice, Uniform


class PuckMassEnv(PropertyEnv):
    """Push a square puck of observed mass onto a square goal in a 2 x 2 arena.

    :param preset: ``"ood"`` (train mass U[0.5, 1.5], test U[1.5, 4.0]), ``"unbalanced"``
        (masses 0.25 / 1.0 / 3.0 at 5% / 90% / 5%, test on the tail values) or ``None``.
    :param episode_steps: steps per episode (truncation only).
    :param render_mode: ``"rgb_array"`` or ``None``.
    :param properties: overrides of the training distribution, e.g. ``mass=Uniform(1, 2)``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    dt: ClassVar[float] = 0.1
    max_force: ClassVar[float] = 2.0
    drag: ClassVar[float] = 0.5
    half_size: ClassVar[float] = 0.1
    distance_weight: ClassVar[float] = 5.0
    #: ``info["is_success"]`` at an episode's end: fractional success above this (as the TriFinger tasks).
    success_threshold: ClassVar[float] = 0.9

    observation_layout = ObservationLayout.build(
        [("time_left", 1), ("puck_position", 2), ("puck_velocity", 2), ("goal_position", 2), ("mass", 1)],
        constant=["goal_position"],
        properties=["mass"],
        # time_left falls by dt per step; the episode is truncated when it reaches 0.
        clocks={"time_left": (-dt, 0.0)},
        # The mass acts through F / m: a world model fed 1 / m has a linear dependence to learn.
        property_features={"mass": "inverse"},
    )
    default_properties: ClassVar[dict[str, float]] = {"mass": 1.0}
    presets: ClassVar[dict[str, PropertyPreset]] = {
        "ood": PropertyPreset(
            train={"mass": Uniform(0.5, 1.5)},
            test={"mass": Uniform(1.5, 4.0)},
            evaluation_values={"mass": (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)},
        ),
        "unbalanced": PropertyPreset(
            train={"mass": Choice((0.25, 1.0, 3.0), (0.05, 0.9, 0.05))},
            test={"mass": Choice((0.25, 3.0))},
            evaluation_values={"mass": (0.25, 1.0, 3.0)},
        ),
    }
    default_preset = "ood"

    def __init__(self, preset: str | None = "ood", episode_steps: int = 40, render_mode: str | None = None, **properties: Any):
        super().__init__(preset=preset, **properties)
        if isinstance(episode_steps, bool) or not isinstance(episode_steps, (int, np.integer)) or episode_steps < 1:
            raise ValueError(f"episode_steps={episode_steps!r}: must be an integer >= 1")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}; allowed are None or 'rgb_array'")
        self.episode_steps = int(episode_steps)
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.observation_layout.size,), np.float32)
        self._sl = self.observation_layout.slices
        self._pos = np.zeros(2)
        self._vel = np.zeros(2)
        self._goal = np.zeros(2)
        self._t = 0
        self._successes: list[float] = []

    # ----------------------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        time_left = (self.episode_steps - self._t) * self.dt
        return np.concatenate([[time_left], self._pos, self._vel, self._goal, [self.properties["mass"]]]).astype(np.float32)

    def _reset_simulation(self, properties: dict[str, float]) -> tuple[np.ndarray, dict]:
        self._t = 0
        self._successes = []
        self._pos = self.np_random.uniform(-0.3, 0.3, 2)
        self._vel = np.zeros(2)
        self._goal = self.np_random.uniform(-0.8, 0.8, 2)
        obs = self._obs()
        return obs, {"fractional_success": float(self._success(obs[None])[0]), **properties}

    def _success(self, obs: np.ndarray) -> np.ndarray:
        pos, goal = obs[:, self._sl["puck_position"]], obs[:, self._sl["goal_position"]]
        return box_overlap_fraction(pos, self.half_size, goal, self.half_size)

    def step(self, action: np.ndarray):
        action = self._check_action(action)
        force = self.max_force * np.clip(action, -1.0, 1.0)
        obs = self._obs()
        self._vel = self._vel + self.dt * (force / self.properties["mass"] - self.drag * self._vel)
        new_pos = self._pos + self.dt * self._vel
        hit = np.abs(new_pos) > 1.0
        self._vel[hit] = 0.0
        self._pos = np.clip(new_pos, -1.0, 1.0)
        self._t += 1
        next_obs = self._obs()
        reward = float(self.compute_transition_reward(obs[None], np.asarray(action, dtype=np.float32)[None], next_obs[None])[0])
        success = float(self._success(next_obs[None])[0])
        self._successes.append(success)
        truncated = self._t >= self.episode_steps
        info = {"fractional_success": success, **self.properties}
        if truncated:
            info.update(episode_end_info(self._successes, self.success_threshold))
        return next_obs, reward, False, truncated, info

    def compute_transition_reward(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        obs, next_obs = np.asarray(obs), np.asarray(next_obs)
        goal = obs[:, self._sl["goal_position"]]
        before = np.linalg.norm(obs[:, self._sl["puck_position"]] - goal, axis=-1)
        after = np.linalg.norm(next_obs[:, self._sl["puck_position"]] - goal, axis=-1)
        return (self.distance_weight * (before - after) + self._success(next_obs)).astype(np.float32)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        size = 128
        img = np.full((size, size, 3), 255, dtype=np.uint8)

        def paint(center: np.ndarray, color: tuple[int, int, int]) -> None:
            lo = ((center - self.half_size + 1.0) / 2.0 * size).astype(int).clip(0, size)
            hi = ((center + self.half_size + 1.0) / 2.0 * size).astype(int).clip(0, size)
            img[size - hi[1] : size - lo[1], lo[0] : hi[0]] = color

        paint(self._goal, (120, 220, 120))
        paint(self._pos, (40, 60, 200))
        return img
