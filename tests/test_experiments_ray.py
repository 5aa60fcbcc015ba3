"""The experiment runner's Ray backend (issue 16 item 1), on a local Ray instance started once for the module."""

from __future__ import annotations

import os
import signal
import threading
import time

import pandas as pd
import pytest
import ray
from runner_helpers import EVAL, EVAL_ARGS, TINY, TINY_ARGS, checkpoint_counts, cli, curve_rows, read, wait_for

from sb3_causaldyna.experiments import ExperimentSettings, run_experiment
from sb3_causaldyna.experiments.runner import main


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module: starting Ray takes seconds."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_cells_run_as_ray_tasks(tmp_path, ray_instance):
    out = tmp_path / "exp"
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "causaldyna", "--seed", "0", "-n", "200", "-f", str(out)]
    assert main([*args, *EVAL_ARGS, "--backend", "ray", "--no-report", "-q", *TINY_ARGS]) == 0
    pids = set()
    for algo in ("sac", "causaldyna"):
        result = read(out / algo / "seed_0" / "result.json")
        assert result["status"] == "finished" and result["num_timesteps"] == 200
        assert pd.read_csv(out / algo / "seed_0" / "learning_curve.csv")["timesteps"].tolist() == [0, 100, 200]
        pids.add(result["sessions"][0]["pid"])
    assert os.getpid() not in pids  # the cells ran in Ray's worker processes
    assert read(out / "experiment.json")["invocations"][-1]["backend"] == "ray"


def test_killed_ray_worker_resumes_its_cell_from_the_checkpoint(tmp_path, ray_instance):
    out = tmp_path / "exp"
    cell = out / "sac" / "seed_0"
    results: list = []
    run = dict(algos=["sac"], seeds=[0], timesteps=800, hyperparams=TINY, checkpoint_freq=100, verbose=0, report=False)
    runner = threading.Thread(
        target=lambda: results.extend(run_experiment(ExperimentSettings("ood", "PuckMass-v0", out, backend="ray", **run, **EVAL)))
    )
    runner.start()
    deadline = time.monotonic() + 180
    while not (cell / "checkpoint" / "state.json").is_file():
        assert runner.is_alive() and time.monotonic() < deadline, "no checkpoint before the cell ended"
        time.sleep(0.05)
    os.kill(read(cell / "result.json")["sessions"][-1]["pid"], signal.SIGKILL)  # the Ray worker running the cell
    killed_at = read(cell / "checkpoint" / "state.json")["num_timesteps"]
    runner.join(timeout=300)
    assert not runner.is_alive()

    # Ray reran the task (max_retries); the rerun resumed from the checkpoint and lost nothing
    assert [r["status"] for r in results] == ["finished"]
    result = read(cell / "result.json")
    assert [(s["from_timesteps"], s["resumed"]) for s in result["sessions"]] == [(0, False), (killed_at, True)]
    assert result["sessions"][0]["pid"] != result["sessions"][1]["pid"]
    assert pd.read_csv(cell / "learning_curve.csv")["timesteps"].tolist() == list(range(0, 900, 100))
    assert checkpoint_counts(cell) == (800, 800, 700)


def test_sigterm_to_a_runner_on_a_cluster_checkpoints_its_cells(tmp_path, ray_instance):
    """A runner in its own process, connected with --address: SIGTERM reaches its cells through the stop file."""
    out = tmp_path / "exp"
    address = ray.get_runtime_context().gcs_address
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", "-n", "20000", "-f", str(out), *EVAL_ARGS[:-2]]
    proc = cli([*args, "--backend", "ray", "--address", address, "--no-report", *TINY_ARGS])
    cell = out / "sac" / "seed_0"
    wait_for(lambda: (cell / "learning_curve.csv").is_file() and len(curve_rows(cell)) >= 2, proc, timeout=180)
    proc.send_signal(signal.SIGTERM)  # ray.init() installs a SIGTERM handler of its own: the runner's must win
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    result = read(cell / "result.json")
    assert result["status"] == "interrupted" and result["interrupted_by"] == "stop file"
    assert checkpoint_counts(cell)[:2] == (result["resumes_from"],) * 2
    assert not (out / ".stop-requested").exists()
