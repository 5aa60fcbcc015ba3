"""One cell of an experiment (one method, one seed): train with checkpoints, resume, evaluate, record.

A cell lives in ``<out>/<algo>/seed_<seed>/``:

- ``config.json`` -- what identifies the cell (protocol, env, hyperparameters, evaluation settings);
  a rerun with different values is refused rather than mixing two experiments in one curve;
- ``learning_curve.csv`` -- ``timesteps, fsr_<group>..., eval_time_s`` (see :class:`FractionalSuccessCallback`);
- ``sweep.csv`` -- the final FSR sweep, one row per episode;
- ``result.json`` -- status, counters, wall time, summaries, versions, machine and the command of every session;
- ``checkpoint/state.json`` + ``checkpoint/step_<n>/`` -- ``model.zip`` (``model.save``: policy,
  dynamics model, optimisers, counters), ``replay_buffer.pkl`` and ``curve.csv`` at step ``n``;
- ``logs/session_<k>/`` -- SB3's logger output (``progress.csv``, ``log.txt``) of the k-th session.

A checkpoint is written in full under a temporary name and then renamed; ``state.json`` points to
the latest complete one and is replaced last, so a kill at any moment leaves a usable checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from stable_baselines3.common.callbacks import BaseCallback

from sb3_causaldyna.evaluation.callbacks import FractionalSuccessCallback
from sb3_causaldyna.evaluation.fractional_success import sweep_fractional_success
from sb3_causaldyna.evaluation.metrics import auc_ratio, summarize_sweep
from sb3_causaldyna.experiments.config import AlgoConfig
from sb3_causaldyna.experiments.records import (
    machine_description,
    read_json,
    software_versions,
    to_jsonable,
    write_csv,
    write_json,
)

#: Seed of the evaluation episodes, the same for every method and training seed: all cells are
#: evaluated on the same start states, goals and property draws.
EVAL_SEED = 10_000

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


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
    :param checkpoint_freq: env steps between checkpoints.
    :param device: torch device.
    :param command: the command line, recorded with every session.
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
    checkpoint_freq: int
    device: str = "cpu"
    command: str = ""

    @property
    def algo(self) -> str:
        return self.config.algo

    @property
    def cell_dir(self) -> Path:
        return Path(self.out_dir) / self.algo / f"seed_{self.seed}"

    @property
    def name(self) -> str:
        return f"{self.algo}/seed_{self.seed}"

    def identity(self) -> dict[str, Any]:
        """What must not change between the runs that build one cell (the budget may)."""
        hyperparams = {k: v for k, v in self.config.entry.items() if k != "n_timesteps"}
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


class CellCheckpointCallback(BaseCallback):
    """Saves model, replay buffer and curve every ``save_freq`` env steps.

    :param directory: the cell's ``checkpoint/`` folder.
    :param save_freq: env steps between checkpoints.
    :param curve: the learning-curve callback whose rows are saved with the model.
    :param wall_time_before: wall time of the cell's work before this session (seconds).
    """

    def __init__(self, directory: Path, save_freq: int, curve: FractionalSuccessCallback, wall_time_before: float):
        super().__init__()
        if int(save_freq) < 1:
            raise ValueError(f"save_freq={save_freq!r} must be >= 1")
        self.directory = directory
        self.save_freq = int(save_freq)
        self.curve = curve
        self.wall_time_before = wall_time_before
        self.session_start = time.perf_counter()
        self.directory.mkdir(parents=True, exist_ok=True)
        state = read_checkpoint_state(directory)
        self.last_saved = int(state["num_timesteps"]) if state else 0

    @property
    def wall_time_s(self) -> float:
        """Wall time of the cell's work up to now."""
        return self.wall_time_before + time.perf_counter() - self.session_start

    def _on_step(self) -> bool:
        if self.model.num_timesteps >= (self.last_saved // self.save_freq + 1) * self.save_freq:
            self.save(self.model)
        return True

    def save(self, model: Any) -> None:
        """Write a complete checkpoint at ``model.num_timesteps`` and point ``state.json`` to it."""
        step = int(model.num_timesteps)
        state = read_checkpoint_state(self.directory)
        if state and int(state["num_timesteps"]) == step:
            return
        final = self.directory / f"step_{step}"
        tmp = self.directory / f".step_{step}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
        write_csv(tmp / "curve.csv", self.curve.curve_frame())
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        write_json(
            self.directory / "state.json",
            {
                "num_timesteps": step,
                "directory": final.name,
                "n_evaluations": len(self.curve.curve),
                "episodes": int(getattr(model, "_episode_num", 0)),
                "n_updates": int(getattr(model, "_n_updates", 0)),
                "wall_time_s": self.wall_time_s,
                "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
            },
        )
        for old in self.directory.glob("step_*"):
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
        self.last_saved = step


def read_checkpoint_state(directory: Path) -> dict[str, Any] | None:
    """The ``state.json`` of a checkpoint folder, or ``None`` when it has no complete checkpoint."""
    state = read_json(Path(directory) / "state.json")
    if state is None or not (Path(directory) / state["directory"] / "model.zip").is_file():
        return None
    return state


def check_identity(spec: CellSpec) -> None:
    """Write ``config.json`` on the first run; refuse a rerun whose settings differ."""
    path = spec.cell_dir / "config.json"
    previous = read_json(path)
    current = json.loads(json.dumps(to_jsonable(spec.identity())))  # as it reads back from the file
    if previous is None:
        write_json(path, current)
        return
    diff = sorted(k for k in set(previous) | set(current) if previous.get(k) != current.get(k))
    if diff:
        details = "; ".join(f"{k}: was {previous.get(k)!r}, now {current.get(k)!r}" for k in diff)
        raise ValueError(f"{spec.cell_dir} was trained with other settings ({details}); use another --out or the same settings")


def run_cell(spec: CellSpec, verbose: int = 1) -> dict[str, Any]:
    """Train (or continue) one cell up to ``spec.total_timesteps``, then sweep and record.

    A finished cell with at least ``total_timesteps`` steps is skipped; an unfinished one, or a
    finished one given a larger budget, continues from its latest checkpoint (``load``,
    ``load_replay_buffer``, ``learn(remaining, reset_num_timesteps=False)``). A resumed run is not
    bit-identical to an uninterrupted one (the env restarts its episode and the RNGs are reseeded).

    :param spec: the cell.
    :param verbose: 1 prints a line when the cell starts and ends.
    :return: the cell's ``result.json`` content (``status``: ``"finished"``, ``"skipped"`` or ``"failed"``).
    """
    limit_threads()
    spec.cell_dir.mkdir(parents=True, exist_ok=True)
    result_path = spec.cell_dir / "result.json"
    try:
        check_identity(spec)
        result = read_json(result_path) or {}
        if result.get("status") == "finished" and int(result["num_timesteps"]) >= spec.total_timesteps:
            if verbose:
                print(
                    f"[{spec.name}] finished with {result['num_timesteps']} >= {spec.total_timesteps} steps: skipped", flush=True
                )
            return {**result, "status": "skipped"}
        return _train_and_record(spec, result, verbose)
    except Exception as exc:  # record and go on with the other cells; the rerun resumes from the checkpoint
        result = read_json(result_path) or {}
        result.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
        write_json(result_path, result)
        if verbose:
            print(f"[{spec.name}] FAILED: {type(exc).__name__}: {exc}", flush=True)
        return result


def _train_and_record(spec: CellSpec, result: dict[str, Any], verbose: int) -> dict[str, Any]:
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    config = spec.config
    cls = config.algorithm_class
    checkpoint_dir = spec.cell_dir / "checkpoint"
    state = read_checkpoint_state(checkpoint_dir)
    sessions = list(result.get("sessions", []))
    env = make_vec_env(spec.env_id, n_envs=config.n_envs, seed=spec.seed, env_kwargs=config.env_kwargs)
    eval_env = gym.make(spec.env_id, **config.env_kwargs)

    if state is None:
        model = cls(config.policy, env, seed=spec.seed, device=spec.device, verbose=0, **config.model_kwargs())
        curve_rows: list[dict[str, Any]] = []
        wall_before = 0.0
    else:
        folder = checkpoint_dir / state["directory"]
        model = cls.load(folder / "model.zip", env=env, device=spec.device)
        model.load_replay_buffer(folder / "replay_buffer.pkl")
        if int(model.num_timesteps) != int(state["num_timesteps"]):
            raise RuntimeError(f"{folder}: the model has {model.num_timesteps} steps, state.json says {state['num_timesteps']}")
        # a fresh stream for the continued part (the saved RNG states are not restored by load)
        model.set_random_seed(spec.seed + int(model.num_timesteps))
        curve_rows = pd.read_csv(folder / "curve.csv").to_dict("records")
        wall_before = float(state["wall_time_s"])

    start_steps = int(model.num_timesteps)
    model.set_logger(configure(str(spec.cell_dir / "logs" / f"session_{len(sessions)}"), ["csv", "log"]))
    curve = FractionalSuccessCallback(
        eval_env,
        spec.eval_freq,
        spec.eval_episodes,
        protocol=spec.protocol,
        seed=EVAL_SEED,
        csv_path=spec.cell_dir / "learning_curve.csv",
        curve=curve_rows,
    )
    checkpoint = CellCheckpointCallback(checkpoint_dir, spec.checkpoint_freq, curve, wall_before)
    session = {
        "command": spec.command,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "from_timesteps": start_steps,
        "pid": os.getpid(),
        "resumed": state is not None,
    }
    result.update(
        status="running", total_timesteps=spec.total_timesteps, num_timesteps=start_steps, sessions=[*sessions, session]
    )
    write_json(spec.cell_dir / "result.json", result)
    if verbose:
        print(
            f"[{spec.name}] {'resuming at' if state else 'starting at'} {start_steps} -> {spec.total_timesteps} steps", flush=True
        )

    remaining = spec.total_timesteps - start_steps
    if remaining > 0:
        model.learn(remaining, callback=[curve, checkpoint], reset_num_timesteps=state is None, progress_bar=False)
    checkpoint.save(model)
    write_csv(spec.cell_dir / "learning_curve.csv", curve.curve_frame())

    sweep = sweep_fractional_success(model, eval_env, n_episodes=spec.sweep_episodes, seed=EVAL_SEED)
    write_csv(spec.cell_dir / "sweep.csv", sweep)
    frame = curve.curve_frame()
    n_steps = int(model.num_timesteps)
    session.update(
        ended=time.strftime("%Y-%m-%dT%H:%M:%S"), to_timesteps=n_steps, wall_time_s=checkpoint.wall_time_s - wall_before
    )
    result.update(
        status="finished",
        num_timesteps=n_steps,
        wall_time_s=checkpoint.wall_time_s,
        sweep_summary=summarize_sweep(sweep, eval_env, spec.protocol),
        auc_ratio={c: auc_ratio(frame["timesteps"], frame[c], n_steps) for c in curve.columns},
        versions=software_versions(),
        machine=machine_description(),
        command=spec.command,
        hyperparams=config.entry,
        overrides=config.overrides,
    )
    result.pop("error", None)
    result.pop("traceback", None)
    write_json(spec.cell_dir / "result.json", result)
    env.close()
    eval_env.close()
    if verbose:
        print(f"[{spec.name}] finished at {n_steps} steps in {result['wall_time_s']:.0f} s", flush=True)
    return result


def spec_to_dict(spec: CellSpec) -> dict[str, Any]:
    """A JSON-friendly view of a spec (for the experiment record)."""
    out = dataclasses.asdict(spec)
    out["config"] = {
        "algo": spec.config.algo,
        "env_id": spec.config.env_id,
        "entry": spec.config.entry,
        "overrides": spec.config.overrides,
    }
    return out
