"""CausalWorld's dense rewards and fractional success, vectorised over batches of observations.

Everything here works on ``[batch, obs_dim]`` observation arrays and an
:class:`~sb3_causaldyna_envs.layout.ObservationLayout`, so a learned model's imagined transitions
get exactly the reward the simulator would give. "Delta" terms are *previous minus current*
(positive when a distance shrinks), as in CausalWorld's ``_calculate_dense_rewards``; the total is
``(sum_i w_i * term_i + fractional_weight * fractional_success(next_obs)) * dt``.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.overlap import box_overlap_fraction

#: CausalWorld pushing terms, with the weights of the paper's baselines (orientation term off).
PUSHING_WEIGHTS: tuple[float, ...] = (750.0, 250.0, 0.0)
#: CausalWorld picking default weights (8 terms, see :func:`picking_terms`).
PICKING_WEIGHTS: tuple[float, ...] = (250.0, 0.0, 125.0, 0.0, 750.0, 0.0, 0.0, 0.005)


def _quadratic_form_matrix() -> np.ndarray:
    """``M`` with ``R.flat = outer(q, q).flat @ M / |q|^2`` for a quaternion ``q = (x, y, z, w)``.

    Every entry of the rotation matrix is a quadratic form of the (unnormalised) quaternion, e.g.
    ``R00 = w^2 + x^2 - y^2 - z^2``; one matrix product then gives all nine for a whole batch, which
    on small batches is several times cheaper than assembling the entries one by one.
    """
    x, y, z, w = range(4)
    entries = {
        (0, 0): {(w, w): 1, (x, x): 1, (y, y): -1, (z, z): -1},
        (0, 1): {(x, y): 2, (z, w): -2},
        (0, 2): {(x, z): 2, (y, w): 2},
        (1, 0): {(x, y): 2, (z, w): 2},
        (1, 1): {(w, w): 1, (x, x): -1, (y, y): 1, (z, z): -1},
        (1, 2): {(y, z): 2, (x, w): -2},
        (2, 0): {(x, z): 2, (y, w): -2},
        (2, 1): {(y, z): 2, (x, w): 2},
        (2, 2): {(w, w): 1, (x, x): -1, (y, y): -1, (z, z): 1},
    }
    m = np.zeros((16, 9))
    for (i, j), form in entries.items():
        for (a, b), c in form.items():
            m[4 * a + b, 3 * i + j] = c
    return m


_QUAT_TO_MATRIX = _quadratic_form_matrix()


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of quaternions ``[..., 4]`` (PyBullet's xyzw order; normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    outer = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    # The floor keeps a zero quaternion (e.g. an all-zero observation) finite.
    norm2 = np.maximum(outer[..., ::5].sum(axis=-1, keepdims=True), 1e-12)
    return (outer @ _QUAT_TO_MATRIX / norm2).reshape(q.shape[:-1] + (3, 3))


def aabb_half_extents(orientation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Half-extents ``[..., 3]`` of the axis-aligned bounding box of a rotated cuboid.

    Exact (``|R| @ size / 2``), equal to the AABB of the 8 rotated vertices CausalWorld computes and
    to ``pybullet.getAABB`` of a box shape.
    """
    return (np.abs(quaternion_matrix(orientation)) @ (np.asarray(size, dtype=np.float64)[..., None] / 2))[..., 0]


def cuboid_overlap_fraction(
    object_position: np.ndarray,
    object_orientation: np.ndarray,
    object_size: np.ndarray,
    goal_position: np.ndarray,
    goal_orientation: np.ndarray,
    goal_size: np.ndarray,
) -> np.ndarray:
    """CausalWorld's fractional success of two rotated cuboids: the overlap of their axis-aligned bounding boxes over
    the goal's box volume (:func:`~sb3_causaldyna_envs.overlap.box_overlap_fraction`).

    A rotated goal has a larger AABB than the cube itself, so an aligned block covers at most a
    part of it (a half for a 45 degree yaw); a block rotated like the goal scores 1.
    """
    orientations = np.stack(np.broadcast_arrays(object_orientation, goal_orientation))
    h_obj, h_goal = aabb_half_extents(orientations, np.stack(np.broadcast_arrays(object_size, goal_size)))
    return box_overlap_fraction(np.asarray(object_position), h_obj, np.asarray(goal_position), h_goal)


@lru_cache(maxsize=16)
def _slices(layout: ObservationLayout) -> dict[str, slice]:
    # ObservationLayout.slices rebuilds the dict on every access; layouts are frozen, so cache it.
    return layout.slices


def fractional_success(obs: np.ndarray, layout: ObservationLayout) -> np.ndarray:
    """Fractional success ``[batch]`` of observations ``[batch, obs_dim]`` (goal size = object size)."""
    obs = np.asarray(obs, dtype=np.float64)
    s = _slices(layout)
    # Both boxes in one call (goal size = object size): on small batches numpy's per-call overhead dominates.
    orientations = np.stack([obs[:, s["object_orientation"]], obs[:, s["goal_orientation"]]])
    h_obj, h_goal = aabb_half_extents(orientations, obs[:, s["object_size"]])
    return box_overlap_fraction(obs[:, s["object_position"]], h_obj, obs[:, s["goal_position"]], h_goal)


def orientation_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in ``[0, pi]``) between quaternions: ``2 acos |<q1, q2>| / (|q1| |q2|)``."""
    norms = np.sqrt(np.sum(q1 * q1, axis=-1) * np.sum(q2 * q2, axis=-1))
    dot = np.abs(np.sum(q1 * q2, axis=-1)) / np.maximum(norms, 1e-12)
    return 2 * np.arccos(np.minimum(dot, 1.0))


def _before_after(obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """``[2, batch, obs_dim]``: both states, so each quantity is computed with one set of numpy calls."""
    return np.stack([np.asarray(obs, dtype=np.float64), np.asarray(next_obs, dtype=np.float64)])


def _tips_to_object(x: np.ndarray, s: dict[str, slice]) -> np.ndarray:
    """``[..., 3 tips, 3]`` fingertip positions minus the object position."""
    return x[..., s["fingertip_positions"]].reshape(x.shape[:-1] + (3, 3)) - x[..., None, s["object_position"]]


def _tip_distance(x: np.ndarray, s: dict[str, slice]) -> np.ndarray:
    """Frobenius norm of the 3x3 fingertips-minus-object matrix, ``[...]``."""
    return np.sqrt(np.sum(np.square(_tips_to_object(x, s)), axis=(-2, -1)))


def pushing_terms(
    obs: np.ndarray, next_obs: np.ndarray, layout: ObservationLayout, needed: Sequence[bool] | None = None
) -> np.ndarray:
    """The 3 CausalWorld pushing terms, ``[batch, 3]``.

    1. decrease of the fingertips-to-block distance (Frobenius over the 3 tips);
    2. decrease of the block-to-goal distance;
    3. decrease of the block-to-goal orientation angle.

    The goal is read from ``obs`` for both states (it is constant within an episode). ``needed``
    (one flag per term) lets a caller skip the orientation term, which the default weights switch
    off; a skipped term is 0.
    """
    s = _slices(layout)
    x = _before_after(obs, next_obs)
    goal, goal_orientation = x[0, :, s["goal_position"]], x[0, :, s["goal_orientation"]]
    tips = _tip_distance(x, s)
    if needed is None or needed[2]:
        orientation = orientation_angle(goal_orientation, x[..., s["object_orientation"]])
    else:
        orientation = np.zeros_like(tips)
    quantities = np.stack([tips, np.sqrt(np.sum(np.square(goal - x[..., s["object_position"]]), axis=-1)), orientation], -1)
    return quantities[0] - quantities[1]


def picking_terms(
    obs: np.ndarray, next_obs: np.ndarray, layout: ObservationLayout, needed: Sequence[bool] | None = None
) -> np.ndarray:
    """The 8 CausalWorld picking terms, ``[batch, 8]``.

    1. decrease of ``|z_block - z_goal|``;
    2. ``-|z_block - z_goal|``;
    3. decrease of the block's horizontal distance to the arena centre;
    4. minus that distance;
    5. decrease of the fingertips-to-block distance (Frobenius);
    6. minus that distance;
    7. minus the sum of the two smallest per-tip means of ``|tip - block|`` after zeroing the
       components smaller than the block size (the fingers "outside the bounding box");
    8. minus the norm of the joint-velocity change.

    ``needed`` (one flag per term) lets a caller skip term 7, which the default weights switch off;
    a skipped term is 0.
    """
    s = _slices(layout)
    x = _before_after(obs, next_obs)
    position = x[..., s["object_position"]]
    # [2, batch, 3]: height gap to the goal, horizontal distance to the centre, fingertip distance.
    q = np.stack(
        [
            np.abs(position[..., 2] - x[0, :, s["goal_position"]][:, 2]),
            np.sqrt(np.sum(np.square(position[..., :2]), axis=-1)),
            _tip_distance(x, s),
        ],
        -1,
    )
    if needed is None or needed[6]:
        outside = np.abs(_tips_to_object(x[1], s))
        outside[outside < x[1, :, None, s["object_size"]]] = 0.0
        two_closest = np.sort(outside.mean(axis=-1), axis=-1)[:, :2].sum(axis=-1)
    else:
        two_closest = np.zeros(x.shape[1])
    dqd = x[1, :, s["joint_velocities"]] - x[0, :, s["joint_velocities"]]
    delta, now = q[0] - q[1], q[1]
    return np.stack(
        [
            delta[:, 0],
            -now[:, 0],
            delta[:, 1],
            -now[:, 1],
            delta[:, 2],
            -now[:, 2],
            -two_closest,
            -np.sqrt(np.sum(np.square(dqd), axis=-1)),
        ],
        -1,
    )


TERMS = {"pushing": pushing_terms, "picking": picking_terms}
DEFAULT_WEIGHTS = {"pushing": PUSHING_WEIGHTS, "picking": PICKING_WEIGHTS}
#: Names of the terms, in the order of :func:`pushing_terms` / :func:`picking_terms` (used for the
#: per-episode sums an env reports in ``info["episode_reward_terms"]``). Short: SB3's console logger
#: truncates keys to 36 characters. ``*_approach`` is the decrease of a distance, ``goal_rotation`` the
#: decrease of the angle to the goal orientation.
TERM_NAMES = {
    "pushing": ("tip_approach", "goal_approach", "goal_rotation"),
    "picking": (
        "height_approach",
        "height_gap",
        "centre_approach",
        "centre_distance",
        "tip_approach",
        "tip_distance",
        "tips_outside",
        "joint_accel",
    ),
}


def weighted_terms(
    task: str,
    obs: np.ndarray,
    next_obs: np.ndarray,
    layout: ObservationLayout,
    weights: Sequence[float],
    fractional_weight: float,
    dt: float,
    success: np.ndarray | None = None,
) -> np.ndarray:
    """Each term's contribution to the reward, ``[batch, n_terms + 1]``: ``w_i * term_i * dt`` for the
    task's dense terms, then ``fractional_weight * fractional_success(next_obs) * dt``. Their sum is
    :func:`dense_reward`. Terms with weight 0 are not computed (their column is 0)."""
    next_obs = np.asarray(next_obs, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if success is None:
        success = fractional_success(next_obs, layout)
    dense = TERMS[task](obs, next_obs, layout, needed=tuple(weights != 0)) * weights
    return np.concatenate([dense, fractional_weight * np.asarray(success, dtype=np.float64)[:, None]], axis=1) * dt


def dense_reward(
    task: str,
    obs: np.ndarray,
    next_obs: np.ndarray,
    layout: ObservationLayout,
    weights: Sequence[float],
    fractional_weight: float,
    dt: float,
    success: np.ndarray | None = None,
) -> np.ndarray:
    """CausalWorld's default dense reward of a batch of transitions, ``[batch]``.

    :param task: ``"pushing"`` or ``"picking"``.
    :param obs: ``[batch, obs_dim]`` observations before the step (physical units).
    :param next_obs: ``[batch, obs_dim]`` observations after the step (physical units).
    :param layout: the observation layout.
    :param weights: one weight per term of the task.
    :param fractional_weight: weight of the fractional success of ``next_obs``.
    :param dt: env step duration in seconds (the reward is scaled by it, as in CausalWorld).
    :param success: ``fractional_success(next_obs)`` when the caller already has it.
    """
    return weighted_terms(task, obs, next_obs, layout, weights, fractional_weight, dt, success).sum(axis=1)
