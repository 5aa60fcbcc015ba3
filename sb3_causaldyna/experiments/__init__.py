"""The paper's experiments: configuration, resumable cells, parallel runner and report.

- :mod:`~sb3_causaldyna.experiments.config` -- the rl-zoo3 YAML entries resolved for a cell (the rules, shared with
  ``causaldyna-train``, are :mod:`sb3_causaldyna.hyperparams.schema`);
- :mod:`~sb3_causaldyna.experiments.cell` -- one (method, seed) cell: checkpoints, resume, records;
- :mod:`~sb3_causaldyna.experiments.settings` -- what a run is asked to do, one frozen object (the command line builds it,
  :func:`~sb3_causaldyna.experiments.runner.run_experiment` takes it);
- :mod:`~sb3_causaldyna.experiments.runner` -- ``causaldyna-experiment`` (``python -m sb3_causaldyna.experiments``): validation, local and Ray backends;
- :mod:`~sb3_causaldyna.experiments.control` -- folder locks, stop requests (SIGINT / SIGTERM / stop file);
- :mod:`~sb3_causaldyna.experiments.report` -- plots and ``report.md``; :mod:`~sb3_causaldyna.experiments.paper` -- the paper's numbers;
- :mod:`~sb3_causaldyna.experiments.analysis` -- ``model-error`` and ``compare``; :mod:`~sb3_causaldyna.experiments.export` --
  ``export``, an experiment's records copied out of its run folder.
"""

from sb3_causaldyna.experiments.config import AlgoConfig, load_config
from sb3_causaldyna.experiments.report import build_report
from sb3_causaldyna.experiments.runner import main, prepare_experiment, run_experiment
from sb3_causaldyna.experiments.settings import ExperimentSettings, resolve_env_id
from sb3_causaldyna.hyperparams.schema import ALGORITHMS, get_algorithm_class, parse_overrides

__all__ = [
    "ALGORITHMS",
    "AlgoConfig",
    "ExperimentSettings",
    "build_report",
    "get_algorithm_class",
    "load_config",
    "main",
    "parse_overrides",
    "prepare_experiment",
    "resolve_env_id",
    "run_experiment",
]
