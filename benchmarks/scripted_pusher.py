"""A scripted TriFinger pusher: task-relevant trajectories of ``PushingMass-v0`` for world-model benchmarks.

Random or untrained policies hardly ever touch the block, so data collected with them says little
about the contact dynamics a world model needs on this task. :class:`ScriptedPusher` pushes the block
onto the goal at every mass of the ``ood`` preset (train U[0.015, 0.045] kg, test up to 0.1 kg), and
:func:`collect` records its transitions, optionally with Gaussian action noise for state coverage.

Strategy: a state machine on the block and (filtered) fingertip positions, re-planned every env step
at the default 25 Hz (``skip_frame=10``; the speeds and step counts below assume it):

1. the finger on the goal's side of the arena is *parked* above its rest position, out of the
   block's path; the other two *push*, side by side (``SPREAD``);
2. ``lift``: the pushing tips rise (straight up first) and go to standby points behind the block,
   opposite the goal, above the block's top;
3. ``descend``: they go down there to a little below block-centre height;
4. ``push``: they aim at the block's back face, at most ``PUSH_LEAD`` deep, towards the goal, in the
   block-goal direction recomputed every step; the depth is shared between the two tips so that the
   torque on the block turns its face square to the push (a pair slid off the block's centre would
   otherwise turn it away). Tips that are over, beside or on top of the block for a few steps send
   the machine back to ``lift``;
5. ``hold``: on the goal (or as near as the push gets), the tips back off and rise, so that they do
   not nudge the block any further.

Fingertip targets become joint targets by damped least squares on the exact forward kinematics
(:mod:`sb3_causaldyna_envs.trifinger.kinematics`), warm-started from the current joint positions and
kept on the rest pose's knee branch. The tips follow a reference that moves toward the targets at a
bounded speed (``MOVE_STEP``, ``PUSH_STEP``): the joint PD reaches a new target in about 0.2 s, and a
tip arriving that fast throws the block rather than pushing it. An integral term removes the tips'
mean offset from the reference in free motion (gravity sag, and the bias of the clipped PD torques
under action noise).

Action noise (``action_noise``, std on the normalised action) makes the weak, torque-limited joint PD
jitter: about 2.5 cm per step (std of each tip coordinate) at 0.1, i.e. tip speeds of ~0.5 m/s, which
kick a light block away at any contact. The machine's tolerances grow with the noise (``TIP_JITTER``),
but at 0.1 the block ends on the goal in only about half of the episodes (see ``main``'s output).

Usage::

    python benchmarks/scripted_pusher.py                  # masses 0.015 0.03 0.045 0.1, 3 episodes each
    python benchmarks/scripted_pusher.py --episodes 10 --noise 0 0.05 0.1
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna_envs.trifinger.kinematics import fingertip_positions
from sb3_causaldyna_envs.trifinger.robot import JOINT_TARGET_HIGH, JOINT_TARGET_LOW, REST_POSE, TIP_RADIUS

#: Height of the pushing tips (tip-sphere centres) while pushing (m): a little below the block centre
#: (0.0325 m), so the push never lifts the block's back edge and the tips stay clear of the floor.
PUSH_HEIGHT: float = 0.028
#: Height of the tips while they move round the block (m): block top (0.065 m) + tip radius + margin
#: for the tip jitter under action noise (about 1.5 cm std in z at ``action_noise=0.1``).
LIFT_HEIGHT: float = 0.12
#: Gap between a pushing tip's surface and the block's back face before the descent (m). Small, since
#: at push height the fingers reach little further than 0.15 m from the centre, 0.04 m behind the start.
STANDOFF: float = 0.02
#: Lateral offset of each pushing tip from the push line through the block centre (m).
SPREAD: float = 0.018
#: Largest distance the push target leads the current contact point (m), and the lead per metre still
#: to go: below 1, the block comes to the goal without overshooting it, the tips lagging their targets.
PUSH_LEAD: float = 0.02
LEAD_GAIN: float = 0.7
#: How far the tips back off (m) from the block once it is on the goal.
RETREAT: float = 0.015
#: Block-goal distance (m) at which the push ends and the tips are lifted off the block.
GOAL_DISTANCE: float = 0.003
#: The push also ends after HOLD_STEPS steps running within HOLD_DISTANCE (m) of the goal: the tips lag
#: their reference under load (and jitter under noise), so the block may stop a few mm short.
HOLD_DISTANCE: float = 0.012
HOLD_STEPS: int = 10
#: Within this block-goal distance (m) the block covers more than half of the goal: the machine does not
#: start a new approach from another side there, but ends the push.
NEAR_DISTANCE: float = 0.025
#: Standard deviation of the tips' jitter (m) per unit of action noise (2-2.5 cm measured at 0.1): the
#: tolerances and clearances of the state machine grow by it.
TIP_JITTER: float = 0.25
#: Largest step of the tips' reference per env step (m) while moving round the block (0.25 m/s at 25 Hz):
#: the joint PD alone reaches a new target in ~0.2 s, fast enough to knock the block away.
MOVE_STEP: float = 0.01
#: The same while pushing (0.1 m/s): slow enough that the block slides without being thrown.
PUSH_STEP: float = 0.004
#: Weight of the newest measurement in the exponential filter of the tip positions, on which the phase
#: decisions are taken: under action noise the measured tips jitter by centimetres from step to step.
TIP_FILTER: float = 0.3
#: Gain (per env step) and bound (m) of the integral term that removes the tips' mean offset from their
#: reference: gravity sag (2-3 mm), and under action noise the bias of the clipped PD torques (1-2 cm).
INTEGRAL_GAIN: float = 0.05
INTEGRAL_LIMIT: float = 0.03
#: How close (m) the filtered tips must be to their reference for a phase to count as done.
TIP_TOLERANCE: float = 0.02
#: Height (m) below which a descending (filtered) tip counts as down.
DOWN_HEIGHT: float = 0.05
#: A pushing (filtered) tip this far sideways from its place (m), or this high (m), has lost the block.
LOST_SIDE: float = 0.035
LOST_HEIGHT: float = 0.075
#: Steps running a lost look takes to count, and steps at most waited for the tips to settle (at 25 Hz).
LOST_STEPS: int = 3
MAX_WAIT: int = 10
#: Height of the parked finger's tip (m).
PARK_HEIGHT: float = 0.15
#: Block-goal distance (m) below which the push direction is kept fixed.
FREEZE_DISTANCE: float = 0.008
#: Gain of the restoring turn of a block turned from square to the push line (see ``_share_push``).
YAW_GAIN: float = 2.0
#: Damped-least-squares iterations and damping.
IK_ITERATIONS: int = 8
IK_DAMPING: float = 0.01
#: Joint bounds of the inverse kinematics (rad): the action bounds, with each lower joint kept on the rest
#: pose's side of straight (-pi/4 there). A finger stretched at its reach limit can otherwise be pushed
#: through straight onto the mirrored knee branch, from which the warm-started solution never returns and
#: where the fingers tangle with each other.
IK_LOW = JOINT_TARGET_LOW.copy()
IK_HIGH = np.where(np.arange(9) % 3 == 2, -0.05, JOINT_TARGET_HIGH)
#: Rest positions of the three fingertips (m), ``[3, 3]``.
_REST_TIPS = fingertip_positions(REST_POSE).reshape(3, 3)


def joint_targets(q: np.ndarray, targets: np.ndarray, iterations: int = IK_ITERATIONS, damping: float = IK_DAMPING) -> np.ndarray:
    """Joint positions placing the three fingertips at ``targets``, by damped least squares.

    The fingers are independent chains, so perturbing joint ``j`` of all three at once gives column
    ``j`` of each finger's Jacobian: one forward-kinematics call on 4 configurations per iteration.

    :param q: ``[9]`` starting joint positions (rad), the warm start.
    :param targets: ``[9]`` fingertip targets (m), finger by finger.
    :param iterations: Gauss-Newton iterations.
    :param damping: damping ``lambda`` (m) of ``dq = J^T (J J^T + lambda^2 I)^-1 e``; keeps steps bounded near
        singular (stretched) configurations and for unreachable targets.
    :return: ``[9]`` joint positions (rad) within the action bounds, on the rest pose's knee branch.
    """
    eps = 1e-6
    q = np.clip(np.asarray(q, dtype=np.float64), IK_LOW, IK_HIGH)
    perturbations = eps * np.concatenate([np.zeros((1, 9)), np.tile(np.eye(3), (1, 3))])
    eye = np.eye(3)
    for _ in range(iterations):
        tips = fingertip_positions(q + perturbations)
        error = (targets - tips[0]).reshape(3, 3)
        # Bounded steps keep each iteration within the range where the linearisation holds.
        norms = np.linalg.norm(error, axis=1, keepdims=True)
        error *= np.minimum(1.0, 0.05 / np.maximum(norms, 1e-12))
        jac = ((tips[1:] - tips[0]) / eps).reshape(3, 3, 3).transpose(1, 2, 0)  # [finger, xyz, joint]
        jjt = jac @ jac.transpose(0, 2, 1) + damping**2 * eye
        dq = np.einsum("fxj,fx->fj", jac, np.linalg.solve(jjt, error[..., None])[..., 0])
        q = np.clip(q + dq.reshape(9), IK_LOW, IK_HIGH)
    return q


def normalise_joint_targets(q: np.ndarray) -> np.ndarray:
    """The normalised action in ``[-1, 1]^9`` of joint-position targets (rad); inverse of ``denormalise_action``."""
    return np.clip(2.0 * (q - JOINT_TARGET_LOW) / (JOINT_TARGET_HIGH - JOINT_TARGET_LOW) - 1.0, -1.0, 1.0)


class ScriptedPusher:
    """Pushes the block of a TriFinger pushing task onto its goal with two fingertips.

    Works on the env's observations in whichever units it observes (``to_physical`` of its layout).
    It keeps a small state (phase, push direction, finger roles, tip reference and filter, integral
    term) across calls; a new episode is recognised by the observation's ``time_left`` going up, or
    :meth:`reset` can be called.

    :param env: the (possibly wrapped) TriFinger pushing env whose observations it gets.
    :param action_noise: std of the Gaussian noise added to the normalised action (then clipped).
    :param rng: source of the action noise; the policy is deterministic given it.
    """

    def __init__(self, env: gym.Env, action_noise: float = 0.0, rng: np.random.Generator | None = None):
        self.layout = env.unwrapped.observation_layout
        self.slices = self.layout.slices
        self.action_noise = float(action_noise)
        self.margin = TIP_JITTER * self.action_noise
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.reset()

    def reset(self) -> None:
        """Forget the episode: back to ``lift``, finger roles chosen again on the next call."""
        self.phase = "lift"
        self.direction: np.ndarray | None = None
        self.pushers: tuple[int, int] | None = None
        self.parked = -1
        self.reference: np.ndarray | None = None  # [3, 3] noise-free tip path the tips are steered along
        self.filtered: np.ndarray | None = None  # [3, 3] filtered measured tips
        self.integral = np.zeros((3, 3))
        self._time_left = math.inf
        self._lost_steps = 0  # steps running on which the pushing tips look lost
        self._wait = 0  # steps the current phase has waited for its exit condition
        self._hold_xy = np.zeros((2, 2))  # where the pushing tips left the block on the goal

    # ------------------------------------------------------------------------------------------
    def _choose_fingers(self, direction: np.ndarray) -> None:
        """Park the finger whose side of the arena (that of its rest tip) is furthest towards the goal; the other
        two push, ordered +normal side first."""
        rest = _REST_TIPS[:, :2]
        order = np.argsort(rest @ direction)
        self.parked = int(order[-1])
        normal = np.array([-direction[1], direction[0]])
        a, b = (int(i) for i in order[:2])
        # The finger from further along +normal takes the +normal side, so that their links do not cross.
        self.pushers = (a, b) if rest[a] @ normal >= rest[b] @ normal else (b, a)

    def _update_direction(self, offset: np.ndarray, distance: float) -> None:
        """The push direction from block to goal, kept fixed near the goal (where it is ill-defined)."""
        if self.direction is not None and distance <= FREEZE_DISTANCE:
            return
        direction = offset / distance if distance > 1e-9 else np.array([0.0, 1.0])
        if self.direction is not None and direction @ self.direction < 0.5:
            if distance < NEAR_DISTANCE:
                # A few cm past or beside the goal, where the direction swings with every mm: a new approach
                # from another side would risk more than it gains (the block already covers most of the goal).
                if self.phase == "push":
                    self._start_hold()
                return
            # Overshot or knocked away: approach again from the new side, maybe with other fingers.
            self.phase, self.pushers = "lift", None
        self.direction = direction

    @staticmethod
    def _share_push(sides: np.ndarray, total: float, phi: float) -> np.ndarray:
        """Depths (m) beyond the face at which the two pushing tips aim, summing to ``total``.

        A tip at lateral offset ``s`` pushing with a force proportional to its depth ``p`` turns the block by
        ``-p s``; the depths make the sum ``sum(p s)`` that of a restoring turn ``YAW_GAIN * phi``.

        :param sides: ``[2]`` lateral offsets of the tips from the block centre (m), ``+normal`` side first.
        :param total: sum of the two depths (m).
        :param phi: the face's angle to the push line (rad).
        """
        spread = sides[0] - sides[1]
        if spread < 0.01:  # the tips are (nearly) at one point: nothing to share
            return np.full(2, total / 2)
        torque = YAW_GAIN * phi * total * SPREAD
        first = float(np.clip((torque - total * sides[1]) / spread, 0.0, total))
        return np.array([first, total - first])

    def _start_hold(self) -> None:
        """End the push: the pushing tips back off and go up from where they are (going straight up from
        their reference, a few mm inside the block, would drag the block along)."""
        self.phase, self._wait = "hold", 0
        self._hold_xy = self.filtered[list(self.pushers), :2] - RETREAT * self.direction

    @staticmethod
    def _face_angle(orientation: np.ndarray, d: np.ndarray) -> float:
        """Angle (rad, in ``[-pi/4, pi/4]``) from the push direction ``d`` to the nearest face normal of the block.

        :param orientation: the block's quaternion ``(x, y, z, w)``; only its yaw is used (the block stays upright).
        :param d: unit push direction in the floor plane.
        """
        x, y, z, w = orientation
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return (yaw - math.atan2(d[1], d[0]) + math.pi / 4) % (math.pi / 2) - math.pi / 4

    def _tip_targets(self, block: np.ndarray, orientation: np.ndarray, goal: np.ndarray, half: float) -> np.ndarray:
        """``[3, 3]`` fingertip targets of this step; updates the phase (and the finger roles)."""
        offset = goal[:2] - block[:2]
        distance = float(np.linalg.norm(offset))
        self._update_direction(offset, distance)
        d = self.direction
        n = np.array([-d[1], d[0]])
        if self.pushers is None:
            self._choose_fingers(d)
        pushers = list(self.pushers)
        margin = self.margin
        contact = half + TIP_RADIUS  # block centre to a pushing tip's centre, at contact
        sides = np.array([SPREAD, -SPREAD])  # each pushing tip's offset from the push line
        standby = block[:2] + np.outer(sides, n) - (contact + STANDOFF + margin) * d  # [2 pushers, xy]
        tips, ref = self.filtered[pushers], self.reference[pushers]
        rel = tips[:, :2] - block[:2]
        side_error = np.abs(rel @ n - sides)
        # A tip past the block's back face (over it or beside it), sideways off the push line near the face
        # (further back it is still on its way in, and steered to its place as it comes), or up onto the block;
        # on filtered tips and for LOST_STEPS steps running, since single noisy steps often look so.
        near_face = rel @ d > -contact - STANDOFF
        off_line = np.any(rel @ d > -half + 0.5 * margin) or np.any(near_face & (side_error > LOST_SIDE + margin))
        lost = off_line or (self.phase == "push" and np.any(tips[:, 2] > LOST_HEIGHT))
        self._lost_steps = self._lost_steps + 1 if lost else 0
        tolerance = TIP_TOLERANCE + margin

        if self.phase == "lift":
            at_standby = np.all(np.linalg.norm(ref - np.column_stack([standby, [LIFT_HEIGHT] * 2]), axis=1) < 1e-3)
            self._wait = self._wait + 1 if at_standby else 0
            # Wait for the tips to settle over the standby points, but not for ever (noise may keep them off).
            if at_standby and (np.all(np.linalg.norm(tips - ref, axis=1) < tolerance) or self._wait > MAX_WAIT):
                self.phase, self._wait = "descend", 0
        elif self.phase == "descend":
            down = np.all(np.abs(ref[:, 2] - PUSH_HEIGHT) < 1e-3) and np.all(tips[:, 2] < DOWN_HEIGHT)
            self._wait = self._wait + 1 if down else 0
            if self._lost_steps >= LOST_STEPS:
                self.phase = "lift"  # over or beside the block rather than behind it
            elif down and (np.all(side_error < tolerance) or self._wait > MAX_WAIT):
                # Pushing with a tip off its place would turn the block or shove it sideways.
                self.phase, self._wait = "push", 0
        elif self.phase == "push":
            self._wait = self._wait + 1 if distance < HOLD_DISTANCE else 0
            if (
                distance < GOAL_DISTANCE
                or self._wait > HOLD_STEPS
                or (self._lost_steps >= LOST_STEPS and distance < NEAR_DISTANCE)
            ):
                # On the goal, or as near as the push gets it: lift the tips off, or their jitter under action
                # noise would keep nudging the block.
                self._start_hold()
            elif self._lost_steps >= LOST_STEPS:
                self.phase = "lift"
        elif self.phase == "hold" and distance > NEAR_DISTANCE + 0.01:
            self.phase = "lift"  # knocked off the goal after all (1 cm of hysteresis against dithering)
        if self.phase == "lift":
            self._lost_steps = 0

        targets = np.empty((3, 3))
        if self.phase == "push":
            # The contact point with the block on the goal, at most PUSH_LEAD beyond the current one: a
            # proportional push that stops on the goal.
            lead = float(np.clip(LEAD_GAIN * (offset @ d), 0.0, PUSH_LEAD))
            # The tips stick to the block's face (friction 0.5) and slide along it only slowly, so the pair is
            # often off the block's centre: aim each at the face where it is, and share the push between them
            # so that the torque about the block's centre turns the face back square to the push line (none
            # when it is square), rather than turning the block away from an off-centre pair.
            phi = self._face_angle(orientation, d)
            tan_phi = math.tan(phi)
            on_face = np.clip(rel @ n, -half + TIP_RADIUS / 2, half - TIP_RADIUS / 2)
            depth = self._share_push(on_face, 2.0 * lead, phi)
            # The back face of a block turned by phi lies at -half / cos(phi) - s tan(phi) along the line.
            along = -half * math.sqrt(1.0 + tan_phi**2) - on_face * tan_phi - TIP_RADIUS + depth
            # Sideways the tips are still steered to their places: letting them stay where they are lets
            # them drift together (measured), after which one pushes alone.
            targets[pushers, :2] = block[:2] + np.outer(sides, n) + np.outer(along, d)
            targets[pushers, 2] = PUSH_HEIGHT
        elif self.phase == "descend":
            targets[pushers] = np.column_stack([standby, [PUSH_HEIGHT] * 2])
        elif self.phase == "hold":
            targets[pushers] = np.column_stack([self._hold_xy, [LIFT_HEIGHT] * 2])
        else:
            for finger, xy in zip(pushers, standby, strict=True):
                targets[finger] = self._move_high(finger, xy, LIFT_HEIGHT, 2 * half)
        # The parked finger: above its own rest position, clear of the block (0.065 m high) and the others.
        targets[self.parked] = self._move_high(self.parked, _REST_TIPS[self.parked, :2], PARK_HEIGHT, 2 * half)
        return targets

    def _move_high(self, finger: int, xy: np.ndarray, z: float, block_height: float) -> np.ndarray:
        """Target of a tip going to ``(xy, z)`` above the block: straight up first while it is low and far away,
        since moving sideways at block height could sweep through the block.

        Low is judged on the reference and on the filtered tip, with a clearance over the block's top: under
        action noise the tips sag by centimetres below a high reference, so a test on the tip alone against
        the lift height could hold a tip there for ever.
        """
        low = self.reference[finger, 2] < LIFT_HEIGHT - 0.01 or self.filtered[finger, 2] < block_height + TIP_RADIUS + 0.01
        if low and np.linalg.norm(self.reference[finger, :2] - xy) > 0.02:
            return np.array([*self.reference[finger, :2], max(z, LIFT_HEIGHT)])
        return np.array([*xy, z])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The normalised action (``[9]`` float32 in ``[-1, 1]``) for one observation.

        :param obs: one observation of the env, in its observed units.
        :return: joint-position targets, normalised as the env's action space.
        """
        x = self.layout.to_physical(np.asarray(obs, dtype=np.float64)[None])[0]
        s = self.slices
        time_left = float(x[s["time_left"]][0])
        if time_left > self._time_left + 1e-9:
            self.reset()
        self._time_left = time_left
        q = x[s["joint_positions"]]
        tips = x[s["fingertip_positions"]].reshape(3, 3)
        if self.reference is None:
            self.reference, self.filtered = tips.copy(), tips.copy()
        self.filtered += TIP_FILTER * (tips - self.filtered)
        half = float(x[s["object_size"]][0]) / 2
        targets = self._tip_targets(x[s["object_position"]], x[s["object_orientation"]], x[s["goal_position"]], half)
        # The tips follow a rate-limited reference, not the targets themselves, whose jumps at phase changes
        # would make the PD hit the block at speed.
        step = PUSH_STEP if self.phase == "push" else MOVE_STEP
        delta = targets - self.reference
        norms = np.linalg.norm(delta, axis=1, keepdims=True)
        self.reference = self.reference + delta * np.minimum(1.0, step / np.maximum(norms, 1e-12))
        # The integral term learns the tips' mean offset in free motion only: against the block the offset
        # is the push itself, and integrating it would wind the push up.
        free = np.ones(3, dtype=bool)
        if self.phase == "push":
            free[list(self.pushers)] = False
        self.integral[free] = np.clip(
            self.integral[free] + INTEGRAL_GAIN * (self.reference[free] - self.filtered[free]), -INTEGRAL_LIMIT, INTEGRAL_LIMIT
        )
        q_target = joint_targets(q, (self.reference + self.integral).reshape(9))
        action = normalise_joint_targets(q_target)
        if self.action_noise > 0:
            action = np.clip(action + self.rng.normal(0.0, self.action_noise, size=9), -1.0, 1.0)
        return action.astype(np.float32)


# ----------------------------------------------------------------------------------------------
#: Masses (kg) of the benchmark: the ``ood`` preset's training range (0.015 to 0.045) and its heaviest test mass.
MASSES: tuple[float, ...] = (0.015, 0.03, 0.045, 0.1)


def collect(
    env_id: str = "PushingMass-v0",
    masses: Sequence[float] = MASSES,
    episodes_per_mass: int = 3,
    action_noise: float = 0.1,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Transitions of :class:`ScriptedPusher` episodes, ``episodes_per_mass`` at each mass.

    Episode ``k`` (counted over all masses) is reset with seed ``seed + k``; the action noise comes
    from ``np.random.default_rng(seed)``, so the data are a function of the arguments.

    :param env_id: a registered TriFinger pushing task.
    :param masses: block masses (kg), each set with ``reset(options={"mass": m})``.
    :param episodes_per_mass: episodes per mass.
    :param action_noise: std of the Gaussian noise on the normalised action.
    :param seed: seed of the resets and the noise.
    :param env_kwargs: keyword arguments of ``gym.make`` (default: ``skip_frame=10`` and the env's default
        normalised observations, what the algorithms train on).
    :return: ``obs``, ``next_obs`` (``[N, 53]`` float32), ``actions`` (``[N, 9]`` float32), ``rewards``,
        ``mass`` (``[N]`` float64), ``episode`` (``[N]`` int64, index of the episode), and per episode
        ``episode_mass`` and ``episode_fractional_success`` (the final step's ``info`` value).
    """
    env = gym.make(env_id, **{"skip_frame": 10, **(env_kwargs or {})})
    policy = ScriptedPusher(env, action_noise=action_noise, rng=np.random.default_rng(seed))
    data: dict[str, list] = {k: [] for k in ("obs", "actions", "next_obs", "rewards", "mass", "episode")}
    episode_mass, episode_fsr = [], []
    try:
        k = 0
        for mass in masses:
            for _ in range(episodes_per_mass):
                obs, _ = env.reset(seed=seed + k, options={"mass": float(mass)})
                policy.reset()
                done, info = False, {}
                while not done:
                    action = policy(obs)
                    next_obs, reward, terminated, truncated, info = env.step(action)
                    for key, value in zip(data, (obs, action, next_obs, reward, mass, k), strict=True):
                        data[key].append(value)
                    obs, done = next_obs, terminated or truncated
                episode_mass.append(float(mass))
                episode_fsr.append(float(info["episode_fractional_success"]))
                k += 1
    finally:
        env.close()
    out = {
        "obs": np.asarray(data["obs"], dtype=np.float32),
        "actions": np.asarray(data["actions"], dtype=np.float32),
        "next_obs": np.asarray(data["next_obs"], dtype=np.float32),
        "rewards": np.asarray(data["rewards"], dtype=np.float64),
        "mass": np.asarray(data["mass"], dtype=np.float64),
        "episode": np.asarray(data["episode"], dtype=np.int64),
        "episode_mass": np.asarray(episode_mass, dtype=np.float64),
        "episode_fractional_success": np.asarray(episode_fsr, dtype=np.float64),
    }
    return out


def episode_summary(data: dict[str, np.ndarray], layout: Any) -> dict[str, np.ndarray]:
    """Per episode: final block-goal distance and distance moved toward the goal (m), in the xy plane.

    :param data: the output of :func:`collect`.
    :param layout: the env's ``observation_layout`` (maps the observations to SI units).
    """
    s = layout.slices
    final, gained = [], []
    for k in range(len(data["episode_mass"])):
        rows = data["episode"] == k
        first = layout.to_physical(data["obs"][rows][0][None])[0]
        last = layout.to_physical(data["next_obs"][rows][-1][None])[0]
        start_d = np.linalg.norm(first[s["goal_position"]][:2] - first[s["object_position"]][:2])
        end_d = np.linalg.norm(last[s["goal_position"]][:2] - last[s["object_position"]][:2])
        final.append(end_d)
        gained.append(start_d - end_d)
    return {"final_distance": np.asarray(final), "moved_toward_goal": np.asarray(gained)}


def main(argv: list[str] | None = None) -> int:
    """Print the success and final distance of the scripted pusher per mass and noise level."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="PushingMass-v0")
    parser.add_argument("--masses", type=float, nargs="+", default=list(MASSES))
    parser.add_argument("--episodes", type=int, default=3, help="episodes per mass")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1], help="action-noise levels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    layout_env = gym.make(args.env)
    layout = layout_env.unwrapped.observation_layout
    layout_env.close()
    for noise in args.noise:
        start = time.perf_counter()
        data = collect(args.env, args.masses, args.episodes, noise, args.seed)
        wall = time.perf_counter() - start
        summary = episode_summary(data, layout)
        n_episodes = len(data["episode_mass"])
        print(f"action_noise={noise}: {n_episodes} episodes, {wall:.1f} s ({wall / n_episodes:.2f} s per episode)")
        print("  mass (kg) | episode FSR mean | FSR > 0.5 | final block-goal distance (m) mean, max | moved toward goal (m) mean")
        for mass in args.masses:
            rows = data["episode_mass"] == mass
            fsr = data["episode_fractional_success"][rows]
            final = summary["final_distance"][rows]
            moved = summary["moved_toward_goal"][rows].mean()
            print(
                f"  {mass:9.3f} | {fsr.mean():16.3f} | {int((fsr > 0.5).sum()):>4d} of {len(fsr):<2d} "
                f"| {final.mean():24.4f}, {final.max():.4f} | {moved:.4f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
