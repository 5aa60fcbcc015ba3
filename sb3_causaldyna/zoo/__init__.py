"""Training with rl-zoo3 and tuning with Optuna, without forking rl-zoo3.

Console scripts (and ``python -m sb3_causaldyna.zoo train|enjoy|record-video|plot ...``):

- ``causaldyna-train`` -- :func:`train_main`, rl-zoo3's ``train`` with ``--algo causaldyna|mbpo|sac``;
- ``causaldyna-enjoy`` -- :func:`enjoy_main`, rl-zoo3's ``enjoy``;
- ``causaldyna-record-video`` -- :func:`record_video_main`, rl-zoo3's ``record_video``;
- ``causaldyna-plot`` -- :func:`plot_main`, the runs' fractional success and success rate as a PNG file
  (:mod:`sb3_causaldyna.zoo.plot`).

Importing this module imports rl-zoo3 (``import sb3_causaldyna`` does not).
"""

from sb3_causaldyna.zoo.callbacks import FractionalSuccessEvalCallback
from sb3_causaldyna.zoo.cli import enjoy_main, main, plot_main, record_video_main, train_main
from sb3_causaldyna.zoo.exp_manager import (
    CausalDynaExperimentManager,
    ConfigurationError,
    check_hyperparameters,
    default_conf_file,
)
from sb3_causaldyna.zoo.registry import (
    ZOO_ALGOS,
    register_algorithms,
    sample_causaldyna_params,
    sample_mbpo_params,
)
from sb3_causaldyna.zoo.tuning import JournalFileStorageWithHeartbeat, open_storage
from sb3_causaldyna.zoo.wrappers import CounterfactualFSRWrapper, EpisodeFSRRecorder

__all__ = [
    "ZOO_ALGOS",
    "CausalDynaExperimentManager",
    "ConfigurationError",
    "CounterfactualFSRWrapper",
    "EpisodeFSRRecorder",
    "FractionalSuccessEvalCallback",
    "JournalFileStorageWithHeartbeat",
    "check_hyperparameters",
    "default_conf_file",
    "enjoy_main",
    "main",
    "open_storage",
    "plot_main",
    "record_video_main",
    "register_algorithms",
    "sample_causaldyna_params",
    "sample_mbpo_params",
    "train_main",
]
