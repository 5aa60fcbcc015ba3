"""PyBullet TriFinger manipulation tasks with configurable object properties, for Gymnasium.

Importing this package registers every task id with Gymnasium (Gymnasium 1.x has no plugin
entry point, so the import is what registers them; ``gym.make("sb3_causaldyna_envs:PushingMass-v0")``
imports it for you).
"""

from __future__ import annotations

import gymnasium as gym

from sb3_causaldyna_envs.base import PropertyEnv, PropertyPreset
from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.properties import Choice, Fixed, PropertyDistribution, Uniform, as_distribution

__all__ = [
    "ENV_IDS",
    "Choice",
    "Fixed",
    "ObservationLayout",
    "PropertyDistribution",
    "PropertyEnv",
    "PropertyPreset",
    "Uniform",
    "as_distribution",
]

#: id -> (entry point, registration kwargs). Each task comes in the paper's two settings:
#: ``<Task>-v0`` (out-of-distribution) and ``<Task>Unbalanced-v0`` (90/5/5 head/tail mix).
_TASKS: dict[str, str] = {
    "PushingMass": "sb3_causaldyna_envs.trifinger.tasks:PushingMassEnv",
    "PickingMass": "sb3_causaldyna_envs.trifinger.tasks:PickingMassEnv",
    "PushingFriction": "sb3_causaldyna_envs.trifinger.tasks:PushingFrictionEnv",
    "PuckMass": "sb3_causaldyna_envs.puck:PuckMassEnv",
}

ENV_IDS: list[str] = []
for _name, _entry in _TASKS.items():
    for _suffix, _preset in (("", "ood"), ("Unbalanced", "unbalanced")):
        _id = f"{_name}{_suffix}-v0"
        if _id not in gym.registry:
            gym.register(id=_id, entry_point=_entry, kwargs={"preset": _preset})
        ENV_IDS.append(_id)
