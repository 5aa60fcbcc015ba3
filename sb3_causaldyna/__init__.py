"""CausalDyna and MBPO for Stable-Baselines3.

Importing this package also registers the tasks of :mod:`sb3_causaldyna_envs` with Gymnasium.
"""

import os

from sb3_causaldyna._startup import quiet_interrupt_while_starting

# Before the imports of torch and SB3 (seconds): Ctrl-C while a command-line tool starts is one line, not a traceback.
quiet_interrupt_while_starting()

import sb3_causaldyna_envs  # noqa: E402, F401  (registers the task ids with Gymnasium)
from sb3_causaldyna.causaldyna import CausalDyna  # noqa: E402
from sb3_causaldyna.mbpo import MBPO  # noqa: E402

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as _f:
    __version__ = _f.read().strip()

__all__ = ["MBPO", "CausalDyna", "__version__"]
