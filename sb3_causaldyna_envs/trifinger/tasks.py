"""The PyBullet TriFinger tasks: PushingMass, PickingMass and PushingFriction.

All three share :class:`TriFingerTaskEnv`: CausalWorld's default pushing or picking task (same
observation content in SI units, joint-position PD control at 250 Hz, dense reward, fractional
success), with the block mass and the block/floor friction as observed per-episode properties.

Observation (float32, 53 entries, see ``observation_layout``): time left (s), 9 joint positions
(rad), 9 joint velocities (rad/s), 3 fingertip positions (m), block position (m, floor-relative),
orientation (quaternion xyzw), linear (m/s) and angular (rad/s) velocity, block size (m), mass (kg),
friction (effective block/floor coefficient), goal position (m) and orientation (xyzw). By default
each entry is normalised to ``[-1, 1]`` from fixed bounds (:data:`OBSERVATION_BOUNDS`), as
CausalWorld's ``normalize_observations=True``; ``normalize_observations=False`` gives SI units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
import pybullet as p
from gymnasium import spaces

from sb3_causaldyna_envs.base import PropertyEnv, PropertyPreset, episode_end_info
from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.properties import Choice, DistributionLike, Uniform
from sb3_causaldyna_envs.trifinger import rewards
from sb3_causaldyna_envs.trifinger.kinematics import fingertip_positions
from sb3_causaldyna_envs.trifinger.robot import TriFingerRobot, denormalise_action
from sb3_causaldyna_envs.trifinger.scene import Arena

#: Physics time step (s): CausalWorld's 250 Hz.
PHYSICS_DT: float = 1.0 / 250.0
#: Edge length of the block and the goal (m), CausalWorld's Cuboid default.
BLOCK_SIZE: float = 0.065

#: Fixed physical bounds ``(low, high)`` of the normalised observation (``normalize_observations=True``):
#: ``observed = 2 (x - low) / (high - low) - 1``, not clipped. CausalWorld's bounds (its
#: ``observations.py``) for the entries it has, except the quaternions: CausalWorld divides them by
#: 10 (bounds +-10); here they keep their natural range [-1, 1]. The properties, which CausalWorld does
#: not observe, get bounds covering every preset's training and test values: mass [0, 0.1] kg (0.002 to
#: 0.1 kg in the presets), friction [0.3, 0.8] (CausalWorld's floor-friction spaces A and B). ``time_left``
#: spans [0, episode_seconds].
OBSERVATION_BOUNDS: dict[str, tuple[Any, Any]] = {
    "joint_positions": (np.tile([-1.57, -1.2, -3.0], 3), np.tile([1.0, 1.57, 3.0], 3)),
    "joint_velocities": (-50.0, 50.0),
    "fingertip_positions": (np.tile([-0.5, -0.5, 0.0], 3), np.tile([0.5, 0.5, 0.5], 3)),
    "object_position": ((-0.5, -0.5, 0.0), (0.5, 0.5, 0.5)),
    "object_orientation": (-1.0, 1.0),
    "object_linear_velocity": (-0.5, 0.5),
    "object_angular_velocity": (-math.pi, math.pi),
    "object_size": (0.03, 0.1),
    "mass": (0.0, 0.1),
    "friction": (0.3, 0.8),
    "goal_position": ((-0.5, -0.5, 0.0), (0.5, 0.5, 0.5)),
    "goal_orientation": (-1.0, 1.0),
}

#: Goal distributions: CausalWorld's default task keeps one fixed goal; its intervention spaces A and B
#: (``goal_block`` cylindrical position) give the per-episode goals.
GOAL_DISTRIBUTIONS = ("fixed", "space_a", "space_b")

#: An episode's last step is a success (``info["is_success"]``) above this fractional success, CausalWorld's rule.
SUCCESS_THRESHOLD: float = 0.9

# "ood": train on CausalWorld's space A, test on its space B; "unbalanced": the tail values are the test values.
_MASS_PRESETS = {
    "ood": PropertyPreset(
        train={"mass": Uniform(0.015, 0.045)},
        test={"mass": Uniform(0.045, 0.1)},
        evaluation_values={"mass": tuple(round(0.01 * k, 2) for k in range(1, 11))},
    ),
    "unbalanced": PropertyPreset(
        train={"mass": Choice((0.002, 0.01, 0.05), (0.05, 0.9, 0.05))},
        test={"mass": Choice((0.002, 0.05))},
        evaluation_values={"mass": (0.002, 0.01, 0.05)},
    ),
}
_FRICTION_PRESETS = {
    "ood": PropertyPreset(
        train={"friction": Uniform(0.3, 0.6)},
        test={"friction": Uniform(0.6, 0.8)},
        evaluation_values={"friction": tuple(round(0.3 + 0.05 * k, 2) for k in range(11))},
    ),
    "unbalanced": PropertyPreset(
        train={"friction": Choice((0.3, 0.55, 0.8), (0.05, 0.9, 0.05))},
        test={"friction": Choice((0.3, 0.8))},
        evaluation_values={"friction": (0.3, 0.55, 0.8)},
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

    Goals: ``goal_distribution="fixed"`` (the default, as CausalWorld's default tasks: pushing moves the
    block from (0, -0.08) to (0, 0.08) on the floor; picking lifts it from the centre to 0.15 m straight
    above), ``"space_a"`` or ``"space_b"`` (a new goal every episode from CausalWorld's goal space A or
    B: pushing r ~ U[0, 0.11] / U[0.11, 0.15] m around the centre, picking height ~ U[0.08, 0.20] /
    U[0.20, 0.25] m).

    Goal orientation: identity by default. With ``goal_yaw_range > 0`` the goal yaw is drawn from
    ``U[-goal_yaw_range, goal_yaw_range]``; note that fractional success compares axis-aligned
    boxes, so a rotated goal's box is larger than the cube and an unrotated block can then cover
    only part of it (0.5 at 45 degrees): the block must be turned as well to score 1.

    Info: every step has ``fractional_success`` and the episode's properties; the last step of an
    episode also has ``is_success`` (its fractional success > 0.9, SB3's and CausalWorld's success
    flag), ``episode_fractional_success`` (the paper's episode score: the mean fractional success of
    the last 20 steps) and ``episode_reward_terms`` (each weighted reward term's sum over the episode,
    the fractional-success term included; they add up to the episode's return).

    :param preset: ``"ood"``, ``"unbalanced"`` or ``None`` (every property at its default).
    :param test_distributions: overrides the preset's test distributions (CausalDyna's default ``M``).
    :param goal_distribution: ``"fixed"``, ``"space_a"`` or ``"space_b"`` (see above).
    :param normalize_observations: observe every entry normalised from :data:`OBSERVATION_BOUNDS`
        (default, as CausalWorld); ``False``: SI units. ``observation_layout`` maps both ways.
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
    #: The layout in SI units (``normalize_observations=False``); an instance's ``observation_layout``
    #: adds its normalisation bounds.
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
        # The block's mass enters its acceleration as F / m (friction as a coefficient, linearly).
        property_features={"mass": "inverse"},
        # The tips are the forward kinematics of the joints (exact against PyBullet, see kinematics.py).
        derived=["fingertip_positions"],
    )
    #: Block mass 0.02 kg (CausalWorld's pushing/picking value); friction 1.0 x 0.5 as CausalWorld.
    default_properties: ClassVar[dict[str, float]] = {"mass": 0.02, "friction": 0.5}
    default_preset = "ood"

    def __init__(
        self,
        preset: str | None = "ood",
        test_distributions: Mapping[str, DistributionLike] | None = None,
        *,
        goal_distribution: str = "fixed",
        normalize_observations: bool = True,
        skip_frame: int = 10,
        episode_seconds: float = 10.0,
        dense_reward_weights: Sequence[float] | None = None,
        fractional_reward_weight: float = 1.0,
        goal_yaw_range: float = 0.0,
        render_mode: str | None = None,
        **properties: Any,
    ):
        super().__init__(preset=preset, test_distributions=test_distributions, **properties)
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
        if goal_distribution not in GOAL_DISTRIBUTIONS:
            raise ValueError(f"goal_distribution={goal_distribution!r}: allowed are {list(GOAL_DISTRIBUTIONS)}")
        self.goal_distribution = goal_distribution
        if not isinstance(normalize_observations, (bool, np.bool_)):
            raise ValueError(f"normalize_observations={normalize_observations!r}: must be True or False")
        self.normalize_observations = bool(normalize_observations)
        bounds = {"time_left": (0.0, self.episode_seconds), **OBSERVATION_BOUNDS} if self.normalize_observations else None
        layout = type(self).observation_layout.with_bounds(bounds)
        # The clock: time left falls by dt every step and the episode is truncated when it reaches 0,
        # in observed units (a model carries it forward exactly and ends its branches there).
        i = layout.index("time_left")
        clock = (-self.dt * float(layout.scale[i]), float(layout.offset[i]))
        self.observation_layout = replace(layout, clocks=(("time_left", clock),))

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
        # The fingers collide with the wall, as in CausalWorld. Only the lower links can reach it: over the
        # whole joint range (a 9^3 grid per finger) the middle links stay >= 2.7 cm from it and the upper
        # links further (tests/test_trifinger_envs.py), so the others skip the wall test (~10% of a step).
        lower = set(self.robot.joint_indices[2::3]) | set(self.robot.tip_indices)
        n_links = p.getNumJoints(self.robot.body, physicsClientId=self._client)
        self.arena.ignore_wall_contacts(self.robot.body, [j for j in range(-1, n_links) if j not in lower])
        self._t = 0
        self._obs = np.zeros(self.observation_layout.size)
        self._last_obs = self._obs.astype(np.float32)
        self._weights = np.asarray(self.dense_reward_weights, dtype=np.float64)
        self._term_names = rewards.TERM_NAMES[self.task]
        self._term_sums = np.zeros(len(self._term_names) + 1)
        self._successes: list[float] = []

    # ----------------------------------------------------------------------------------------
    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Block start position and goal position of a new episode."""
        raise NotImplementedError

    def _reset_simulation(self, properties: dict[str, float]) -> tuple[np.ndarray, dict]:
        self._t = 0
        self._term_sums[:] = 0.0
        self._successes = []
        self.arena.set_properties(properties["mass"], properties["friction"])
        block_position, goal_position = self._sample_start()
        yaw = self.np_random.uniform(-self.goal_yaw_range, self.goal_yaw_range) if self.goal_yaw_range > 0 else 0.0
        goal_orientation = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        # The robot first: the arena's reset drops every contact that no longer touches (Arena.reset).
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
        """Fill the time-varying entries of the (SI) state and return the observation.

        The constant entries are set at reset; the observation is the float32 cast of
        ``observation_layout.to_observation(state)``, the same map every property write goes through.
        """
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
        return self.observation_layout.to_observation(o).astype(np.float32)

    def _info(self, obs: np.ndarray, success: np.ndarray | None = None) -> dict[str, Any]:
        success = self.fractional_success(obs[None]) if success is None else success
        return {"fractional_success": float(success[0]), **self.properties}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._client is None:
            raise RuntimeError("step() called on a closed env")
        action = self._check_action(action).astype(np.float32)
        obs = self._last_obs
        self.robot.step(denormalise_action(action), self.skip_frame)
        self._t += 1
        next_obs = self._last_obs = self._observe()
        success = self.fractional_success(next_obs[None])
        terms = self._weighted_terms(obs[None], next_obs[None], success)[0]
        self._term_sums += terms
        self._successes.append(float(success[0]))
        truncated = self._t >= self.episode_steps
        info = self._info(next_obs, success)
        if truncated:
            info.update(episode_end_info(self._successes, SUCCESS_THRESHOLD))
            info["episode_reward_terms"] = {
                name: float(v)
                for name, v, w in zip(
                    (*self._term_names, "fractional_success"), self._term_sums, (*self._weights, 1.0), strict=True
                )
                if w != 0 and (name != "fractional_success" or self.fractional_reward_weight != 0)
            }
        return next_obs, float(terms.sum()), False, truncated, info

    def _weighted_terms(self, obs: np.ndarray, next_obs: np.ndarray, success: np.ndarray) -> np.ndarray:
        """``[batch, n_terms + 1]``: each dense term times its weight and dt, then the fractional-success term."""
        physical = self.observation_layout.to_physical
        return rewards.weighted_terms(
            self.task,
            physical(obs),
            physical(next_obs),
            type(self).observation_layout,
            self.dense_reward_weights,
            self.fractional_reward_weight,
            self.dt,
            success,
        )

    def compute_derived_entries(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` ``[batch, 53]`` (observed units) with the fingertip positions recomputed from its joint
        positions by the robot's forward kinematics (the layout's ``derived`` entries), float32."""
        layout = self.observation_layout
        obs = np.array(obs, dtype=np.float32, copy=True)
        joints, tips = self._sl["joint_positions"], self._sl["fingertip_positions"]
        physical = layout.to_physical(obs)
        physical[:, tips] = fingertip_positions(physical[:, joints])
        obs[:, tips] = layout.to_observation(physical)[:, tips]
        return obs

    def compute_transition_reward(
        self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, *, success: np.ndarray | None = None
    ) -> np.ndarray:
        """CausalWorld's dense reward of a batch of transitions (see :mod:`.rewards`), ``[batch]``.

        Observations are in this env's observed units (normalised or SI); the reward is computed on
        their physical values.

        :param obs: ``[batch, 53]`` observations before the step.
        :param action: ``[batch, 9]`` actions (unused: no CausalWorld default term depends on them).
        :param next_obs: ``[batch, 53]`` observations after the step.
        :param success: ``fractional_success(next_obs)`` if already computed (``step()`` passes it
            so that it is computed once per step); leave out otherwise.
        """
        physical = self.observation_layout.to_physical
        return rewards.dense_reward(
            self.task,
            physical(obs),
            physical(next_obs),
            type(self).observation_layout,
            self.dense_reward_weights,
            self.fractional_reward_weight,
            self.dt,
            success,
        )

    def fractional_success(self, obs: np.ndarray) -> np.ndarray:
        """Fractional success of a batch of observations (in this env's observed units), ``[batch]``."""
        return rewards.fractional_success(self.observation_layout.to_physical(obs), type(self).observation_layout)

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
    """CausalWorld pushing: the block starts at (0, -0.08) on the floor; the goal is on the floor, at
    (0, 0.08) (``"fixed"``) or drawn from goal space A or B (``r ~ U[r_low, r_high]``,
    ``theta ~ U[-pi, pi]``, CausalWorld's cylindrical sampling)."""

    task = "pushing"
    fixed_goal: ClassVar[tuple[float, float]] = (0.0, 0.08)
    goal_radius: ClassVar[dict[str, tuple[float, float]]] = {"space_a": (0.0, 0.11), "space_b": (0.11, 0.15)}

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        half = BLOCK_SIZE / 2
        if self.goal_distribution == "fixed":
            x, y = self.fixed_goal
        else:
            r = self.np_random.uniform(*self.goal_radius[self.goal_distribution])
            theta = self.np_random.uniform(-math.pi, math.pi)
            x, y = r * math.cos(theta), r * math.sin(theta)
        return np.array([0.0, -0.08, half]), np.array([x, y, half])


class PushingMassEnv(_PushingTask):
    """Pushing with the block mass as the varying property (``ood`` / ``unbalanced`` presets)."""

    presets: ClassVar[dict[str, PropertyPreset]] = _MASS_PRESETS


class PushingFrictionEnv(_PushingTask):
    """Pushing with the block/floor friction as the varying property (``ood`` / ``unbalanced``)."""

    presets: ClassVar[dict[str, PropertyPreset]] = _FRICTION_PRESETS


class PickingMassEnv(TriFingerTaskEnv):
    """CausalWorld picking with the block mass as the varying property: the block starts at the arena
    centre; the goal is straight above it at 0.15 m (``"fixed"``) or at a height drawn from goal space A
    (``z ~ U[0.08, 0.20]``) or B (``U[0.20, 0.25]``)."""

    task = "picking"
    presets: ClassVar[dict[str, PropertyPreset]] = _MASS_PRESETS
    fixed_goal_height: ClassVar[float] = 0.15
    goal_height: ClassVar[dict[str, tuple[float, float]]] = {"space_a": (0.08, 0.20), "space_b": (0.20, 0.25)}

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        if self.goal_distribution == "fixed":
            z = self.fixed_goal_height
        else:
            z = self.np_random.uniform(*self.goal_height[self.goal_distribution])
        return np.array([0.0, 0.0, BLOCK_SIZE / 2]), np.array([0.0, 0.0, z])
