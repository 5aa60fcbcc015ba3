"""One cell of an experiment (one method, one seed): train with checkpoints, resume, evaluate, record.

A cell lives in ``<out>/<algo>/seed_<seed>/``:

- ``config.json`` -- what identifies the cell (protocol, env, hyperparameters, evaluation settings);
  a rerun with different values is refused rather than mixing two experiments in one curve;
- ``learning_curve.csv`` -- ``timesteps, fsr_<group>..., eval_time_s`` (see :class:`FractionalSuccessCallback`);
- ``sweep.csv`` -- the final FSR sweep, one row per episode, computed from the final model, which is
  the latest checkpoint's ``model.zip`` (``result.json``'s ``model`` names it);
- ``result.json`` -- status (``running``, ``finished``, ``interrupted``, ``failed``), counters, wall time,
  summaries, versions, machine and the command of every session;
- ``checkpoint/state.json`` + ``checkpoint/step_<n>/`` -- ``model.zip`` (``model.save``: policy,
  dynamics model, optimisers, counters), ``replay_buffer.pkl``, ``curve.csv`` and ``checkpoint.json``
  (counters, wall time, size and SHA-256 of each file) at step ``n``; the latest two are kept;
- ``logs/session_<k>/`` -- SB3's logger output (``progress.csv``, ``log.txt``) of the k-th session;
- ``.lock`` -- held by the process running the cell.

**When a checkpoint is taken.** At the start of a rollout (``on_rollout_start``): after the previous
env step's transition is stored and its ``train()`` has run, so a checkpoint at step ``n`` holds
exactly the first ``n`` transitions and every update made on them, and a resume drops nothing. They
are taken every ``checkpoint_interval_s`` seconds of wall time (default 15 minutes) and/or every
``checkpoint_freq`` env steps, on a stop request (SIGINT, SIGTERM, the experiment's stop file), and at
the end (the final model, after the last update).

**How it is written.** In full under a temporary name, every file flushed to disk, then renamed;
``state.json`` names the latest complete checkpoint and the one before, and is replaced last, so a
kill at any moment leaves a usable checkpoint. A checkpoint that fails to load (a truncated or
corrupt file: checked against the sizes and hashes of its ``checkpoint.json``) is moved aside as
``damaged_step_<n>`` with a warning naming the file, and the cell resumes from the previous one.

Checkpoints of the earlier format (``state.json`` + ``step_<n>/`` without ``checkpoint.json``, taken in
``on_step``, i.e. before that step's transition was stored) resume as they are.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import platform
import re
import shutil
import time
import traceback
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from stable_baselines3.common.callbacks import BaseCallback

from sb3_causaldyna.common.atomic import fsync_path
from sb3_causaldyna.common.dynamics.settings import MODEL_KWARGS_DEFAULTS, moved_to_model_kwargs
from sb3_causaldyna.common.matmul import MatmulBackendCallback, validate_matmul_backend
from sb3_causaldyna.common.non_finite import refuse_non_finite_save
from sb3_causaldyna.evaluation.callbacks import FractionalSuccessCallback
from sb3_causaldyna.evaluation.fractional_success import sweep_fractional_success
from sb3_causaldyna.evaluation.metrics import auc_ratio, summarize_sweep
from sb3_causaldyna.experiments.config import AlgoConfig
from sb3_causaldyna.experiments.control import (
    STOP_FILE,
    FolderBusy,
    FolderLock,
    handle_stop_signals,
    stop_requested,
)
from sb3_causaldyna.experiments.records import (
    UnreadableRecord,
    machine_description,
    read_cell_record,
    read_json,
    software_versions,
    source_commit,
    to_jsonable,
    write_csv,
    write_json,
)
from sb3_causaldyna.hyperparams.schema import EVAL_SEED, constructor_parameters

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")

#: Default wall time between two checkpoints of a cell (seconds).
DEFAULT_CHECKPOINT_INTERVAL_S = 15 * 60.0
CHECKPOINT_FILES = ("model.zip", "replay_buffer.pkl", "curve.csv")
#: Hyperparameters that change how the float arithmetic is done, not what is trained (as ``device`` does), with their
#: defaults. They are not part of a cell's identity, so a cell may resume with another value (e.g.
#: ``matmul_backend="onednn"`` for the rest of a long run), and each session records the value it ran with
#: (``result.json``'s ``sessions``). Like a resume or a move to another CPU, a change moves the cell's later steps
#: at float rounding, nothing else.
EXECUTION_SETTINGS = {"matmul_backend": "default"}


def execution_overrides(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`EXECUTION_SETTINGS` among a run's ``--hyperparams`` overrides (they apply to every method)."""
    return {k: v for k, v in overrides.items() if k in EXECUTION_SETTINGS}


CHECKPOINT_INFO = "checkpoint.json"
_STEP_DIR = re.compile(r"step_(\d+)(?:_\d+)?")


def limit_threads() -> None:
    """One thread for torch and the BLAS libraries: cells run side by side, one per core."""
    for var in THREAD_ENV_VARS:
        os.environ[var] = "1"
    import torch

    torch.set_num_threads(1)


@dataclass(frozen=True)
class CellSpec:
    """A cell to run.

    :param out_dir: the experiment folder.
    :param protocol: ``"ood"`` or ``"unbalanced"``.
    :param env_id: the env id (training and evaluation).
    :param config: the resolved hyperparameters of the method.
    :param seed: the training seed.
    :param total_timesteps: the budget: env steps the cell must have when finished.
    :param eval_freq: env steps between learning-curve evaluations.
    :param eval_episodes: episodes per value / draws per group at each evaluation.
    :param sweep_episodes: episodes per value of the final sweep.
    :param checkpoint_freq: env steps between checkpoints (``None``: no step-based checkpoints).
    :param device: torch device.
    :param command: the command line, recorded with every session.
    :param checkpoint_interval_s: wall-time seconds between checkpoints (``None``: no time-based checkpoints).
    :param execution: the run's :data:`EXECUTION_SETTINGS` for every method, those without the parameter included
        (SB3's SAC: ``matmul_backend`` through :class:`~sb3_causaldyna.common.matmul.MatmulBackendCallback`).
    """

    out_dir: str
    protocol: str
    env_id: str
    config: AlgoConfig
    seed: int
    total_timesteps: int
    eval_freq: int
    eval_episodes: int
    sweep_episodes: int
    checkpoint_freq: int | None
    device: str = "cpu"
    command: str = ""
    checkpoint_interval_s: float | None = DEFAULT_CHECKPOINT_INTERVAL_S
    execution: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def algo(self) -> str:
        return self.config.algo

    @property
    def cell_dir(self) -> Path:
        return Path(self.out_dir) / self.algo / f"seed_{self.seed}"

    @property
    def name(self) -> str:
        return f"{self.algo}/seed_{self.seed}"

    def execution_settings(self) -> dict[str, Any]:
        """Every one of :data:`EXECUTION_SETTINGS` as this run gives it, at its default where the command does not:
        a session runs what its command says (a resume without ``matmul_backend=onednn`` goes back to torch's
        default, whatever the model was saved with), the same for every method."""
        given = {**self.execution, **{k: self.config.entry[k] for k in EXECUTION_SETTINGS if k in self.config.entry}}
        return {k: given.get(k, default) for k, default in EXECUTION_SETTINGS.items()}

    def identity(self) -> dict[str, Any]:
        """What must not change between the runs that build one cell (the budget may)."""
        hyperparams = {k: v for k, v in self.config.entry.items() if k != "n_timesteps" and k not in EXECUTION_SETTINGS}
        return {
            "protocol": self.protocol,
            "env_id": self.env_id,
            "algo": self.algo,
            "seed": self.seed,
            "hyperparams": hyperparams,
            "eval_freq": self.eval_freq,
            "eval_episodes": self.eval_episodes,
            "sweep_episodes": self.sweep_episodes,
            "eval_seed": EVAL_SEED,
        }


class CheckpointError(RuntimeError):
    """No checkpoint of a cell can be loaded."""


class CellInterrupted(Exception):
    """Raised out of ``learn()`` at a consistent point after a stop request (the checkpoint is written).

    :param reason: what asked for the stop (``"SIGINT"``, ``"SIGTERM"``, ``"stop file"``).
    """

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class Checkpoint:
    """One complete checkpoint folder and what is known about it.

    :param directory: the ``step_<n>`` folder.
    :param info: its ``checkpoint.json`` (``num_timesteps``, ``wall_time_s``, ``files``, ...) or, for the
        earlier format, what ``state.json`` says about it.
    """

    directory: Path
    info: dict[str, Any]

    @property
    def num_timesteps(self) -> int:
        return int(self.info["num_timesteps"])

    @property
    def wall_time_s(self) -> float:
        return float(self.info.get("wall_time_s") or 0.0)

    def verify(self) -> None:
        """Check every file against the size and SHA-256 of ``checkpoint.json`` (nothing to check in the earlier format).

        :raises CheckpointError: naming the first file that is missing, truncated or altered.
        """
        for name in CHECKPOINT_FILES:
            path = self.directory / name
            if not path.is_file():
                raise CheckpointError(f"{path}: missing")
            expected = (self.info.get("files") or {}).get(name)
            if expected is None:
                continue
            size = path.stat().st_size
            if size != expected["size"]:
                raise CheckpointError(f"{path}: {size} bytes, {expected['size']} written (truncated or altered)")
            if _sha256(path) != expected["sha256"]:
                raise CheckpointError(f"{path}: its SHA-256 differs from the one written (corrupt)")


def _read_info(directory: Path) -> dict[str, Any] | None:
    """A checkpoint folder's ``checkpoint.json``; ``None`` if it has none (the earlier format) or it is unreadable."""
    try:
        return read_json(directory / CHECKPOINT_INFO)
    except (OSError, ValueError):
        return None


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def _naming(path: Path) -> Iterator[None]:
    """Re-raise any error as a :class:`CheckpointError` that names ``path``."""
    try:
        yield
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"{path}: {type(exc).__name__}: {exc}") from exc


class CheckpointStore:
    """The ``checkpoint/`` folder of a cell: write, list and load its checkpoints (see the module docstring).

    :param directory: the folder.
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)

    def read_state(self) -> dict[str, Any] | None:
        """``state.json``, or ``None`` if it is missing or unreadable (a warning says so)."""
        try:
            return read_json(self.directory / "state.json")
        except (OSError, ValueError) as exc:
            warnings.warn(
                f"{self.directory / 'state.json'} is unreadable ({exc}); looking for checkpoints in {self.directory}",
                stacklevel=2,
            )
            return None

    def candidates(self) -> list[Checkpoint]:
        """Complete checkpoints, the one to resume from first: those ``state.json`` names, then any other, latest first."""
        found: list[Checkpoint] = []
        state = self.read_state()
        if state:
            entries = [state, *state.get("previous", [])]
            for entry in entries:
                directory = self.directory / entry["directory"]
                if (directory / "model.zip").is_file():
                    info = _read_info(directory)
                    found.append(Checkpoint(directory, info or {k: v for k, v in entry.items() if k != "previous"}))
        listed = {c.directory.name for c in found}
        others = []
        for directory in self.directory.glob("step_*"):
            match = _STEP_DIR.fullmatch(directory.name)
            if match is None or directory.name in listed or not (directory / "model.zip").is_file():
                continue
            others.append(Checkpoint(directory, _read_info(directory) or {"num_timesteps": int(match[1])}))
        others.sort(key=lambda c: (c.num_timesteps, c.directory.stat().st_mtime), reverse=True)
        return found + others

    def latest(self) -> Checkpoint | None:
        """The checkpoint to resume from (not verified), or ``None``."""
        candidates = self.candidates()
        return candidates[0] if candidates else None

    def save(self, model: Any, curve: pd.DataFrame, wall_time_s: float, previous: Checkpoint | None) -> Checkpoint:
        """Write a complete checkpoint at ``model.num_timesteps`` and point ``state.json`` to it.

        :param model: the algorithm.
        :param curve: the learning curve so far.
        :param wall_time_s: the cell's wall time up to now.
        :param previous: the checkpoint this one follows (kept as the fallback).
        :return: the new checkpoint.
        """
        step = int(model.num_timesteps)
        self.directory.mkdir(parents=True, exist_ok=True)
        final = self.directory / f"step_{step}"
        k = 0
        while final.exists():  # a second checkpoint at the same step (e.g. the final curve point added)
            k += 1
            final = self.directory / f"step_{step}_{k}"
        tmp = self.directory / f".{final.name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            info = self._write(tmp, model, curve, step, wall_time_s)
            os.replace(tmp, final)
        except BaseException:
            # An interrupt or a full disk mid-write: the previous checkpoints stay, the partial one goes.
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        fsync_path(self.directory)
        checkpoint = Checkpoint(final, info)
        kept = [checkpoint]
        if previous is not None and previous.directory.is_dir():
            kept.append(previous)
        state = {k: v for k, v in info.items() if k != "files"}
        state.update(directory=final.name, format=2, previous=[self._entry(c) for c in kept[1:]])
        write_json(self.directory / "state.json", state)
        self._prune({c.directory.name for c in kept})
        return checkpoint

    @staticmethod
    def _write(folder: Path, model: Any, curve: pd.DataFrame, step: int, wall_time_s: float) -> dict[str, Any]:
        """Write the files of a checkpoint into ``folder`` and flush them to disk.

        :return: the checkpoint's info (also written to ``folder / CHECKPOINT_INFO``).
        """
        # Never a checkpoint of non-finite weights (SAC's included, which saves without the package's check).
        refuse_non_finite_save(model, f"the checkpoint at step {step} in {folder.parent}")
        model.save(folder / "model.zip")
        model.save_replay_buffer(folder / "replay_buffer.pkl")
        write_csv(folder / "curve.csv", curve)
        files = {}
        for name in CHECKPOINT_FILES:
            fsync_path(folder / name)
            files[name] = {"size": (folder / name).stat().st_size, "sha256": _sha256(folder / name)}
        info = {
            "num_timesteps": step,
            "n_evaluations": len(curve),
            "episodes": int(getattr(model, "_episode_num", 0)),
            "n_updates": int(getattr(model, "_n_updates", 0)),
            "replay_buffer_size": int(model.replay_buffer.size()) if getattr(model, "replay_buffer", None) is not None else None,
            "wall_time_s": float(wall_time_s),
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "files": files,
        }
        write_json(folder / CHECKPOINT_INFO, info)
        fsync_path(folder)
        return info

    @staticmethod
    def _entry(checkpoint: Checkpoint) -> dict[str, Any]:
        return {
            "directory": checkpoint.directory.name,
            "num_timesteps": checkpoint.num_timesteps,
            "wall_time_s": checkpoint.wall_time_s,
        }

    def _prune(self, keep: set[str]) -> None:
        for old in self.directory.glob("step_*"):
            if old.name not in keep:
                shutil.rmtree(old, ignore_errors=True)
        for tmp in self.directory.glob(".step_*.tmp"):
            shutil.rmtree(tmp, ignore_errors=True)

    def load(
        self, cls: type, env: Any, device: str, settings: dict[str, Any] | None = None
    ) -> tuple[Any, Checkpoint, list[dict[str, Any]], list[str]]:
        """Load the latest usable checkpoint: model, replay buffer, curve.

        A checkpoint that fails (a file missing, truncated, corrupt or unloadable) is moved aside as
        ``damaged_step_<n>`` once an older one loads, and ``state.json`` then points to the older one.

        :param cls: the algorithm class.
        :param env: the training env.
        :param device: torch device.
        :param settings: attributes given to ``cls.load`` (the run's :data:`EXECUTION_SETTINGS`), checked by it.
        :return: ``(model, checkpoint, curve rows, messages about the checkpoints that failed)``.
        :raises CheckpointError: if none loads (nothing is moved or deleted then).
        """
        failures: list[tuple[Checkpoint, str]] = []
        for checkpoint in self.candidates():
            try:
                checkpoint.verify()
                with _naming(checkpoint.directory / "model.zip"):
                    model = cls.load(checkpoint.directory / "model.zip", env=env, device=device, **(settings or {}))
                with _naming(checkpoint.directory / "replay_buffer.pkl"):
                    model.load_replay_buffer(checkpoint.directory / "replay_buffer.pkl")
                with _naming(checkpoint.directory / "curve.csv"):
                    rows = pd.read_csv(checkpoint.directory / "curve.csv").to_dict("records")
                if int(model.num_timesteps) != checkpoint.num_timesteps:
                    raise CheckpointError(
                        f"{checkpoint.directory / 'model.zip'}: the model has {model.num_timesteps} steps, "
                        f"the checkpoint's record says {checkpoint.num_timesteps}"
                    )
            except CheckpointError as exc:
                failures.append((checkpoint, str(exc)))
                continue
            messages = []
            for damaged, why in failures:
                aside = damaged.directory.with_name(f"damaged_{damaged.directory.name}")
                shutil.rmtree(aside, ignore_errors=True)
                os.replace(damaged.directory, aside)
                messages.append(
                    f"checkpoint {damaged.directory.name} is unusable ({why}); moved to {aside.name}, resuming from {checkpoint.directory.name}"
                )
            if failures:
                state = {k: v for k, v in checkpoint.info.items() if k != "files"}
                state.update(directory=checkpoint.directory.name, format=2, previous=[])
                write_json(self.directory / "state.json", state)
            return model, checkpoint, rows, messages
        if not failures:
            raise CheckpointError(f"{self.directory}: no checkpoint")
        details = "; ".join(why for _, why in failures)
        raise CheckpointError(
            f"no usable checkpoint in {self.directory} ({details}); to restart this cell from step 0, delete {self.directory}"
        )


class CellCheckpointCallback(BaseCallback):
    """Checkpoints a cell at the start of each rollout when one is due, and stops it when asked.

    At ``on_rollout_start`` the previous step's transition is in the replay buffer and its
    ``train()`` has run, so the checkpoint is exactly the state after ``num_timesteps`` steps.

    :param store: the cell's checkpoints.
    :param curve: the learning-curve callback whose rows are saved with the model.
    :param wall_time_before: wall time of the cell's work before this session (seconds).
    :param save_freq: env steps between checkpoints (``None``: none by steps).
    :param save_interval_s: wall-time seconds between checkpoints (``None``: none by time).
    :param previous: the checkpoint the session resumed from.
    :param stop_file: a file whose existence asks for a stop.
    """

    def __init__(
        self,
        store: CheckpointStore,
        curve: FractionalSuccessCallback,
        wall_time_before: float,
        save_freq: int | None = None,
        save_interval_s: float | None = DEFAULT_CHECKPOINT_INTERVAL_S,
        previous: Checkpoint | None = None,
        stop_file: str | os.PathLike | None = None,
    ):
        super().__init__()
        if save_freq is not None and int(save_freq) < 1:
            raise ValueError(f"save_freq={save_freq!r} must be >= 1 or None")
        if save_interval_s is not None and not float(save_interval_s) > 0:
            raise ValueError(f"save_interval_s={save_interval_s!r} must be > 0 or None")
        self.store = store
        self.curve = curve
        self.wall_time_before = wall_time_before
        self.save_freq = None if save_freq is None else int(save_freq)
        self.save_interval_s = None if save_interval_s is None else float(save_interval_s)
        self.latest = previous
        self.stop_file = stop_file
        self.session_start = time.perf_counter()
        self.last_save_time = time.monotonic()
        self.last_saved = previous.num_timesteps if previous is not None else 0

    @property
    def wall_time_s(self) -> float:
        """Wall time of the cell's work up to now."""
        return self.wall_time_before + time.perf_counter() - self.session_start

    def due(self, num_timesteps: int) -> bool:
        """Whether a checkpoint is due at ``num_timesteps`` (by steps or by wall time)."""
        if num_timesteps <= self.last_saved:
            return False
        if self.save_freq is not None and num_timesteps >= (self.last_saved // self.save_freq + 1) * self.save_freq:
            return True
        return self.save_interval_s is not None and time.monotonic() - self.last_save_time >= self.save_interval_s

    def _on_rollout_start(self) -> None:
        reason = stop_requested(self.stop_file)
        if (reason and self.model.num_timesteps > self.last_saved) or self.due(self.model.num_timesteps):
            self.save(self.model)
        if reason:
            raise CellInterrupted(reason)

    def _on_step(self) -> bool:
        return True

    def save(self, model: Any) -> Checkpoint:
        """Write a checkpoint of ``model`` now."""
        self.latest = self.store.save(model, self.curve.curve_frame(), self.wall_time_s, self.latest)
        self.last_saved = self.latest.num_timesteps
        self.last_save_time = time.monotonic()
        return self.latest


def identity_conflict(spec: CellSpec) -> str | None:
    """Why the cell folder of ``spec`` was trained with other settings (``None`` if it was not, or is new). Reads only."""
    previous = read_cell_record(spec.cell_dir / "config.json")
    if previous is None:
        return None
    if isinstance(previous.get("hyperparams"), dict):
        # Cells recorded before model_kwargs hold the world-model settings as flat keys: the same settings. Cells
        # recorded before EXECUTION_SETTINGS left the identity may hold them: they do not count either.
        hyperparams = {k: v for k, v in previous["hyperparams"].items() if k not in EXECUTION_SETTINGS}
        previous = {**previous, "hyperparams": moved_to_model_kwargs(hyperparams)}
    current = json.loads(json.dumps(to_jsonable(spec.identity())))  # as it reads back from the file
    previous, current = _model_defaults_filled(previous, current)
    diff = sorted(k for k in set(previous) | set(current) if previous.get(k) != current.get(k))
    if not diff:
        return None
    details = "; ".join(f"{k}: was {previous.get(k)!r}, now {current.get(k)!r}" for k in diff)
    return f"{spec.cell_dir} was trained with other settings ({details}); use another --out or the same settings"


def _model_defaults_filled(*identities: dict[str, Any]) -> list[dict[str, Any]]:
    """The identities with each ``model_kwargs`` completed by the constructor's defaults, for comparing settings:
    a key left out and the same key at its default train the same model (a recorded cell of the paper's model
    resumes when its entry's changed keys are given back at the default values). Identities without a
    ``model_kwargs`` on either side (SAC) stay as they are."""
    hyperparams = [identity.get("hyperparams") for identity in identities]
    if not all(isinstance(h, dict) for h in hyperparams) or not any("model_kwargs" in h for h in hyperparams):
        return list(identities)
    defaults = json.loads(json.dumps(to_jsonable(MODEL_KWARGS_DEFAULTS)))
    return [
        {**identity, "hyperparams": {**h, "model_kwargs": {**defaults, **(h.get("model_kwargs") or {})}}}
        for identity, h in zip(identities, hyperparams, strict=True)
    ]


def check_execution_settings(spec: CellSpec) -> dict[str, Any]:
    """The run's :data:`EXECUTION_SETTINGS`, checked: a value that cannot hold here raises ``ValueError`` naming it.

    Checked before a checkpoint is loaded: inside the load, a refusal would read as a damaged checkpoint."""
    settings = spec.execution_settings()
    validate_matmul_backend(settings["matmul_backend"], spec.device)
    return settings


def check_identity(spec: CellSpec) -> None:
    """Refuse a rerun whose settings differ; write ``config.json`` on the first run."""
    conflict = identity_conflict(spec)
    if conflict:
        raise ValueError(conflict)
    path = spec.cell_dir / "config.json"
    if not path.is_file():
        write_json(path, json.loads(json.dumps(to_jsonable(spec.identity()))))


def build_model(config: AlgoConfig, env: Any, seed: int, device: str) -> Any:
    """A new model of ``config`` on ``env`` (the algorithm's constructor validates the hyperparameters).

    :raises ValueError: for a CUDA device where CUDA is not available (SB3 would fall back to the CPU silently).
    """
    if str(device).startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"device={device!r}: CUDA is not available on {platform.node()}")
    kwargs = config.model_kwargs()
    return config.algorithm_class(kwargs.pop("policy"), env, seed=seed, device=device, verbose=0, **kwargs)


def run_cell(spec: CellSpec, verbose: int = 1) -> dict[str, Any]:
    """Train (or continue) one cell up to ``spec.total_timesteps``, then sweep and record.

    A finished cell with at least ``total_timesteps`` steps is skipped; an unfinished one, or a
    finished one given a larger budget, continues from its latest checkpoint (``load``,
    ``load_replay_buffer``, ``learn(remaining, reset_num_timesteps=False)``). A resumed run is not
    bit-identical to an uninterrupted one (the env restarts its episode, the RNGs are reseeded and a
    model-based method refits its model at its first update), but no transition or update is lost.

    A stop request (SIGINT / SIGTERM in this process, or the experiment's stop file) checkpoints at
    the end of the current step and returns ``status="interrupted"``; a second signal stops at once
    (the cell then resumes from its previous checkpoint).

    :param spec: the cell.
    :param verbose: 1 prints a line when the cell starts and ends.
    :return: the cell's ``result.json`` content, with ``cell`` (its name); ``status``: ``"finished"``,
        ``"skipped"``, ``"interrupted"``, ``"failed"``, ``"not started"`` (a stop was requested before it
        began) or ``"busy"`` (another process runs it; nothing was written).
    """
    limit_threads()
    stop_file = Path(spec.out_dir) / STOP_FILE
    reason = stop_requested(stop_file)
    if reason:
        return {"cell": spec.name, "status": "not started", "reason": reason}
    spec.cell_dir.mkdir(parents=True, exist_ok=True)
    try:
        lock = FolderLock(spec.cell_dir / ".lock", f"cell {spec.cell_dir}", spec.command).acquire()
    except FolderBusy as exc:
        if verbose:
            print(f"[{spec.name}] not started: {exc}", flush=True)
        return {"cell": spec.name, "status": "busy", "error": str(exc)}
    result_path = spec.cell_dir / "result.json"

    def first_signal(name: str) -> None:
        print(
            f"[{spec.name}] {name}: checkpointing at the end of the current step, then stopping (again: stop at once)", flush=True
        )

    try:
        with handle_stop_signals(first_signal):
            try:
                check_identity(spec)
                result = read_cell_record(result_path) or {}
                if result.get("status") == "finished" and int(result["num_timesteps"]) >= spec.total_timesteps:
                    if verbose:
                        print(
                            f"[{spec.name}] finished with {result['num_timesteps']} >= {spec.total_timesteps} steps: skipped",
                            flush=True,
                        )
                    return {**result, "cell": spec.name, "status": "skipped"}
                return {**_train_and_record(spec, result, verbose), "cell": spec.name}
            except UnreadableRecord as exc:  # (the runner refuses it up front: here only if it changed since)
                if verbose:
                    print(f"[{spec.name}] FAILED: {exc}", flush=True)
                return {"cell": spec.name, "status": "failed", "error": str(exc)}
            except KeyboardInterrupt as exc:  # a second signal: stop now, keep the last checkpoint
                result = read_json(result_path) or {}
                latest = CheckpointStore(spec.cell_dir / "checkpoint").latest()
                at = latest.num_timesteps if latest else 0
                result.update(status="interrupted", interrupted_by=str(exc), num_timesteps=at, resumes_from=at)
                write_json(result_path, result)
                if verbose:
                    print(f"[{spec.name}] stopped at once; it resumes from its checkpoint at step {at}", flush=True)
                return {**result, "cell": spec.name}
            except Exception as exc:  # record and go on with the other cells; the rerun resumes from the checkpoint
                result = read_json(result_path) or {}
                result.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
                write_json(result_path, result)
                if verbose:
                    print(f"[{spec.name}] FAILED: {type(exc).__name__}: {exc}", flush=True)
                return {**result, "cell": spec.name}
    finally:
        lock.release()


@dataclass
class _Start:
    """Where a session of a cell starts: a new model, or the one of the latest usable checkpoint.

    :param model: the algorithm, on the training env.
    :param checkpoint: the checkpoint it was loaded from (``None``: a new model).
    :param curve_rows: the learning curve so far.
    :param wall_time_before: the cell's wall time before this session (seconds).
    :param notes: what was said about checkpoints that failed to load.
    :param steps: the model's env steps at the start.
    """

    model: Any
    checkpoint: Checkpoint | None
    curve_rows: list[dict[str, Any]]
    wall_time_before: float
    notes: list[str]
    steps: int


def _start_model(spec: CellSpec, store: CheckpointStore, env: Any) -> _Start:
    """A new model, or the latest usable checkpoint's (the damaged ones before it are named in a warning)."""
    if store.latest() is None:
        model = build_model(spec.config, env, spec.seed, spec.device)
        return _Start(model, None, [], 0.0, [], int(model.num_timesteps))
    cls = spec.config.algorithm_class
    # A method without the parameter (SAC) gets it from a callback around train() (execution_callbacks), not here.
    settings = {k: v for k, v in check_execution_settings(spec).items() if k in constructor_parameters(cls)}
    model, resumed, curve_rows, notes = store.load(cls, env, spec.device, settings)
    for note in notes:
        warnings.warn(f"[{spec.name}] {note}", stacklevel=3)
        print(f"[{spec.name}] WARNING: {note}", flush=True)
    # a fresh stream for the continued part (the saved RNG states are not restored by load)
    model.set_random_seed(spec.seed + int(model.num_timesteps))
    return _Start(model, resumed, curve_rows, resumed.wall_time_s, notes, int(model.num_timesteps))


def _callbacks(
    spec: CellSpec, store: CheckpointStore, start: _Start, eval_env: Any
) -> tuple[FractionalSuccessCallback, CellCheckpointCallback]:
    """The learning-curve evaluations and the checkpoints of a session."""
    curve = FractionalSuccessCallback(
        eval_env,
        spec.eval_freq,
        spec.eval_episodes,
        protocol=spec.protocol,
        seed=EVAL_SEED,
        csv_path=spec.cell_dir / "learning_curve.csv",
        curve=start.curve_rows,
    )
    checkpoint = CellCheckpointCallback(
        store,
        curve,
        start.wall_time_before,
        save_freq=spec.checkpoint_freq,
        save_interval_s=spec.checkpoint_interval_s,
        previous=start.checkpoint,
        stop_file=Path(spec.out_dir) / STOP_FILE,
    )
    return curve, checkpoint


@dataclass
class _SessionRecord:
    """A session of a cell as ``result.json`` records it: its start, and how it ended.

    :param spec: the cell.
    :param result: the cell's ``result.json``, updated and written at the start and at the end.
    :param entry: this session's entry in ``result["sessions"]``.
    :param start: where the session started.
    :param checkpoint: the session's checkpoints (the cell's wall time, the last checkpoint).
    :param verbose: 1 prints a line at the start and at the end.
    """

    spec: CellSpec
    result: dict[str, Any]
    entry: dict[str, Any]
    start: _Start
    checkpoint: CellCheckpointCallback
    verbose: int

    @classmethod
    def begin(
        cls, spec: CellSpec, result: dict[str, Any], start: _Start, checkpoint: CellCheckpointCallback, verbose: int
    ) -> _SessionRecord:
        """Record a new session in ``result.json`` (status ``running``)."""
        machine = machine_description()
        entry = {
            "command": spec.command,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "from_timesteps": start.steps,
            "pid": os.getpid(),
            "host": platform.node(),
            # Exact float results hold on one CPU model and kernel level only: a cell resumed on another machine
            # says so here.
            **{key: machine[key] for key in ("cpu_model", "cpu_capability")},
            # The code that ran this stretch (None outside a git checkout): a resumed cell may span commits.
            "commit": source_commit(),
            "resumed": start.checkpoint is not None,
            # The cell's wall time at this session's start (its checkpoint's): times a session that dies without an
            # end record, by the next session's (the report's milestones).
            "cell_wall_time_s_at_start": start.wall_time_before,
            # How this stretch did its arithmetic (the EXECUTION_SETTINGS the model has): a cell may change them.
            "execution": execution_record(spec, start.model),
        }
        if start.checkpoint is not None:
            entry["checkpoint"] = start.checkpoint.directory.name
        if start.notes:
            entry["checkpoint_fallbacks"] = start.notes
        sessions = [*result.get("sessions", []), entry]
        result.update(status="running", total_timesteps=spec.total_timesteps, num_timesteps=start.steps, sessions=sessions)
        for key in ("error", "traceback", "interrupted_by", "resumes_from"):
            result.pop(key, None)
        write_json(spec.cell_dir / "result.json", result)
        if verbose:
            where = "resuming at" if start.checkpoint else "starting at"
            print(f"[{spec.name}] {where} {start.steps} -> {spec.total_timesteps} steps", flush=True)
        return cls(spec, result, entry, start, checkpoint, verbose)

    def _end(self, to_timesteps: int) -> None:
        wall_time_s = self.checkpoint.wall_time_s - self.start.wall_time_before
        self.entry.update(ended=time.strftime("%Y-%m-%dT%H:%M:%S"), to_timesteps=to_timesteps, wall_time_s=wall_time_s)

    def interrupted(self, stop: CellInterrupted) -> dict[str, Any]:
        """Record a session stopped on request: the cell resumes from its last checkpoint."""
        at = self.checkpoint.last_saved
        self._end(at)
        self.result.update(
            status="interrupted",
            interrupted_by=stop.reason,
            num_timesteps=at,
            resumes_from=at,
            wall_time_s=self.checkpoint.wall_time_s,
        )
        write_json(self.spec.cell_dir / "result.json", self.result)
        if self.verbose:
            print(f"[{self.spec.name}] interrupted ({stop.reason}): checkpoint at step {at}", flush=True)
        return self.result

    def finished(self, evaluation: dict[str, Any]) -> dict[str, Any]:
        """Record a finished cell: its final evaluation, versions, machine, command, hyperparameters and final model."""
        spec, n_steps = self.spec, int(self.start.model.num_timesteps)
        self._end(n_steps)
        self.result.update(
            status="finished",
            num_timesteps=n_steps,
            wall_time_s=self.checkpoint.wall_time_s,
            **evaluation,
            versions=software_versions(),
            machine=machine_description(),
            command=spec.command,
            hyperparams=spec.config.entry,
            overrides=spec.config.overrides,
            model=str((self.checkpoint.latest.directory / "model.zip").relative_to(spec.cell_dir)),
        )
        write_json(spec.cell_dir / "result.json", self.result)
        if self.verbose:
            print(f"[{spec.name}] finished at {n_steps} steps in {self.result['wall_time_s']:.0f} s", flush=True)
        return self.result


def execution_callbacks(spec: CellSpec, model: Any) -> list[MatmulBackendCallback]:
    """The callbacks that give a method without the parameter (SB3's SAC) the run's ``matmul_backend``."""
    backend = spec.execution_settings()["matmul_backend"]
    if hasattr(model, "matmul_backend") or backend == "default":
        return []
    return [MatmulBackendCallback(backend)]


def execution_record(spec: CellSpec, model: Any) -> dict[str, Any]:
    """How a session does its arithmetic: each of :data:`EXECUTION_SETTINGS`, the model's where it has the
    parameter, else the run's."""
    given = spec.execution_settings()
    return {k: getattr(model, k) if hasattr(model, k) else given[k] for k in EXECUTION_SETTINGS}


def _train(
    model: Any,
    curve: FractionalSuccessCallback,
    checkpoint: CellCheckpointCallback,
    remaining: int,
    resumed: bool,
    extra: Sequence[MatmulBackendCallback] = (),
) -> None:
    """Train ``remaining`` env steps; then the curve reaches the end and the final model is checkpointed.

    :param extra: :func:`execution_callbacks`, restored whatever happens (a ``learn()`` that raises ends no training).
    :raises CellInterrupted: on a stop request (the checkpoint is written).
    """
    if remaining > 0:
        try:
            model.learn(remaining, callback=[curve, checkpoint, *extra], reset_num_timesteps=not resumed, progress_bar=False)
        finally:
            for callback in extra:
                callback.restore()
    n_steps = int(model.num_timesteps)
    added_point = not curve.curve or int(curve.curve[-1]["timesteps"]) < n_steps
    if added_point:  # the curve reaches the end of training
        curve.init_callback(model)
        curve.evaluate(n_steps)
    if remaining > 0 or added_point:
        checkpoint.save(model)  # the final model: after the last update, with the whole curve
    reason = stop_requested(checkpoint.stop_file)
    if reason:
        raise CellInterrupted(reason)


def _evaluate(spec: CellSpec, model: Any, eval_env: Any, curve: FractionalSuccessCallback) -> dict[str, Any]:
    """The final evaluation: write the learning curve and the final sweep; return their summaries for ``result.json``."""
    n_steps = int(model.num_timesteps)
    write_csv(spec.cell_dir / "learning_curve.csv", curve.curve_frame())
    sweep = sweep_fractional_success(model, eval_env, n_episodes=spec.sweep_episodes, seed=EVAL_SEED)
    write_csv(spec.cell_dir / "sweep.csv", sweep)
    frame = curve.curve_frame()
    return {
        "sweep_summary": summarize_sweep(sweep, eval_env, spec.protocol),
        "auc_ratio": {c: auc_ratio(frame["timesteps"], frame[c], n_steps) for c in curve.columns},
    }


def _train_and_record(spec: CellSpec, result: dict[str, Any], verbose: int) -> dict[str, Any]:
    """One session of a cell: start (new or resumed), record it, train to the budget, evaluate, record the end.

    :param spec: the cell.
    :param result: the cell's ``result.json`` so far (``{}`` for a new cell); updated and written.
    :param verbose: 1 prints a line when the session starts and ends.
    :return: the updated result.
    """
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    config = spec.config
    store = CheckpointStore(spec.cell_dir / "checkpoint")
    env = make_vec_env(spec.env_id, n_envs=config.n_envs, seed=spec.seed, env_kwargs=config.env_kwargs)
    eval_env = gym.make(spec.env_id, **config.env_kwargs)
    try:
        start = _start_model(spec, store, env)
        logs = spec.cell_dir / "logs" / f"session_{len(result.get('sessions', []))}"
        start.model.set_logger(configure(str(logs), ["csv", "log"]))
        curve, checkpoint = _callbacks(spec, store, start, eval_env)
        session = _SessionRecord.begin(spec, result, start, checkpoint, verbose)
        try:
            remaining, resumed = spec.total_timesteps - start.steps, start.checkpoint is not None
            _train(start.model, curve, checkpoint, remaining, resumed, execution_callbacks(spec, start.model))
        except CellInterrupted as stop:
            return session.interrupted(stop)
        return session.finished(_evaluate(spec, start.model, eval_env, curve))
    finally:
        env.close()
        eval_env.close()
