"""``causaldyna-experiment``: the paper's experiments, one command per protocol.

::

    causaldyna-experiment ood --env PuckMass-v0 --algos causaldyna mbpo sac --seeds 0 1 2 --timesteps 30000 --out results/experiments/puck-ood
    causaldyna-experiment unbalanced --env PuckMass-v0 --out results/experiments/puck-unbalanced
    causaldyna-experiment ood --env PushingMass-v0 --seeds 0 1 2 3 4 --out /shared/pushing-ood --backend ray --address auto
    causaldyna-experiment report --out results/experiments/puck-ood
    causaldyna-experiment model-error --out results/experiments/puck-ood --episodes 3
    causaldyna-experiment compare --arm float32=DIR_A --arm bfloat16=DIR_B --out comparison.md
    causaldyna-experiment export --out /work/runs/pushing-unbalanced --to results/experiments/pushing-unbalanced-150k

Env ids: the protocol picks the setting. With ``unbalanced``, a base id (``PuckMass-v0``) becomes
its ``...Unbalanced-v0`` variant; an id that already names a setting is taken as given and must
match the protocol (the env's preset is checked), so ``ood --env PuckMassUnbalanced-v0`` is refused.

Every cell (method x seed) gets the same budget, evaluation and checkpoint settings; hyperparameters
come from ``sb3_causaldyna/hyperparams/<algo>.yml`` (see :mod:`sb3_causaldyna.hyperparams.schema`),
with ``--hyperparams key=value`` (or rl-zoo3's ``-params key:value``) applied to every method that has
the key. Everything is checked before anything is written: the arguments, the env, every method's
hyperparameters (each model is built once), the folder and every existing cell. Cells run in parallel
processes, one torch thread each (``--backend local``, the default) or as Ray tasks
(``--backend ray``). Rerunning the same command skips finished cells and resumes the others from
their last checkpoint; a larger ``--timesteps`` extends finished cells. One runner at a time holds
an experiment folder (a lock); Ctrl-C or SIGTERM checkpoints every running cell and stops.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from sb3_causaldyna._startup import started
from sb3_causaldyna.evaluation.experimental_protocols import infer_protocol, training_support, varied_property
from sb3_causaldyna.experiments.analysis import MODEL_ERROR_FILE, MODEL_ERROR_SEED, compare_arms, model_error_by_property
from sb3_causaldyna.experiments.cell import (
    THREAD_ENV_VARS,
    CellSpec,
    build_model,
    check_execution_settings,
    execution_overrides,
    identity_conflict,
    limit_threads,
    run_cell,
)
from sb3_causaldyna.experiments.config import AlgoConfig, load_config, split_overrides
from sb3_causaldyna.experiments.control import (
    STOP_FILE,
    FolderBusy,
    FolderLock,
    RunnerError,
    clear_stop_file,
    handle_stop_signals,
    ignore_sigint_and_die_with_parent,
    reinstall_stop_signals,
    request_stop_file,
    reset_stop_request,
    stop_requested,
    stop_signal,
    worker_task,
)
from sb3_causaldyna.experiments.export import export_experiment
from sb3_causaldyna.experiments.records import (
    available_cores,
    command_line,
    read_cell_record,
    read_experiment_record,
    read_json,
    source_commit,
    write_json,
)
from sb3_causaldyna.experiments.report import build_report
from sb3_causaldyna.experiments.settings import (
    BACKENDS,
    DEFAULT_ALGOS,
    DEFAULT_CHECKPOINT_MINUTES,
    DEFAULT_EPISODES,
    DEFAULT_EVALUATIONS,
    DEFAULT_SEEDS,
    ExperimentSettings,
)
from sb3_causaldyna.hyperparams.schema import ALGORITHMS, parse_overrides

PROG = "causaldyna-experiment"
#: Files of the runner's own in a folder that is not an experiment folder yet (a run stopped before writing experiment.json).
_RUNNER_FILES = frozenset({".lock", STOP_FILE})


def _check_env(env_id: str, protocol: str, env_kwargs: dict[str, Any]) -> tuple[float, float]:
    """Make the env once: check that its setting matches the protocol; return the training support of its varied property."""
    import gymnasium as gym

    env = gym.make(env_id, **env_kwargs)
    try:
        found = infer_protocol(env)
        if found != protocol:
            raise ValueError(f"--env {env_id} is a {found!r} setting (from its preset / training distribution), not {protocol!r}")
        return training_support(env, varied_property(env))
    finally:
        env.close()


def _check_construction(config: AlgoConfig) -> None:
    """Build the model once on the env, so that a bad hyperparameter value fails now, not inside every cell."""
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(config.env_id, n_envs=config.n_envs, seed=0, env_kwargs=config.env_kwargs)
    try:
        build_model(config, env, seed=0, device="cpu")
    except (ValueError, TypeError, KeyError, AssertionError) as exc:
        overrides = f" with --hyperparams {config.overrides}" if config.overrides else ""
        raise ValueError(f"{config.algo} on {config.env_id}{overrides}: {type(exc).__name__}: {exc}") from exc
    finally:
        env.close()


@contextlib.contextmanager
def _child_thread_env() -> Iterator[None]:
    """Thread limits in the environment the worker processes inherit (they must hold before torch is imported there)."""
    saved = {var: os.environ.get(var) for var in THREAD_ENV_VARS}
    os.environ.update({var: "1" for var in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def _init_worker() -> None:
    """Initializer of the local worker processes."""
    limit_threads()
    ignore_sigint_and_die_with_parent()


def _worker_cell(spec: CellSpec, verbose: int) -> dict[str, Any]:
    """:func:`run_cell` in a local worker process, which exits after it if the runner died meanwhile."""
    with worker_task():
        return run_cell(spec, verbose)


def _run_local(specs: Sequence[CellSpec], n_jobs: int, verbose: int) -> list[dict[str, Any]]:
    """Run cells, ``n_jobs`` at a time in separate processes (in this process when ``n_jobs == 1``)."""
    if n_jobs <= 1 or len(specs) <= 1:
        return [run_cell(spec, verbose) for spec in specs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # spawn, not fork: a forked child would inherit the parent's torch thread pools
    pool = ProcessPoolExecutor(min(n_jobs, len(specs)), mp_context=mp.get_context("spawn"), initializer=_init_worker)
    results: list[dict[str, Any]] = []
    try:
        with _child_thread_env():
            futures = [(spec, pool.submit(_worker_cell, spec, verbose)) for spec in specs]
        for spec, future in futures:
            try:
                results.append(future.result())
            except BrokenProcessPool as exc:  # a worker died (killed, out of memory): its checkpoint stays for the rerun
                results.append({"cell": spec.name, "status": "failed", "error": f"{spec.name}: worker process died: {exc}"})
    except KeyboardInterrupt:  # a second signal: stop the workers at once (their checkpoints stay)
        for process in list(getattr(pool, "_processes", {}).values()):  # the executor has no public handle on them
            with contextlib.suppress(OSError):
                process.kill()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return results


def _ray_cell(spec: CellSpec, verbose: int) -> dict[str, Any]:
    """A cell as a Ray task: a Ray worker process runs cells of several runs, so an old stop request is forgotten."""
    import platform

    reset_stop_request()
    if not (Path(spec.out_dir) / "experiment.json").is_file():
        return {
            "cell": spec.name,
            "status": "failed",
            "error": f"{spec.name}: the experiment folder {spec.out_dir} is not visible on {platform.node()}: "
            "put --out on storage that every node mounts at the same path",
        }
    return run_cell(spec, verbose)


@dataclass(frozen=True)
class RayOptions:
    """How cells run on Ray.

    :param address: the cluster (``"auto"``, ``"ray://host:10001"``, ...); ``None`` starts a local instance (``ray.init()``).
    :param cpus_per_cell: CPUs reserved per cell.
    :param gpus_per_cell: GPUs (a fraction is allowed) reserved per cell.
    :param max_retries: how often Ray reruns a cell whose worker died (node lost, killed); each rerun resumes from the checkpoint.
    :param num_cpus: CPUs of a local instance (``None``: all).
    """

    address: str | None = None
    cpus_per_cell: float = 1.0
    gpus_per_cell: float = 0.0
    max_retries: int = 3
    num_cpus: int | None = None


def _run_ray(specs: Sequence[CellSpec], options: RayOptions, verbose: int) -> list[dict[str, Any]]:
    """Run every cell as a Ray task (1 CPU and ``gpus_per_cell`` GPUs each), in an instance already initialised or one started here."""
    import ray

    started = not ray.is_initialized()
    if started:
        if options.address is not None:
            ray.init(address=options.address, log_to_driver=bool(verbose))
        else:
            ray.init(num_cpus=options.num_cpus, log_to_driver=bool(verbose))
        reinstall_stop_signals()  # ray.init() replaced the SIGTERM handler with one that ends the runner at once
    task = ray.remote(num_cpus=options.cpus_per_cell, num_gpus=options.gpus_per_cell, max_retries=options.max_retries)(_ray_cell)
    refs = [task.remote(spec, verbose) for spec in specs]
    index = {ref: i for i, ref in enumerate(refs)}
    results: list[dict[str, Any] | None] = [None] * len(specs)
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                spec = specs[index[ref]]
                try:
                    results[index[ref]] = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the task itself failed (worker lost more than max_retries times, ...)
                    error = " ".join(str(exc).split())[:500]
                    results[index[ref]] = {"cell": spec.name, "status": "failed", "error": f"{spec.name}: Ray: {error}"}
    except KeyboardInterrupt:  # a second signal: stop the cells at once (their checkpoints stay)
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
    return [r for r in results if r is not None]


def run_cells(
    specs: Sequence[CellSpec], n_jobs: int, verbose: int = 1, backend: str = "local", ray_options: RayOptions | None = None
) -> list[dict[str, Any]]:
    """Run cells on a backend: ``"local"`` processes (``n_jobs`` at a time) or ``"ray"`` tasks."""
    if backend == "ray":
        return _run_ray(specs, ray_options or RayOptions(num_cpus=n_jobs), verbose)
    return _run_local(specs, n_jobs, verbose)


def _existing_record(out: Path) -> dict[str, Any] | None:
    """The record of an experiment folder; ``None`` for a new or empty folder.

    :raises RunnerError: for a folder that is not an experiment folder (the runner never writes into one).
    """
    record = read_experiment_record(out, "--out")
    if record is not None:
        return record
    foreign = sorted(p.name for p in out.iterdir() if p.name not in _RUNNER_FILES) if out.is_dir() else []
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise RunnerError(
            f"--out {out} is not an experiment folder (no experiment.json; it holds {shown}): the runner writes only into "
            "a new or empty folder or one it wrote itself; give another --out"
        )
    return None


@dataclass
class ExperimentPlan:
    """A validated experiment, ready to run: nothing was written to make it (see :func:`prepare_experiment`).

    :param settings: the settings, resolved: the env id, the folder, the command, the budget and the evaluation settings.
    :param specs: the cells, in the order they are started.
    :param record: ``experiment.json`` as this run will write it.
    """

    settings: ExperimentSettings
    specs: list[CellSpec]
    record: dict[str, Any]

    @property
    def out(self) -> Path:
        """The experiment folder (absolute)."""
        return Path(self.settings.out)

    @property
    def protocol(self) -> str:
        return self.settings.protocol

    @property
    def env_id(self) -> str:
        """The resolved env id."""
        return self.settings.env_id

    @property
    def ray_options(self) -> RayOptions:
        s = self.settings
        return RayOptions(s.address, s.cpus_per_cell, s.gpus_per_cell, s.max_retries, None if s.address else s.n_jobs)

    def check_folder(self) -> None:
        """Refuse a folder that is not an experiment folder, holds another experiment, or holds cells with other settings. Reads only.

        :raises RunnerError: naming what differs.
        """
        record = _existing_record(self.out)
        if record is not None:
            for key in ("protocol", "env_id"):
                if record.get(key, self.record[key]) != self.record[key]:
                    raise RunnerError(
                        f"{self.out} holds a {record[key]!r} experiment ({key}), not {self.record[key]!r}; use another --out"
                    )
        for spec in self.specs:  # a damaged record is named here, before anything is written
            read_cell_record(spec.cell_dir / "result.json")
        conflicts = [c for c in map(identity_conflict, self.specs) if c]
        if conflicts:
            more = f" (and {len(conflicts) - 1} more cells)" if len(conflicts) > 1 else ""
            raise RunnerError(conflicts[0] + more)
        for spec in self.specs:  # (a method without the parameter, SAC, builds without it: checked here)
            try:
                check_execution_settings(spec)
            except ValueError as exc:
                raise RunnerError(f"{spec.name}: {exc}") from None

    def _lock(self) -> FolderLock:
        """Create the folder if needed and take its lock (a folder created here is removed again if the lock fails).

        :raises FolderBusy: if another runner holds the folder.
        :raises RunnerError: if the folder cannot be created or locked.
        """
        created = not self.out.exists()
        lock = FolderLock(self.out / ".lock", f"experiment folder {self.out}", self.settings.command)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        except (FolderBusy, OSError) as exc:
            if created:
                with contextlib.suppress(OSError):
                    self.out.rmdir()
            if isinstance(exc, FolderBusy):
                raise
            raise RunnerError(f"--out {self.out}: cannot create or lock it ({type(exc).__name__}: {exc})") from exc
        return lock

    def run(self) -> list[dict[str, Any]]:
        """Take the folder's lock, write the record, run every cell, write the report; return the cells' results.

        :raises FolderBusy: if another runner holds the folder.
        :raises RunnerError: if the folder changed since :func:`prepare_experiment` in a way that refuses this run.
        """
        settings = self.settings
        lock = self._lock()
        try:
            self.check_folder()  # again, under the lock: the folder may have changed since the plan was made
            record = read_json(self.out / "experiment.json") or {}
            write_json(self.out / "experiment.json", _merge_record(record, self.record))
            reset_stop_request()
            clear_stop_file(self.out)

            def first_signal(name: str) -> None:
                print(
                    f"{PROG}: {name}: every running cell checkpoints at the end of its current step and stops "
                    f"(send {name} again to stop at once, losing the work since each cell's last checkpoint)",
                    file=sys.stderr,
                    flush=True,
                )
                request_stop_file(self.out, name)

            with handle_stop_signals(first_signal):
                n_jobs = int(settings.n_jobs or available_cores())
                results = run_cells(self.specs, n_jobs, settings.verbose, settings.backend, self.ray_options)
                if settings.report:
                    path = build_report(self.out)
                    if settings.verbose:
                        print(f"report: {path}", flush=True)
            return results
        finally:
            clear_stop_file(self.out)
            lock.release()


def _merge_record(previous: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """``experiment.json`` after this run: methods and seeds accumulate, the invocations are appended."""
    merged = {**previous, **current}
    merged["algos"] = list(dict.fromkeys([*previous.get("algos", []), *current["algos"]]))
    merged["seeds"] = sorted(set(previous.get("seeds", [])) | set(current["seeds"]))
    merged["invocations"] = [*previous.get("invocations", []), *current["invocations"]]
    return merged


def _load_configs(settings: ExperimentSettings) -> tuple[dict[str, AlgoConfig], dict[str, dict[str, Any]], int]:
    """Every method's hyperparameters with the overrides applied, all on one budget and one task.

    :return: the configs, the overrides applied to each method, and the budget (``timesteps``, or the YAML's).
    :raises ValueError: for YAML budgets that differ without ``timesteps``, or env_kwargs that differ.
    """
    algos, timesteps = settings.algos, settings.timesteps
    applied = split_overrides(settings.overrides, algos)
    configs = {algo: load_config(algo, settings.env_id, applied[algo], settings.hyperparams_dir) for algo in algos}
    if timesteps is None:
        budgets = {algo: c.n_timesteps for algo, c in configs.items()}
        if None in budgets.values() or len(set(budgets.values())) != 1:
            raise ValueError(f"the YAML budgets (n_timesteps) differ or are missing: {budgets}; give --timesteps")
        timesteps = next(iter(budgets.values()))
    for config in configs.values():  # the records show the budget actually used
        config.entry["n_timesteps"] = int(timesteps)
    env_kwargs = {algo: c.env_kwargs for algo, c in configs.items()}
    if len({repr(sorted(k.items())) for k in env_kwargs.values()}) != 1:
        raise ValueError(f"env_kwargs differ between methods ({env_kwargs}): the methods would not solve the same task")
    return configs, applied, int(timesteps)


def _with_evaluation_defaults(settings: ExperimentSettings, timesteps: int) -> ExperimentSettings:
    """The settings with the budget and the evaluation settings filled in.

    An experiment keeps the evaluation settings it started with (its cells' config.json hold them);
    a new one gets :data:`DEFAULT_EVALUATIONS` curve points over its budget and :data:`DEFAULT_EPISODES` episodes.
    """
    existing = _existing_record(Path(settings.out)) or {}
    eval_freq, eval_episodes, sweep_episodes = settings.eval_freq, settings.eval_episodes, settings.sweep_episodes
    if eval_freq is None:
        eval_freq = int(existing.get("eval_freq") or max(1, timesteps // DEFAULT_EVALUATIONS))
    eval_episodes = int(existing.get("eval_episodes") or DEFAULT_EPISODES) if eval_episodes is None else eval_episodes
    sweep_episodes = int(existing.get("sweep_episodes") or DEFAULT_EPISODES) if sweep_episodes is None else sweep_episodes
    return dataclasses.replace(
        settings, timesteps=timesteps, eval_freq=eval_freq, eval_episodes=eval_episodes, sweep_episodes=sweep_episodes
    )


def _cell_specs(settings: ExperimentSettings, configs: dict[str, AlgoConfig]) -> list[CellSpec]:
    """One cell per (seed, method), in the order they are started: seed by seed, every method of a seed."""
    minutes = settings.checkpoint_minutes
    return [
        CellSpec(
            out_dir=str(settings.out),
            protocol=settings.protocol,
            env_id=settings.env_id,
            config=configs[algo],
            seed=int(seed),
            total_timesteps=int(settings.timesteps),
            eval_freq=int(settings.eval_freq),
            eval_episodes=int(settings.eval_episodes),
            sweep_episodes=int(settings.sweep_episodes),
            checkpoint_freq=None if settings.checkpoint_freq is None else int(settings.checkpoint_freq),
            device=settings.device,
            command=settings.command,
            checkpoint_interval_s=float(minutes) * 60 if minutes else None,
            execution=execution_overrides(settings.overrides),
        )
        for seed in settings.seeds
        for algo in settings.algos
    ]


def _experiment_record(
    settings: ExperimentSettings, applied: dict[str, dict[str, Any]], support: tuple[float, float]
) -> dict[str, Any]:
    """``experiment.json`` as this run writes it (merged with the folder's earlier one by :func:`_merge_record`)."""
    timesteps = int(settings.timesteps)
    return {
        "protocol": settings.protocol,
        "env_id": settings.env_id,
        "algos": list(settings.algos),
        "seeds": sorted(int(s) for s in settings.seeds),
        "timesteps": timesteps,
        "eval_freq": int(settings.eval_freq),
        "eval_episodes": int(settings.eval_episodes),
        "sweep_episodes": int(settings.sweep_episodes),
        "checkpoint_freq": settings.checkpoint_freq,
        "checkpoint_minutes": settings.checkpoint_minutes,
        "overrides": settings.overrides,
        "overrides_applied": applied,
        "training_support": list(support),
        "invocations": [
            {
                "command": settings.command,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "timesteps": timesteps,
                "backend": settings.backend,
                "commit": source_commit(),
            }
        ],
    }


def prepare_experiment(settings: ExperimentSettings) -> ExperimentPlan:
    """Check everything about an experiment and return its plan; writes nothing.

    Checked: every setting, the env (registered, of the protocol's setting), every method's
    hyperparameters (each model is built once on the env, so a bad value fails here, not in its
    cells), the folder (new, empty, or an experiment folder of the same protocol and env) and every
    existing cell (the same settings).

    :param settings: what to run.
    :raises ValueError: for a bad setting or hyperparameter.
    :raises RunnerError: for a folder or cell that refuses this run.
    :raises ImportError: for ``backend="ray"`` without Ray installed.
    """
    settings = settings.resolved()
    configs, applied, timesteps = _load_configs(settings)
    support = _check_env(settings.env_id, settings.protocol, next(iter(configs.values())).env_kwargs)
    for config in configs.values():
        _check_construction(config)
    settings = _with_evaluation_defaults(settings, timesteps)
    plan = ExperimentPlan(settings, _cell_specs(settings, configs), _experiment_record(settings, applied, support))
    plan.check_folder()
    return plan


def run_experiment(settings: ExperimentSettings) -> list[dict[str, Any]]:
    """Train and evaluate every (method, seed) cell of one protocol, then write the report.

    Everything is checked first (:func:`prepare_experiment`); a refused run writes nothing.

    :param settings: what to run (see :class:`~sb3_causaldyna.experiments.settings.ExperimentSettings`).
    :return: the result of every cell (``status``: finished, skipped, interrupted, failed, not started, busy).
    """
    return prepare_experiment(settings).run()


class UsageError(Exception):
    """A command-line error found by argparse (reported in one line)."""


class _ArgumentParser(argparse.ArgumentParser):
    """argparse, with errors raised (``main`` prints them in one line) instead of usage + exit."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)")


def _int(text: str) -> int:
    """An integer, also written as ``3e4`` or ``1_000`` (as YAML budgets are)."""
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid integer: {text!r}") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
    return int(value)


def _add_cell_arguments(p: argparse.ArgumentParser) -> None:
    """What runs: the env, the methods, the seeds, the budget, the folder, the hyperparameters, and how many cells at once."""
    p.add_argument(
        "--env",
        required=True,
        help="env id; a base id gets the protocol's variant (PuckMass-v0 -> PuckMassUnbalanced-v0 for unbalanced)",
    )
    p.add_argument("--algos", "--algo", nargs="+", default=list(DEFAULT_ALGOS), choices=sorted(ALGORITHMS))
    p.add_argument("--seeds", "--seed", nargs="+", type=_int, default=list(DEFAULT_SEEDS))
    p.add_argument(
        "--timesteps",
        "-n",
        "--n-timesteps",
        type=_int,
        default=None,
        help="budget of every cell (default: the YAML's n_timesteps)",
    )
    p.add_argument("--out", "-f", "--log-folder", required=True, help="experiment folder (rerun with the same one to resume)")
    p.add_argument(
        "--hyperparams",
        "-params",
        nargs="+",
        action="extend",  # given twice, both lists count (a key given twice is refused)
        default=[],
        metavar="KEY=VALUE",
        help="overrides (key=value or key:value), applied to every method that has the key; matmul_backend=onednn "
        "applies to every method (SAC's train() through MatmulBackendCallback) and may change on a resume",
    )
    p.add_argument("--hyperparams-dir", default=None, help="folder of <algo>.yml (default: the package's)")
    p.add_argument("--n-jobs", type=_int, default=None, help="parallel processes (default: the cores available)")


def _add_evaluation_arguments(p: argparse.ArgumentParser) -> None:
    """How the cells are evaluated and checkpointed."""
    p.add_argument(
        "--eval-freq",
        type=_int,
        default=None,
        help=f"env steps between learning-curve points (default: the experiment's, or --timesteps / {DEFAULT_EVALUATIONS}); "
        "the curve also gets a point at the end",
    )
    p.add_argument(
        "--eval-episodes",
        type=_int,
        default=None,
        help=f"episodes per value / draws per group at each point (default: the experiment's, or {DEFAULT_EPISODES})",
    )
    p.add_argument(
        "--sweep-episodes",
        type=_int,
        default=None,
        help=f"episodes per value of the final sweep (default: the experiment's, or {DEFAULT_EPISODES})",
    )
    p.add_argument("--checkpoint-freq", type=_int, default=None, help="env steps between checkpoints (default: none by steps)")
    p.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=DEFAULT_CHECKPOINT_MINUTES,
        help=f"wall-time minutes between checkpoints (default: {DEFAULT_CHECKPOINT_MINUTES:g}; 0: none by time)",
    )


def _add_backend_arguments(p: argparse.ArgumentParser) -> None:
    """Where the cells run (device, local processes or Ray), and what is printed and written at the end."""
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", choices=BACKENDS, default="local", help="local processes (default) or one Ray task per cell")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--cpus-per-cell", type=float, default=1.0, help="CPUs Ray reserves per cell (default 1)")
    p.add_argument("--gpus-per-cell", type=float, default=0.0, help="GPUs Ray reserves per cell, e.g. 0.25 (needs --device cuda)")
    p.add_argument(
        "--max-retries",
        type=_int,
        default=3,
        help="Ray reruns of a cell whose worker died, each from its checkpoint (default 3)",
    )
    p.add_argument("--no-report", action="store_true", help="skip the report at the end")
    p.add_argument("-q", "--quiet", action="store_true")


def _add_folder_commands(sub: Any) -> None:
    """The commands on an experiment folder: ``report``, ``model-error``, ``compare`` and ``export``."""
    p = sub.add_parser("report", help="(re)build the report of an experiment folder")
    p.add_argument("--out", "-f", "--log-folder", required=True)
    p = sub.add_parser(
        "model-error",
        help="one-step error of the cells' world models on real transitions, per property value "
        "(writes <out>/model_error_by_property.csv and .md; needs the cells' checkpoints)",
    )
    p.add_argument("--out", "-f", "--log-folder", required=True, help="experiment folder")
    p.add_argument("--episodes", type=_int, default=3, help="real episodes per property value and cell (default 3)")
    p.add_argument("--seed", type=_int, default=MODEL_ERROR_SEED, help=f"seed of the first episode (default {MODEL_ERROR_SEED})")
    p = sub.add_parser(
        "compare",
        help="two experiment folders of one method that differ in one setting, seed by seed (paired differences)",
    )
    p.add_argument("--arm", action="append", required=True, metavar="NAME=FOLDER", help="an arm (twice: the reference first)")
    p.add_argument("--out", required=True, help="Markdown file to write (a .json is written beside it)")
    p.add_argument("--title", default="Comparison", help="heading of the table")
    p.add_argument("--method", default=None, help="the method compared, where a folder holds several (e.g. causaldyna)")
    p = sub.add_parser(
        "export",
        help="copy an experiment's records (not its checkpoints; its SB3 logs with --with-logs) into another folder and rebuild the report there",
    )
    p.add_argument("--out", "-f", "--log-folder", required=True, help="experiment folder (finished or running)")
    p.add_argument("--to", required=True, help="new or empty folder, or an earlier export of the same experiment")
    p.add_argument("--no-report", action="store_true", help="copy only")
    p.add_argument(
        "--with-logs", action="store_true", help="also copy each cell's SB3 progress.csv (losses, model fits, training return)"
    )


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``causaldyna-experiment``.

    rl-zoo3's forms are accepted beside the runner's: ``-n`` / ``--n-timesteps`` for ``--timesteps``,
    ``--seed`` for ``--seeds``, ``--algo`` for ``--algos``, ``-f`` / ``--log-folder`` for ``--out`` and
    ``-params key:value`` for ``--hyperparams key=value``.
    """
    parser = _ArgumentParser(
        prog=PROG, description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="protocol", required=True)
    for protocol, help_text in (
        ("ood", "out-of-distribution property (paper 5.2)"),
        ("unbalanced", "unbalanced training distribution (paper 5.3)"),
    ):
        p = sub.add_parser(protocol, help=help_text)
        _add_cell_arguments(p)
        _add_evaluation_arguments(p)
        _add_backend_arguments(p)
    _add_folder_commands(sub)
    return parser


def settings_from_args(args: argparse.Namespace, command: str) -> ExperimentSettings:
    """The settings of an ``ood`` or ``unbalanced`` command line (parsed by :func:`build_parser`).

    :param args: the parsed arguments.
    :param command: the command line, recorded with every cell.
    :raises ValueError: for a malformed ``--hyperparams`` item.
    """
    return ExperimentSettings(
        args.protocol,
        args.env,
        args.out,
        algos=args.algos,
        seeds=args.seeds,
        timesteps=args.timesteps,
        hyperparams=parse_overrides(args.hyperparams),
        n_jobs=args.n_jobs,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        sweep_episodes=args.sweep_episodes,
        checkpoint_freq=args.checkpoint_freq,
        checkpoint_minutes=args.checkpoint_minutes,
        device=args.device,
        hyperparams_dir=args.hyperparams_dir,
        command=command,
        report=not args.no_report,
        verbose=0 if args.quiet else 1,
        backend=args.backend,
        address=args.address,
        cpus_per_cell=args.cpus_per_cell,
        gpus_per_cell=args.gpus_per_cell,
        max_retries=args.max_retries,
    )


def _fail(message: str, exc: BaseException | None = None, prog: str = PROG) -> int:
    """Print a one-line error (``CAUSALDYNA_TRACEBACK=1``: the traceback instead) and return exit status 2."""
    if exc is not None:
        from sb3_causaldyna.zoo.cli import TRACEBACK_ENV_VAR  # the train CLI's switch, one name for both

        if os.environ.get(TRACEBACK_ENV_VAR) == "1":
            raise exc
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    return 2


def _analysis(args: argparse.Namespace) -> int:
    """``export``, ``model-error`` and ``compare``: print what they wrote (:mod:`~sb3_causaldyna.experiments.export`, :mod:`~sb3_causaldyna.experiments.analysis`)."""
    if args.protocol == "export":
        summary = export_experiment(args.out, args.to, report=not args.no_report, with_logs=args.with_logs)
        print(f"copied {summary.files} files of {summary.cells} cells from {args.out} to {args.to}")
        if summary.report is not None:
            print(f"report: {summary.report}")
        return 0
    if args.protocol == "model-error":
        model_error_by_property(args.out, episodes=args.episodes, seed=args.seed)
        print(Path(args.out, f"{MODEL_ERROR_FILE}.md").read_text(), end="")
        return 0
    arms = {}
    for item in args.arm:
        name, sep, folder = item.partition("=")
        if not (sep and name and folder):
            raise UsageError(f"--arm {item!r}: expected NAME=FOLDER (see {PROG} compare --help)")
        if name in arms:
            raise UsageError(f"--arm {item!r}: the name {name!r} is given twice")
        arms[name] = folder
    compare_arms(arms, args.out, args.title, method=args.method)
    print(Path(args.out).read_text(), end="")
    return 0


def _summary(results: Sequence[dict[str, Any]], command: str) -> int:
    """Print what did not finish, and how to resume; return the exit status."""
    failed = [r for r in results if r.get("status") in ("failed", "busy")]
    for r in failed:
        print(f"{PROG}: {r.get('cell', '?')}: {r['status']}: {r.get('error')}", file=sys.stderr)
    stopped = [r for r in results if r.get("status") in ("interrupted", "not started")]
    reason = stop_requested()
    if stopped or reason:
        parts = [
            f"{r.get('cell')} checkpointed at step {r.get('resumes_from', r.get('num_timesteps'))}"
            if r.get("status") == "interrupted"
            else f"{r.get('cell')} not started"
            for r in stopped
        ]
        print(f"{PROG}: interrupted ({reason or 'stop file'}): {', '.join(parts) or 'no cell was running'}.", file=sys.stderr)
        print(f"{PROG}: rerun the same command to resume:\n    {command}", file=sys.stderr, flush=True)
        signum = stop_signal()
        return 128 + signum if signum else 1
    return 1 if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``causaldyna-experiment``.

    :return: the exit status: 0 when every cell finished (or was finished already), 1 if a cell failed,
        2 for an error in the command, its values or the folder (one line, nothing written), and
        128 + the signal's number (130 for Ctrl-C) after a stop request.
    """
    started()  # from here on Ctrl-C is handled below
    argv = list(sys.argv[1:] if argv is None else argv)
    command = command_line(argv)
    try:
        args = build_parser().parse_args(argv)
        if args.protocol == "report":
            print(build_report(args.out))
            return 0
        if args.protocol in ("export", "model-error", "compare"):
            return _analysis(args)
        plan = prepare_experiment(settings_from_args(args, command))
    except UsageError as exc:
        return _fail(str(exc))
    except RunnerError as exc:
        return _fail(str(exc), exc)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted before any cell started; nothing was written", file=sys.stderr)
        return 130
    except Exception as exc:
        # imported here: the zoo imports rl-zoo3's experiment manager and Optuna, which a run does not need
        from sb3_causaldyna.zoo.exp_manager import SETUP_ERRORS, one_line_message

        if isinstance(exc, SETUP_ERRORS):
            return _fail(one_line_message(exc), exc)
        raise
    try:
        results = plan.run()
    except RunnerError as exc:
        return _fail(str(exc), exc)
    except KeyboardInterrupt:  # a second signal: stopped at once
        print(
            f"{PROG}: stopped at once; every cell resumes from its last checkpoint when you rerun:\n    {command}",
            file=sys.stderr,
        )
        return 128 + (stop_signal() or 2)
    return _summary(results, command)


if __name__ == "__main__":
    sys.exit(main())
