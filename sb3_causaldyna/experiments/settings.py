"""What a run of ``causaldyna-experiment ood|unbalanced`` is asked to do: one frozen settings object.

The command line builds it once from its flags (one field per flag); the Python API takes it::

    from sb3_causaldyna.experiments import ExperimentSettings, run_experiment

    run_experiment(ExperimentSettings("ood", "PuckMass-v0", out="results/experiments/puck-ood", seeds=(0, 1, 2)))

:meth:`ExperimentSettings.resolved` checks every value and fills in what the protocol decides (the env
id of its setting, the absolute folder, the command to record); the budget and the evaluation settings
that an existing experiment folder fixes are filled in by
:func:`~sb3_causaldyna.experiments.runner.prepare_experiment`.
"""

from __future__ import annotations

import dataclasses
import numbers
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_causaldyna.common.checks import check_budget
from sb3_causaldyna.evaluation.experimental_protocols import check_protocol
from sb3_causaldyna.experiments.cell import DEFAULT_CHECKPOINT_INTERVAL_S
from sb3_causaldyna.hyperparams.schema import ALGORITHMS

#: Seeds are below 2**31: numpy and the envs take [0, 2**32), and a resumed cell reseeds with seed + num_timesteps.
MAX_SEED = 2**31
#: Learning-curve evaluations per budget when ``eval_freq`` is not given.
DEFAULT_EVALUATIONS = 25
#: Episodes per value / draws per group of a new experiment's evaluations and final sweep.
DEFAULT_EPISODES = 10
DEFAULT_CHECKPOINT_MINUTES = DEFAULT_CHECKPOINT_INTERVAL_S / 60
BACKENDS = ("local", "ray")
DEFAULT_ALGOS = ("causaldyna", "mbpo", "sac")
DEFAULT_SEEDS = (0, 1, 2)


def resolve_env_id(env_id: str, protocol: str) -> str:
    """The env id a protocol runs on.

    With ``unbalanced``, a base id (``PuckMass-v0``) becomes its ``...Unbalanced-v0`` variant; an id that
    already names a setting is taken as given and must match the protocol, so ``ood`` refuses
    ``PuckMassUnbalanced-v0``.

    :raises ValueError: if the id is not registered, names the other setting, or the unbalanced variant is not registered.
    """
    import importlib

    import gymnasium as gym

    import sb3_causaldyna_envs  # noqa: F401  (registers the ids)

    check_protocol(protocol)
    module, _, name = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        gym.spec(name)
    except (ImportError, gym.error.Error) as exc:
        raise ValueError(f"--env {env_id}: {exc}") from None
    match = re.fullmatch(r"(?P<prefix>.*?)(?P<name>[^:/]+?)(?P<unbalanced>Unbalanced)?-v(?P<version>\d+)", env_id)
    if match is None:
        return env_id
    if protocol == "ood" and match["unbalanced"]:
        raise ValueError(
            f"--env {env_id} is the unbalanced setting; use the `unbalanced` protocol, or the id without 'Unbalanced' for `ood`"
        )
    if protocol == "unbalanced" and not match["unbalanced"]:
        candidate = f"{match['prefix']}{match['name']}Unbalanced-v{match['version']}"
        if candidate.rpartition(":")[2] not in gym.registry:
            raise ValueError(f"--env {env_id}: the unbalanced protocol needs {candidate}, which is not registered")
        return candidate
    return env_id


@dataclass(frozen=True)
class ExperimentSettings:
    """The settings of one run of the experiment runner (the flags of ``causaldyna-experiment ood|unbalanced``).

    :param protocol: ``"ood"`` or ``"unbalanced"``.
    :param env_id: the env id (resolved by :func:`resolve_env_id`).
    :param out: the experiment folder: new, empty, or one this runner wrote.
    :param algos: method names of :data:`~sb3_causaldyna.hyperparams.schema.ALGORITHMS`.
    :param seeds: training seeds.
    :param timesteps: the budget of every cell (default: the YAML's ``n_timesteps``, which must then agree between methods).
    :param hyperparams: overrides, applied to every method that has the key.
    :param n_jobs: parallel processes (default: the cores available); with Ray and no ``address``, the CPUs of the local instance.
    :param eval_freq: env steps between learning-curve points (default: the experiment's recorded one, or ``timesteps / 25``).
        The curve always has a point at the end of training as well.
    :param eval_episodes: episodes per value / draws per group at each point (default: the experiment's recorded one, or 10).
    :param sweep_episodes: episodes per value of the final sweep (default: the experiment's recorded one, or 10).
    :param checkpoint_freq: env steps between checkpoints (default: none by steps).
    :param checkpoint_minutes: wall-time minutes between checkpoints (default 15; ``None`` or 0: none by time).
    :param device: torch device of every cell.
    :param hyperparams_dir: folder of the YAML files (default: the package's).
    :param command: the command line to record (default: a description of the call).
    :param report: write the report at the end.
    :param verbose: 1 prints one line per cell event.
    :param backend: ``"local"`` (processes on this machine) or ``"ray"`` (one Ray task per cell).
    :param address: Ray cluster address (``None``: a Ray instance already initialised in this process, or a new local one).
    :param cpus_per_cell: CPUs Ray reserves per cell.
    :param gpus_per_cell: GPUs Ray reserves per cell (a fraction shares a GPU; needs ``device="cuda"``).
    :param max_retries: Ray reruns of a cell whose worker died; each resumes from the cell's checkpoint.
    """

    protocol: str
    env_id: str
    out: str | Path
    algos: Sequence[str] = DEFAULT_ALGOS
    seeds: Sequence[int] = DEFAULT_SEEDS
    timesteps: int | None = None
    hyperparams: Mapping[str, Any] | None = None
    n_jobs: int | None = None
    eval_freq: int | None = None
    eval_episodes: int | None = None
    sweep_episodes: int | None = None
    checkpoint_freq: int | None = None
    checkpoint_minutes: float | None = DEFAULT_CHECKPOINT_MINUTES
    device: str = "cpu"
    hyperparams_dir: str | Path | None = None
    command: str | None = None
    report: bool = True
    verbose: int = 1
    backend: str = "local"
    address: str | None = None
    cpus_per_cell: float = 1.0
    gpus_per_cell: float = 0.0
    max_retries: int = 3

    def __post_init__(self) -> None:
        # Copies: the caller's lists and dict may change after the settings were made.
        object.__setattr__(self, "algos", tuple(self.algos))
        object.__setattr__(self, "seeds", tuple(self.seeds))
        if self.hyperparams is not None:
            object.__setattr__(self, "hyperparams", dict(self.hyperparams))

    @property
    def overrides(self) -> dict[str, Any]:
        """The ``hyperparams`` overrides (a copy; ``{}`` for none)."""
        return dict(self.hyperparams or {})

    def resolved(self) -> ExperimentSettings:
        """These settings checked, with the env id of the protocol's setting, the folder made absolute and the command to record.

        :raises ValueError: for a bad value, naming the flag, the value and what is allowed.
        :raises ImportError: for ``backend="ray"`` without Ray installed.
        """
        check_protocol(self.protocol)
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend {self.backend!r}: allowed are {list(BACKENDS)}")
        env_id = resolve_env_id(self.env_id, self.protocol)
        out = Path(self.out).absolute()  # absolute: cells may run in other processes, other folders, other machines
        command = self.command
        if command is None:  # called from Python, not from the command line: record the call
            command = (
                f"run_experiment(ExperimentSettings({self.protocol!r}, {env_id!r}, out={str(out)!r}, algos={list(self.algos)}, "
                f"seeds={list(self.seeds)}, timesteps={self.timesteps!r}, hyperparams={self.hyperparams!r}))"
            )
        self._check_methods_and_seeds()
        self._check_numbers()
        self._check_backend()
        return dataclasses.replace(self, env_id=env_id, out=out, command=command)

    def _check_methods_and_seeds(self) -> None:
        algos, seeds = self.algos, self.seeds
        if not algos or not seeds:
            raise ValueError("--algos and --seeds need at least one value each")
        bad_seeds = [s for s in seeds if isinstance(s, bool) or not isinstance(s, numbers.Integral) or not 0 <= s < MAX_SEED]
        if bad_seeds:
            raise ValueError(
                f"--seeds {bad_seeds}: a seed must be an integer in [0, {MAX_SEED - 1}] (numpy's and the envs' range)"
            )
        if len(set(seeds)) != len(seeds) or len(set(algos)) != len(algos):
            raise ValueError(f"duplicate values in --algos {list(algos)} or --seeds {list(seeds)}")
        unknown = [a for a in algos if a not in ALGORITHMS]
        if unknown:
            raise ValueError(f"--algos {unknown}: unknown; allowed are {sorted(ALGORITHMS)}")

    def _check_numbers(self) -> None:
        if self.timesteps is not None:
            check_budget("--timesteps", self.timesteps)
        for name, value, minimum in (
            ("--eval-freq", self.eval_freq, 1),
            ("--eval-episodes", self.eval_episodes, 1),
            ("--sweep-episodes", self.sweep_episodes, 1),
            ("--checkpoint-freq", self.checkpoint_freq, 1),
            ("--checkpoint-minutes", self.checkpoint_minutes, 0),
            ("--n-jobs", self.n_jobs, 1),
            ("--cpus-per-cell", self.cpus_per_cell, 0.01),
            ("--gpus-per-cell", self.gpus_per_cell, 0),
            ("--max-retries", self.max_retries, 0),
        ):
            if value is not None and not value >= minimum:
                raise ValueError(f"{name}={value!r} must be >= {minimum}")

    def _check_backend(self) -> None:
        device, gpus_per_cell = str(self.device), self.gpus_per_cell
        if self.backend == "local":
            if self.address is not None or gpus_per_cell:
                raise ValueError("--address and --gpus-per-cell apply to --backend ray")
            if device.startswith("cuda"):
                import torch

                if not torch.cuda.is_available():
                    raise ValueError(f"--device {device}: CUDA is not available here")
            return
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ImportError("--backend ray needs Ray: pip install 'sb3-causaldyna[ray]' (or pip install ray)") from None
        if self.address is not None and self.n_jobs is not None:
            raise ValueError("--n-jobs sets the CPUs of a local Ray instance; with --address the cluster's resources decide")
        if device.startswith("cuda") and not gpus_per_cell:
            raise ValueError(
                f"--device {device} with --backend ray needs --gpus-per-cell > 0 (Ray hides the GPUs from tasks that reserve none)"
            )
        if gpus_per_cell and not device.startswith("cuda"):
            raise ValueError(
                f"--gpus-per-cell {gpus_per_cell} reserves GPUs for cells that run on --device {device}; give --device cuda"
            )
