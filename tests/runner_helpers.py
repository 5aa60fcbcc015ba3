"""Shared by the experiment-runner tests: tiny cell settings, and helpers to run, watch and read cells."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

#: tiny cells: small networks and batches, a few gradient steps, one short model fit per 100 steps
TINY = {
    "learning_starts": 100,
    "gradient_steps": 1,
    "batch_size": 32,
    "policy_kwargs": "dict(net_arch=[16])",
    "model_train_freq": 100,
    "model_kwargs": {"max_epochs": 1, "batch_size": 32, "net_arch": [16, 16], "ensemble_size": 2, "n_elites": 2},
    "n_rollouts": 64,
}
EVAL = {"eval_freq": 100, "eval_episodes": 1, "sweep_episodes": 1}
#: the same as command-line arguments, in rl-zoo3's forms (-params key:value)
TINY_ARGS = ["-params", *(f"{k}:{v}" for k, v in TINY.items())]
EVAL_ARGS = ["--eval-freq", "100", "--eval-episodes", "1", "--sweep-episodes", "1", "--n-jobs", "1"]


def read(path: Path) -> dict:
    return json.loads(path.read_text())


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its content."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def cli(args: list[str], **kwargs) -> subprocess.Popen:
    """The runner as a separate process (stderr captured)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-m", "sb3_causaldyna.experiments", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        **kwargs,
    )


def wait_for(condition, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended first (rc {proc.returncode}): {proc.stderr.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(0.05)


def curve_rows(cell: Path) -> list[int]:
    return pd.read_csv(cell / "learning_curve.csv")["timesteps"].tolist()


def checkpoint_counts(cell: Path) -> tuple[int, int, int]:
    """(num_timesteps, transitions in the replay buffer, gradient updates) of the cell's latest checkpoint."""
    info = read(cell / "checkpoint" / "state.json")
    folder = cell / "checkpoint" / info["directory"]
    with open(folder / "replay_buffer.pkl", "rb") as f:
        buffer = pickle.load(f)
    return info["num_timesteps"], buffer.size(), info["n_updates"]
