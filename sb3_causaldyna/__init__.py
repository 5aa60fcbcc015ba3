"""CausalDyna and MBPO for Stable-Baselines3.

Importing this package also registers the tasks of :mod:`sb3_causaldyna_envs` with Gymnasium.
"""

import os

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids with Gymnasium)
from sb3_causaldyna.causaldyna import CausalDyna
from sb3_causaldyna.mbpo import MBPO

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as _f:
    __version__ = _f.read().strip()

__all__ = ["MBPO", "CausalDyna", "__version__"]
