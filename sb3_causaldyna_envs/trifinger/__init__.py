"""PyBullet TriFinger (edu) tasks after CausalWorld: pushing and picking a block with observed properties.

- :mod:`.robot` -- URDF generation, PD joint-position control, joint/fingertip state;
- :mod:`.scene` -- floor, wall, block and goal marker;
- :mod:`.rewards` -- CausalWorld's dense rewards and fractional success, vectorised over observations;
- :mod:`.tasks` -- :class:`TriFingerTaskEnv` and the three task classes.
"""

from sb3_causaldyna_envs.trifinger.rewards import cuboid_overlap_fraction, dense_reward, fractional_success
from sb3_causaldyna_envs.trifinger.tasks import PickingMassEnv, PushingFrictionEnv, PushingMassEnv, TriFingerTaskEnv

__all__ = [
    "PickingMassEnv",
    "PushingFrictionEnv",
    "PushingMassEnv",
    "TriFingerTaskEnv",
    "cuboid_overlap_fraction",
    "dense_reward",
    "fractional_success",
]
