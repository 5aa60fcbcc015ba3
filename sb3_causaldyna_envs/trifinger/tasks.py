"""The PyBullet TriFinger tasks: PushingMass, PickingMass and PushingFriction.

All three share :class:`TriFingerTaskEnv`: CausalWorld's default pushing or picking task (same
observation content in SI units, joint-position PD control at 250 Hz, dense reward, fractional
success), with the block mass and the block/floor friction as observed per-episode properties.

Observation (float32, 53 entries, see ``observation_layout``): time left (s), 9 joint positions
(rad), 9 joint velocities (rad/s), 3 fingertip positions (m), block position (m, floor-relative),
orientation (quaternion xyzw), linear (m/s) and angular (rad/s) velocity, block size (m), mass (kg),
friction (effective block/floor coefficient), goal position (m) and orientation (xyzw).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import pybullet as p
from gymnasium import spaces

from sb3_causaldyna_envs.base import PropertyEnv, PropertyPreset
from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.properties import Choice, DistributionLike, Uniform
from sb3_causaldyna_envs.trifinger import rewards
from sb3_causaldyna_envs.trifinger.robot import TriFingerRobot, denormalise_action
from sb3_causaldyna_envs.trifinger.scene import Arena

#: Physics time step (s): CausalWorld's 250 Hz.
PHYSICS_DT: float = 1.0 / 250.0
#: Edge length of the block and the goal (m), CausalWorld's Cuboid default.
BLOCK_SIZE: float = 0.065

_MASS_PRESETS = {
    "ood": PropertyPreset(
        train={"mass": Uniform(0.015, 0.045)},
        counterfactual={"mass": Uniform(0.045, 0.1)},
        evaluation_values={"mass": tuple(round(0.01 * k, 2) for k in range(1, 11))},
        description="train on mass U[0.015, 0.045] (CausalWorld space A); test on U[0.045, 0.1] (space B)",
    ),
    "unbalanced": PropertyPreset(
        train={"mass": Choice((0.002, 0.01, 0.05), (0.05, 0.9, 0.05))},
        counterfactual={"mass": Choice((0.002, 0.05))},
        evaluation_values={"mass": (0.002, 0.01, 0.05)},
        description="mass 0.002 / 0.01 / 0.05 kg at 5% / 90% / 5%",
    ),
}
_FRICTION_PRESETS = {
    "ood": PropertyPreset(
        train={"friction": Uniform(0.3, 0.6)},
        counterfactual={"friction": Uniform(0.6, 0.8)},
        evaluation_values={"friction": tuple(round(0.3 + 0.05 * k, 2) for k in range(11))},
        description="train on friction U[0.3, 0.6] (CausalWorld space A); test on U[0.6, 0.8] (space B)",
    ),
    "unbalanced": PropertyPreset(
        train={"friction": Choice((0.3, 0.55, 0.8), (0.05, 0.9, 0.05))},
        counterfactual={"friction": Choice((0.3, 0.8))},
        evaluation_values={"friction": (0.3, 0.55, 0.8)},
        description="friction 0.3 / 0.55 / 0.8 at 5% / 90% / 5%",
    ),
}


class TriFingerTaskEnv(PropertyEnv):
    """A TriFinger edu robot moving one 0.065 m cube to a goal, in its own PyBullet ``DIRECT`` client.

    Action: 9 joint-position targets normalised to ``[-1, 1]`` (CausalWorld's default action mode).
    Each ``step()`` runs ``skip_frame`` physics steps of 4 ms, recomputing the PD torque at each.
    Episodes last ``episode_seconds`` of simulated time and end by truncation only.

    Properties: ``mass`` (kg) of the block, and ``friction``, the *effective* block/floor lateral
    friction coefficient. PyBullet multiplies the two bodies' coefficients; the block's is fixed at
    1.0, so the floor's is set to ``friction`` and ``getDynamicsInfo(block) * getDynamicsInfo(floor)``
    equals the observed value. The finger/block coefficient stays 0.5 x 1.0 = 0.5.

    Goal orientation: identity by default. With ``goal_yaw_range > 0`` the goal yaw is drawn from
    ``U[-goal_yaw_range, goal_yaw_range]``; note that fractional success compares axis-aligned
    boxes, so a rotated goal's box is larger than the cube and an unrotated block can then cover
    only part of it (0.5 at 45 degrees): the block must be turned as well to score 1.

    :param preset: ``"ood"``, ``"unbalanced"`` or ``None`` (every property at its default).
    :param counterfactual_space: overrides the preset's counterfactual space ``M``.
    :param skip_frame: physics steps (4 ms each) per env step; 10 gives 25 Hz, 3 gives 83.3 Hz.
    :param episode_seconds: episode length in simulated seconds (``int(episode_seconds / dt)`` steps).
    :param dense_reward_weights: weights of the task's dense terms (default: CausalWorld's).
    :param fractional_reward_weight: weight of the fractional success in the reward.
    :param goal_yaw_range: half-width (rad) of the goal's yaw distribution.
    :param render_mode: ``"rgb_array"`` or ``None``.
    :param properties: overrides of the training distributions, e.g. ``mass=0.05``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 25}
    task: ClassVar[str] = "pushing"
    #: Size of the pictures ``render()`` returns (pixels); may be changed per instance.
    render_width: int = 320
    render_height: int = 240
    observation_layout = ObservationLayout.build(
        [
            ("time_left", 1),
            ("joint_positions", 9),
            ("joint_velocities", 9),
            ("fingertip_positions", 9),
            ("object_position", 3),
            ("object_orientation", 4),
            ("object_linear_velocity", 3),
            ("object_angular_velocity", 3),
            ("object_size", 3),
            ("mass", 1),
            ("friction", 1),
            ("goal_position", 3),
            ("goal_orientation", 4),
        ],
        constant=["object_size", "goal_position", "goal_orientation"],
        properties=["mass", "friction"],
    )
    #: Block mass 0.02 kg (CausalWorld's pushing/picking value); friction 1.0 x 0.5 as CausalWorld.
    default_properties: ClassVar[dict[str, float]] = {"mass": 0.02, "friction": 0.5}
    default_preset = "ood"

    def __init__(
        self,
        preset: str | None = "ood",
        counterfactual_space: Mapping[str, DistributionLike] | None = None,
        *,
        skip_frame: int = 10,
        episode_seconds: float = 10.0,
        dense_reward_weights: Sequence[float] | None = None,
        fractional_reward_weight: float = 1.0,
        goal_yaw_range: float = 0.0,
        render_mode: str | None = None,
        **properties: Any,
    ):
        super().__init__(preset=preset, counterfactual_space=counterfactual_space, **properties)
        if isinstance(skip_frame, bool) or not isinstance(skip_frame, (int, np.integer)) or skip_frame < 1:
            raise ValueError(f"skip_frame={skip_frame!r}: must be an integer >= 1 (physics steps of 4 ms per env step)")
        self.skip_frame = int(skip_frame)
        self.dt = self.skip_frame * PHYSICS_DT
        if not (math.isfinite(episode_seconds) and episode_seconds >= self.dt):
            raise ValueError(f"episode_seconds={episode_seconds!r}: must be finite and >= one env step ({self.dt} s)")
        self.episode_seconds = float(episode_seconds)
        self.episode_steps = int(self.episode_seconds / self.dt + 1e-9)
        default_weights = rewards.DEFAULT_WEIGHTS[self.task]
        weights = default_weights if dense_reward_weights is None else tuple(float(w) for w in dense_reward_weights)
        if len(weights) != len(default_weights) or not all(math.isfinite(w) for w in weights):
            raise ValueError(
                f"dense_reward_weights={dense_reward_weights!r}: the {self.task} task needs "
                f"{len(default_weights)} finite weights, e.g. {list(default_weights)}"
            )
        self.dense_reward_weights = weights
        if not math.isfinite(fractional_reward_weight):
            raise ValueError(f"fractional_reward_weight={fractional_reward_weight!r}: must be finite")
        self.fractional_reward_weight = float(fractional_reward_weight)
        if not (math.isfinite(goal_yaw_range) and 0 <= goal_yaw_range <= math.pi):
            raise ValueError(f"goal_yaw_range={goal_yaw_range!r}: must be in [0, pi] radians")
        self.goal_yaw_range = float(goal_yaw_range)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}: allowed are None or 'rgb_array'")
        self.render_mode = render_mode

        self.action_space = spaces.Box(-1.0, 1.0, (9,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.observation_layout.size,), np.float32)
        self._sl = self.observation_layout.slices

        self._client: int | None = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self._client)
        p.setTimeStep(PHYSICS_DT, physicsClientId=self._client)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=self._client)
        self.robot = TriFingerRobot(self._client)
        self.block_size = np.full(3, BLOCK_SIZE)
        self.arena = Arena(self._client, self.block_size, self.properties["mass"], self.properties["friction"])
        self.arena.ignore_wall_contacts(self.robot.body, range(-1, p.getNumJoints(self.robot.body, physicsClientId=self._client)))
        self._t = 0
        self._obs = np.zeros(self.observation_layout.size)
        self._last_obs = self._obs.astype(np.float32)

    # ----------------------------------------------------------------------------------------
    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Block start position and goal position of a new episode."""
        raise NotImplementedError

    def _reset_simulation(self, properties: dict[str, float]) -> tuple[np.ndarray, dict]:
        self._t = 0
        self.arena.set_properties(properties["mass"], properties["friction"])
        block_position, goal_position = self._sample_start()
        yaw = self.np_random.uniform(-self.goal_yaw_range, self.goal_yaw_range) if self.goal_yaw_range > 0 else 0.0
        goal_orientation = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        self.robot.reset()
        self.arena.reset(block_position, goal_position, goal_orientation)
        s, o = self._sl, self._obs
        o[s["object_size"]] = self.block_size
        o[s["mass"]] = properties["mass"]
        o[s["friction"]] = properties["friction"]
        o[s["goal_position"]] = goal_position
        o[s["goal_orientation"]] = goal_orientation
        self._last_obs = self._observe()
        return self._last_obs, self._info(self._last_obs)

    def _observe(self) -> np.ndarray:
        """Fill the time-varying entries of the observation (the constant ones are set at reset)."""
        s, o = self._sl, self._obs
        o[0] = (self.episode_steps - self._t) * self.dt
        o[s["joint_positions"]] = self.robot.q
        o[s["joint_velocities"]] = self.robot.qd
        o[s["fingertip_positions"]] = self.robot.fingertip_positions()
        pos, orn, lin, ang = self.arena.block_state()
        o[s["object_position"]] = pos
        o[s["object_orientation"]] = orn
        o[s["object_linear_velocity"]] = lin
        o[s["object_angular_velocity"]] = ang
        return o.astype(np.float32)

    def _info(self, obs: np.ndarray, success: np.ndarray | None = None) -> dict[str, float]:
        success = self.fractional_success(obs[None]) if success is None else success
        return {"fractional_success": float(success[0]), **self.properties}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._client is None:
            raise RuntimeError("step() called on a closed env")
        action = np.asarray(action, dtype=np.float32).reshape(9)
        obs = self._last_obs
        self.robot.step(denormalise_action(action), self.skip_frame)
        self._t += 1
        next_obs = self._last_obs = self._observe()
        success = self.fractional_success(next_obs[None])
        reward = float(self.compute_transition_reward(obs[None], action[None], next_obs[None], success=success)[0])
        truncated = self._t >= self.episode_steps
        return next_obs, reward, False, truncated, self._info(next_obs, success)

    def compute_transition_reward(
        self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, *, success: np.ndarray | None = None
    ) -> np.ndarray:
        """CausalWorld's dense reward of a batch of transitions (see :mod:`.rewards`), ``[batch]``.

        :param obs: ``[batch, 53]`` observations before the step.
        :param action: ``[batch, 9]`` actions (unused: no CausalWorld default term depends on them).
        :param next_obs: ``[batch, 53]`` observations after the step.
        :param success: ``fractional_success(next_obs)`` if already computed (``step()`` passes it
            so that it is computed once per step); leave out otherwise.
        """
        return rewards.dense_reward(
            self.task,
            obs,
            next_obs,
            self.observation_layout,
            self.dense_reward_weights,
            self.fractional_reward_weight,
            self.dt,
            success,
        )

    def fractional_success(self, obs: np.ndarray) -> np.ndarray:
        """Fractional success of a batch of observations, ``[batch]``."""
        return rewards.fractional_success(obs, self.observation_layout)

    def render(self) -> np.ndarray | None:
        """An RGB picture (``[render_height, render_width, 3]`` uint8) from PyBullet's software renderer."""
        if self.render_mode != "rgb_array" or self._client is None:
            return None
        width, height = self.render_width, self.render_height
        # From high up: the 0.25 m wall hides the floor from lower viewpoints.
        view = p.computeViewMatrix([0.14, -0.36, 0.72], [0.0, 0.0, 0.05], [0, 0, 1], physicsClientId=self._client)
        proj = p.computeProjectionMatrixFOV(50, width / height, 0.01, 2.0, physicsClientId=self._client)
        _, _, rgba, _, _ = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self._client
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self) -> None:
        """Disconnect the PyBullet client (safe to call more than once)."""
        if self._client is not None:
            p.disconnect(physicsClientId=self._client)
            self._client = None

    def __del__(self) -> None:
        # Each env owns a PyBullet client; free it even if the user forgot close(). A plain try (not
        # contextlib.suppress): module globals may already be gone at interpreter shutdown.
        try:  # noqa: SIM105
            self.close()
        except Exception:  # interpreter shutdown: pybullet may already be gone
            pass


class _PushingTask(TriFingerTaskEnv):
    """CausalWorld pushing: block from (0, -0.08) to a goal on the floor drawn from space A
    (``r ~ U[0, 0.11]``, ``theta ~ U[-pi, pi]``, ``z`` = half the block size)."""

    task = "pushing"
    goal_radius: ClassVar[tuple[float, float]] = (0.0, 0.11)

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        half = BLOCK_SIZE / 2
        r = self.np_random.uniform(*self.goal_radius)
        theta = self.np_random.uniform(-math.pi, math.pi)
        return np.array([0.0, -0.08, half]), np.array([r * math.cos(theta), r * math.sin(theta), half])


class PushingMassEnv(_PushingTask):
    """Pushing with the block mass as the varying property (``ood`` / ``unbalanced`` presets)."""

    presets: ClassVar[dict[str, PropertyPreset]] = _MASS_PRESETS


class PushingFrictionEnv(_PushingTask):
    """Pushing with the block/floor friction as the varying property (``ood`` / ``unbalanced``)."""

    presets: ClassVar[dict[str, PropertyPreset]] = _FRICTION_PRESETS


class PickingMassEnv(TriFingerTaskEnv):
    """CausalWorld picking with the block mass as the varying property: block at the arena centre,
    goal straight above it at a height drawn from space A, ``z ~ U[0.08, 0.20]``."""

    task = "picking"
    presets: ClassVar[dict[str, PropertyPreset]] = _MASS_PRESETS
    goal_height: ClassVar[tuple[float, float]] = (0.08, 0.20)

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        z = self.np_random.uniform(*self.goal_height)
        return np.array([0.0, 0.0, BLOCK_SIZE / 2]), np.array([0.0, 0.0, z])
