"""Exact forward kinematics of the package's TriFinger: fingertip positions from joint positions.

A learned world model can predict the 9 joint positions and compute the 9 fingertip entries of the
observation from them (:func:`fingertip_positions_torch`, batched and differentiable) instead of
predicting them, so that predicted fingertips are always consistent with predicted joints.

The result is in exactly the coordinates of the observation's ``fingertip_positions`` entries before
normalisation: :meth:`.TriFingerRobot.fingertip_positions` returns PyBullet's
``worldLinkFramePosition`` of the three ``finger_tip_link_<angle>`` links, that is the origin of
the URDF tip frame (the centre of the tip hemisphere; it is also the tip link's centre of mass, its
inertial origin being zero), in world coordinates. The robot is loaded at the world origin with no
rotation and the floor surface is at ``z = 0`` (:mod:`.scene`), so world coordinates are the
floor-relative ones; ``BASE_HEIGHT`` is part of the kinematic chain and nothing is subtracted.

The chain is the one :func:`.robot.trifinger_urdf` writes, link by link:
``base_link`` -> (``z = BASE_HEIGHT``, yaw ``BASE_YAW``) ``trifinger_base_link`` -> (mounting point at
radius ``FINGER_RADIUS``, yaw ``-angle``) ``finger_base_link_<angle>`` -> three revolute joints ->
fixed tip frame. Every joint origin of a finger has ``rpy="0 0 0"``, so each link frame is its
parent's, shifted by the joint origin's ``xyz`` and rotated about the joint axis.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th

from sb3_causaldyna_envs.trifinger.robot import BASE_HEIGHT, FINGER_ANGLES, FINGER_RADIUS

# The numbers below appear only inline in the URDF text of robot.py (``trifinger_urdf`` / ``_finger``),
# which has no module-level names for them; each is defined once here, named after its URDF element.

#: Yaw of ``trifinger_base_link`` in ``base_link``: ``base_to_trifinger_base_joint`` origin ``rpy="0 0 -pi/2"``.
BASE_YAW: float = -math.pi / 2
#: Joint axes of ``finger_base_to_upper_joint``, ``finger_upper_to_middle_joint`` and
#: ``finger_middle_to_lower_joint`` (``<axis xyz=...>``), in the child (= parent, rpy zero) link frame.
JOINT_AXES: tuple[tuple[float, float, float], ...] = ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
#: Origins (``<origin xyz=...>``) of the same three joints, each in its parent link frame.
JOINT_ORIGINS: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0), (0.0, -0.014, 0.0), (0.0, -0.03745, -0.16))
#: Origin of the fixed ``finger_lower_to_tip_joint`` in ``finger_lower_link`` (the tip frame).
TIP_ORIGIN: tuple[float, float, float] = (0.0, -0.008, -0.16)


def _rotation_z(yaw: float) -> np.ndarray:
    """The ``[3, 3]`` rotation matrix of a yaw (rad) about the z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _finger_mounts() -> tuple[np.ndarray, np.ndarray]:
    """Pose of each ``finger_base_link_<angle>`` in the world frame, float64.

    :return: ``(translations, rotations)``, ``[3, 3]`` (finger, xyz) and ``[3, 3, 3]`` (finger, row, column).
    """
    root_translation = np.array([0.0, 0.0, BASE_HEIGHT])
    root_rotation = _rotation_z(BASE_YAW)
    translations, rotations = [], []
    for angle in FINGER_ANGLES:
        a = math.radians(angle)
        # The same formula as robot._finger: finger 0 at (-r, 0) of the trifinger base frame, the others
        # rotated by -angle; the joint origin is that point with yaw -angle.
        mount = np.array([-FINGER_RADIUS * math.cos(-a), -FINGER_RADIUS * math.sin(-a), 0.0])
        translations.append(root_translation + root_rotation @ mount)
        rotations.append(root_rotation @ _rotation_z(-a))
    return np.stack(translations), np.stack(rotations)


# Computed once in float64 at import; cast to the caller's dtype/device per call (cheap next to the FK).
_MOUNT_TRANSLATIONS, _MOUNT_ROTATIONS = _finger_mounts()


def _rotate(v: th.Tensor, axis: th.Tensor, angle: th.Tensor) -> th.Tensor:
    """Rotate vectors ``v`` (``[..., 3]``) by ``angle`` (``[...]``, rad) about the unit ``axis`` (``[3]``).

    Rodrigues' formula rather than building matrices: one fused expression per joint, smooth in the
    angle (so gradients are finite everywhere) and batched through broadcasting.
    """
    c, s = th.cos(angle)[..., None], th.sin(angle)[..., None]
    k = axis.expand_as(v)
    return v * c + th.linalg.cross(k, v, dim=-1) * s + k * (v * k).sum(-1, keepdim=True) * (1.0 - c)


def fingertip_positions_torch(joint_positions: th.Tensor) -> th.Tensor:
    """Fingertip positions (m) of the TriFinger from its joint positions, batched and differentiable.

    Exactly what :meth:`.TriFingerRobot.fingertip_positions` reads from PyBullet: the tip frame
    origins in world (= floor-relative) coordinates, i.e. the physical values of the observation's
    ``fingertip_positions`` entries (map observations with ``observation_layout.to_physical`` first).

    :param joint_positions: ``[..., 9]`` joint angles (rad) in the observation's order: for each
        finger (0, 120, 240 degrees) its base-to-upper, upper-to-middle and middle-to-lower joint.
        Any floating dtype and device; the result has the same.
    :return: ``[..., 9]`` fingertip positions (m), finger by finger, each ``x, y, z``.
    """
    if joint_positions.shape[-1:] != (9,):
        raise ValueError(f"joint_positions has shape {tuple(joint_positions.shape)}: the last dimension must be 9")
    if not joint_positions.is_floating_point():
        raise TypeError(f"joint_positions has dtype {joint_positions.dtype}: a floating dtype is needed")
    options = {"dtype": joint_positions.dtype, "device": joint_positions.device}
    q = joint_positions.reshape(*joint_positions.shape[:-1], 3, 3)  # [..., finger, joint]
    axes = th.as_tensor(JOINT_AXES, **options)
    origins = th.as_tensor(JOINT_ORIGINS, **options)
    # From the tip inwards: the tip point in each link frame is that joint's origin plus the rotated
    # tip point of the child link, so three rotations give it in finger_base_link.
    v = th.as_tensor(TIP_ORIGIN, **options).expand(*q.shape[:-1], 3)  # [..., finger, xyz]
    for j in (2, 1, 0):
        v = origins[j] + _rotate(v, axes[j], q[..., j])
    translations = th.as_tensor(_MOUNT_TRANSLATIONS, **options)
    rotations = th.as_tensor(_MOUNT_ROTATIONS, **options)
    tips = translations + th.einsum("fij,...fj->...fi", rotations, v)
    return tips.reshape(*joint_positions.shape[:-1], 9)


def fingertip_positions(joint_positions: np.ndarray) -> np.ndarray:
    """NumPy convenience of :func:`fingertip_positions_torch`, in float64.

    :param joint_positions: ``[..., 9]`` joint angles (rad), observation order.
    :return: ``[..., 9]`` fingertip positions (m), float64.
    """
    q = th.as_tensor(np.asarray(joint_positions, dtype=np.float64))
    with th.no_grad():
        return fingertip_positions_torch(q).numpy()
