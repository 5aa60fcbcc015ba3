"""The TriFinger (edu) robot: URDF generation, PD joint-position control and state reading.

Kinematic and inertial numbers (joint placements, link offsets, masses, inertias, joint limits)
are read off ``robot_properties_fingers`` 2.0.2, ``urdf/edu/trifingeredu.urdf``
(Open Dynamic Robot Initiative / MPI-IS, BSD-3-Clause). The collision geometry is *not* the
original meshes: every moving link is one capsule fitted to the bounding box of its mesh, because
convex hulls of the meshes with self-collision on cost about 3x the simulation time (see
``research-causalworld.md`` section 5). The robot base height above the floor, the control gains
and the action bounds follow CausalWorld's defaults (``envs/robot/trifinger.py``), so that
fingertips reach the floor with straight fingers.

The package does not depend on ``robot_properties_fingers`` at runtime: :func:`trifinger_urdf`
writes the URDF text itself.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pybullet as p

#: Finger mounting angles (degrees); also the suffix of every link and joint name.
FINGER_ANGLES: tuple[int, ...] = (0, 120, 240)
#: Height of the finger mounting plane above the floor surface: CausalWorld's ``ROBOT_HEIGHT``
#: 0.34 minus its ``FLOOR_HEIGHT`` 0.011. With straight fingers the tips then touch the floor.
BASE_HEIGHT: float = 0.329
#: Radius of the finger mounting points around the vertical axis (trifingeredu.urdf).
FINGER_RADIUS: float = 0.0455
#: Radius of the fingertip hemisphere (lowest point of ``lower_link.stl`` below the tip frame).
TIP_RADIUS: float = 0.0095

#: Per-finger bounds of the normalised joint-position action (CausalWorld), tiled for 3 fingers.
JOINT_TARGET_LOW = np.tile([-1.57, -1.2, -3.0], 3)
JOINT_TARGET_HIGH = np.tile([1.0, 1.57, 3.0], 3)
#: Rest pose every episode starts from (CausalWorld ``get_rest_pose``).
REST_POSE = np.tile([0.0, math.pi / 4, -math.pi / 4], 3)
#: PD gains and torque safety of the edu robot (CausalWorld / trifinger_simulation).
KP = np.tile([10.0, 10.0, 10.0], 3)
KD = np.tile([0.1, 0.3, 0.001], 3)
SAFETY_KD = np.tile([0.08, 0.08, 0.04], 3)
MAX_TORQUE: float = 0.36

#: Lateral friction of the finger links. It is PyBullet's default, which is also what CausalWorld
#: gets (its intended 0.1 is dropped by the ``maxJointVelocity`` trap), so finger/block mu = 0.5.
FINGER_FRICTION: float = 0.5

_MATERIALS = {0: "0.6 0.0 0.0 1", 120: "0.0 0.6 0.0 1", 240: "0.0 0.0 0.6 1"}


def _inertial(mass: float, xyz: str, ixx: float, ixy: float, ixz: float, iyy: float, iyz: float, izz: float) -> str:
    return (
        f'<inertial><origin xyz="{xyz}" rpy="0 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" izz="{izz}"/></inertial>'
    )


def _capsule(xyz: str, rpy: str, radius: float, length: float, material: str) -> str:
    geometry = f'<geometry><capsule radius="{radius}" length="{length}"/></geometry>'
    origin = f'<origin xyz="{xyz}" rpy="{rpy}"/>'
    return f'<visual>{origin}{geometry}<material name="{material}"/></visual><collision>{origin}{geometry}</collision>'


def _finger(angle: int) -> str:
    """Links and joints of one finger, placed like ``base_to_finger_<angle>`` of trifingeredu.urdf."""
    a = math.radians(angle)
    mat = f"finger_{angle}_material"
    # Mounting point: finger 0 at (-r, 0) of the trifinger base frame, the others rotated by -angle.
    x, y = -FINGER_RADIUS * math.cos(-a), -FINGER_RADIUS * math.sin(-a)
    # Upper link: long motor arm along -x that rotates about its own axis (mesh x in [-0.18, 0.0195],
    # y in [-0.014, 0.025], radius 0.0225). Middle link: mesh x +-0.022, y [-0.037, 0.0015],
    # z [-0.182, 0.0155]. Lower link: ends in the tip hemisphere at (0, -0.008, -0.16).
    upper = _capsule("-0.08025 0.0055 0", f"0 {math.pi / 2} 0", 0.0225, 0.1545, mat)
    middle = _capsule("0 -0.018 -0.08325", "0 0 0", 0.02, 0.1575, mat)
    lower = _capsule("0 -0.008 -0.08", "0 0 0", TIP_RADIUS, 0.16, mat)
    # Visual only: the top bar of the finger holder (base_top.stl), so pictures show the mounting.
    holder = (
        '<visual><origin xyz="-0.0892 0 0.075" rpy="0 0 0"/><geometry><box size="0.2294 0.04 0.01"/></geometry>'
        f'<material name="{mat}"/></visual>'
    )
    limit = 'effort="1000" velocity="1000"'
    return f"""
  <material name="{mat}"><color rgba="{_MATERIALS[angle]}"/></material>
  <link name="finger_base_link_{angle}">{holder}{_inertial(1.0, "-0.1 0 0.4", 0.060833, 0, 0, 0.056667, 0, 0.010833)}</link>
  <joint name="base_to_finger_{angle}" type="fixed"><parent link="trifinger_base_link"/>
    <child link="finger_base_link_{angle}"/><origin xyz="{x!r} {y!r} 0" rpy="0 0 {-a!r}"/></joint>
  <link name="finger_upper_link_{angle}">{upper}{_inertial(0.14854, "-0.079 0 0", 3e-5, 5e-5, 0, 4.1e-4, 0, 4.1e-4)}</link>
  <joint name="finger_base_to_upper_joint_{angle}" type="revolute"><parent link="finger_base_link_{angle}"/>
    <child link="finger_upper_link_{angle}"/><axis xyz="-1 0 0"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <limit lower="{-math.pi / 2!r}" upper="{math.pi / 2!r}" {limit}/></joint>
  <link name="finger_middle_link_{angle}">{middle}{_inertial(0.14854, "0 -0.019 -0.079", 4.1e-4, 0, 0, 4.1e-4, 5e-5, 3e-5)}</link>
  <joint name="finger_upper_to_middle_joint_{angle}" type="revolute"><parent link="finger_upper_link_{angle}"/>
    <child link="finger_middle_link_{angle}"/><axis xyz="0 1 0"/><origin xyz="0 -0.014 0" rpy="0 0 0"/>
    <limit lower="{-math.pi / 2!r}" upper="{math.pi / 2!r}" {limit}/></joint>
  <link name="finger_lower_link_{angle}">{lower}{_inertial(0.0307, "0 -0.009 -0.089", 1.2e-4, 0, 0, 1.2e-4, 0, 0)}</link>
  <joint name="finger_middle_to_lower_joint_{angle}" type="revolute"><parent link="finger_middle_link_{angle}"/>
    <child link="finger_lower_link_{angle}"/><axis xyz="0 1 0"/><origin xyz="0 -0.03745 -0.16" rpy="0 0 0"/>
    <limit lower="{-math.pi!r}" upper="{math.pi!r}" {limit}/></joint>
  <link name="finger_tip_link_{angle}">{_inertial(0.01, "0 0 0", 1.6667e-7, 0, 0, 1.6667e-7, 0, 1.6667e-7)}</link>
  <joint name="finger_lower_to_tip_joint_{angle}" type="fixed"><parent link="finger_lower_link_{angle}"/>
    <child link="finger_tip_link_{angle}"/><origin xyz="0 -0.008 -0.16" rpy="0 0 0"/></joint>"""


def trifinger_urdf() -> str:
    """The URDF text of the TriFinger edu robot with capsule collision shapes.

    Numbers from robot_properties_fingers' ``trifingeredu.urdf`` (BSD-3-Clause); the inertias are
    the original ones, which that file itself marks as approximate.
    """
    fingers = "".join(_finger(angle) for angle in FINGER_ANGLES)
    return f"""<?xml version="1.0"?>
<!-- Generated by sb3_causaldyna_envs.trifinger.robot from the numbers of robot_properties_fingers
     urdf/edu/trifingeredu.urdf (BSD-3-Clause); collision meshes replaced by capsules. -->
<robot name="trifingeredu_capsules">
  <link name="base_link">{_inertial(1.0, "0 0 0", 4.1667e-6, 0, 0, 4.1667e-6, 0, 4.1667e-6)}</link>
  <link name="trifinger_base_link">{_inertial(1.0, "0 0 0", 4.1667e-6, 0, 0, 4.1667e-6, 0, 4.1667e-6)}</link>
  <joint name="base_to_trifinger_base_joint" type="fixed"><parent link="base_link"/>
    <child link="trifinger_base_link"/><origin xyz="0 0 {BASE_HEIGHT}" rpy="0 0 {-math.pi / 2!r}"/></joint>{fingers}
</robot>
"""


def denormalise_action(action: np.ndarray) -> np.ndarray:
    """Map a normalised action in ``[-1, 1]^9`` (clipped) to joint-position targets in radians."""
    a = np.minimum(np.maximum(np.asarray(action, dtype=np.float64), -1.0), 1.0)
    return JOINT_TARGET_LOW + (a + 1.0) * 0.5 * (JOINT_TARGET_HIGH - JOINT_TARGET_LOW)


def pd_torque(target: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """CausalWorld's PD law with its torque safety: clip, subtract ``safety_kd * qd``, clip again.

    :param target: joint-position targets (rad), ``[9]``.
    :param q: joint positions (rad), ``[9]``.
    :param qd: joint velocities (rad/s), ``[9]``.
    :return: joint torques (Nm), ``[9]``.
    """
    tau = KP * (target - q) - KD * qd
    # np.minimum/np.maximum: np.clip is several times slower on 9-element arrays.
    tau = np.minimum(np.maximum(tau, -MAX_TORQUE), MAX_TORQUE) - SAFETY_KD * qd
    return np.minimum(np.maximum(tau, -MAX_TORQUE), MAX_TORQUE)


class TriFingerRobot:
    """The robot loaded into one PyBullet client, with PD control run at every physics step.

    :param client: PyBullet physics client id.
    """

    def __init__(self, client: int):
        self.client = client
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="trifingeredu_")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(trifinger_urdf())
            flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
            # Self-collision between fingers on; links of one finger never collide with each other
            # (they are chained, and the real joint limits keep them apart).
            self.body = p.loadURDF(path, useFixedBase=True, flags=flags, physicsClientId=client)
        finally:
            os.remove(path)
        names = {
            p.getJointInfo(self.body, j, physicsClientId=client)[1].decode(): j
            for j in range(p.getNumJoints(self.body, physicsClientId=client))
        }
        self.joint_indices = [
            names[f"finger_{part}_joint_{angle}"]
            for angle in FINGER_ANGLES
            for part in ("base_to_upper", "upper_to_middle", "middle_to_lower")
        ]
        self.tip_indices = [names[f"finger_lower_to_tip_joint_{angle}"] for angle in FINGER_ANGLES]
        for j in range(p.getNumJoints(self.body, physicsClientId=client)):
            # Two calls on purpose: pybullet 3.2.7 drops every other argument of changeDynamics when
            # maxJointVelocity is passed in the same call. 1e3 rad/s as CausalWorld (default 100).
            p.changeDynamics(self.body, j, maxJointVelocity=1e3, physicsClientId=client)
            p.changeDynamics(self.body, j, lateralFriction=FINGER_FRICTION, physicsClientId=client)
        # Disable the default velocity motors, or they would fight the torque commands.
        p.setJointMotorControlArray(self.body, self.joint_indices, p.VELOCITY_CONTROL, forces=[0.0] * 9, physicsClientId=client)
        self.q = REST_POSE.copy()
        self.qd = np.zeros(9)

    def reset(self, q: np.ndarray | None = None) -> None:
        """Put the joints at ``q`` (default: the rest pose) with zero velocity."""
        q = REST_POSE if q is None else np.asarray(q, dtype=np.float64)
        p.resetJointStatesMultiDof(
            self.body,
            self.joint_indices,
            targetValues=[[v] for v in q],
            targetVelocities=[[0.0]] * 9,
            physicsClientId=self.client,
        )
        self.read_joints()

    def read_joints(self) -> None:
        """Read joint positions and velocities into ``self.q`` and ``self.qd`` (one PyBullet call)."""
        states = p.getJointStates(self.body, self.joint_indices, physicsClientId=self.client)
        self.q = np.array([s[0] for s in states])
        self.qd = np.array([s[1] for s in states])

    def step(self, target: np.ndarray, n_substeps: int) -> None:
        """Track joint ``target`` for ``n_substeps`` physics steps, recomputing the PD torque each step.

        ``self.q``/``self.qd`` always hold the state after the last physics step, so each sub-step
        costs one read, one torque command and one ``stepSimulation``.
        """
        body, joints, client = self.body, self.joint_indices, self.client
        for _ in range(n_substeps):
            tau = pd_torque(target, self.q, self.qd)
            p.setJointMotorControlArray(body, joints, p.TORQUE_CONTROL, forces=tau.tolist(), physicsClientId=client)
            p.stepSimulation(physicsClientId=client)
            self.read_joints()

    def fingertip_positions(self) -> np.ndarray:
        """World positions of the three fingertip frames (centres of the tip hemispheres), ``[9]``."""
        states = p.getLinkStates(self.body, self.tip_indices, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array([s[4] for s in states]).reshape(9)
