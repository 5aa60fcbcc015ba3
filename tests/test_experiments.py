"""Tests of sb3_causaldyna.experiments: config loading, env ids, the parallel runner, the report and resuming."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch as th
from runner_helpers import TINY, checkpoint_counts
from stable_baselines3 import SAC

from sb3_causaldyna.experiments import ExperimentSettings, load_config, parse_overrides, resolve_env_id, run_experiment
from sb3_causaldyna.experiments.config import split_overrides
from sb3_causaldyna.experiments.records import source_commit
from sb3_causaldyna.experiments.runner import build_parser, main, settings_from_args

ALGOS = ["sac", "causaldyna", "mbpo"]
TINY_ARGS = [f"{k}={v}" for k, v in TINY.items()]  # the runner's own form (test_experiments_reliability uses rl-zoo3's)
EVAL = {"eval_freq": 100, "eval_episodes": 1, "sweep_episodes": 1, "checkpoint_freq": 100}


def read(path: Path) -> dict:
    return json.loads(path.read_text())


def test_parse_and_split_overrides():
    assert parse_overrides(["a=1", "b=[64, 64]", "c=dict(net_arch=[8])", "d=True"]) == {
        "a": 1,
        "b": [64, 64],
        "c": "dict(net_arch=[8])",
        "d": True,
    }
    with pytest.raises(ValueError):
        parse_overrides(["novalue"])
    applied = split_overrides({"counterfactual_ratio": 0.5, "learning_starts": 10}, ALGOS)
    assert applied["causaldyna"] == {"counterfactual_ratio": 0.5, "learning_starts": 10}
    assert applied["mbpo"] == applied["sac"] == {"learning_starts": 10}
    with pytest.raises(ValueError, match="not a parameter"):
        split_overrides({"learnin_starts": 10}, ALGOS)


def test_load_config_checks_keys(tmp_path):
    config = load_config(
        "sac", "PuckMass-v0", {"policy_kwargs": "dict(net_arch=[8], activation_fn=nn.Tanh)", "train_freq": [1, "step"]}
    )
    kwargs = config.model_kwargs()
    assert kwargs["policy_kwargs"]["net_arch"] == [8] and kwargs["train_freq"] == (1, "step")
    assert "n_timesteps" not in kwargs and config.n_timesteps > 0
    for bad, match in (
        ({"normalize": True}, "normalize"),
        ({"frame_stack": 2}, "not supported"),
        ({"rollout_length": 3}, "does not apply to sac: it is a parameter of causaldyna, mbpo"),
        ({"rollout_lenght": 3}, "neither"),
    ):
        (tmp_path / "sac.yml").write_text("E-v0:\n  n_timesteps: 10\n" + "".join(f"  {k}: {v}\n" for k, v in bad.items()))
        with pytest.raises(ValueError, match=match):
            load_config("sac", "E-v0", directory=tmp_path)


def test_resolve_env_id():
    assert resolve_env_id("PuckMass-v0", "unbalanced") == "PuckMassUnbalanced-v0"
    assert resolve_env_id("PuckMassUnbalanced-v0", "unbalanced") == "PuckMassUnbalanced-v0"
    assert resolve_env_id("PuckMass-v0", "ood") == "PuckMass-v0"
    with pytest.raises(ValueError, match="unbalanced setting"):
        resolve_env_id("PuckMassUnbalanced-v0", "ood")


def test_the_command_line_builds_the_settings_the_python_api_takes(tmp_path):
    """One settings object: the flags' defaults are the dataclass's, each flag sets its field."""
    parse = build_parser().parse_args
    assert settings_from_args(parse(["ood", "--env", "PuckMass-v0", "--out", "x"]), "cmd") == ExperimentSettings(
        "ood", "PuckMass-v0", "x", hyperparams={}, command="cmd"
    )
    args = ["unbalanced", "--env", "PuckMass-v0", "-f", "y", "--algo", "sac", "--seed", "3", "4", "-n", "2e3"]
    args += ["-params", "gamma:0.9", "--eval-freq", "50", "--checkpoint-minutes", "0", "--backend", "ray", "-q", "--no-report"]
    settings = settings_from_args(parse(args), "cmd")
    assert settings == ExperimentSettings(
        "unbalanced", "PuckMass-v0", "y", algos=("sac",), seeds=(3, 4), timesteps=2000, hyperparams={"gamma": 0.9},
        eval_freq=50, checkpoint_minutes=0.0, backend="ray", verbose=0, report=False, command="cmd",
    )  # fmt: skip
    with pytest.raises(AttributeError):
        settings.timesteps = 1  # frozen

    # copies of the caller's sequences and mapping, which may change afterwards
    seeds, hyperparams = [0, 1], {"gamma": 0.9}
    given = ExperimentSettings("unbalanced", "PuckMass-v0", tmp_path / "exp", seeds=seeds, hyperparams=hyperparams)
    seeds.append(2)
    hyperparams["gamma"] = 0.5
    assert given.seeds == (0, 1) and given.hyperparams == {"gamma": 0.9}
    # resolved: the protocol's env id, an absolute folder, the call recorded; the rest as given
    resolved = given.resolved()
    assert resolved.env_id == "PuckMassUnbalanced-v0" and resolved.out == (tmp_path / "exp").absolute()
    assert resolved.command.startswith("run_experiment(ExperimentSettings('unbalanced', 'PuckMassUnbalanced-v0', out=")
    assert resolved.seeds == (0, 1) and given.env_id == "PuckMass-v0"
    with pytest.raises(ValueError, match=r"--seeds \[0, 0\]"):
        ExperimentSettings("ood", "PuckMass-v0", "x", seeds=[0, 0]).resolved()
    with pytest.raises(ValueError, match="--backend 'slurm': allowed are \\['local', 'ray'\\]"):
        ExperimentSettings("ood", "PuckMass-v0", "x", backend="slurm").resolved()


def test_runner_parallel_report_resume_and_skip(tmp_path):
    out = tmp_path / "exp"
    run = dict(out=out, algos=ALGOS, seeds=[0, 1], timesteps=300, hyperparams=TINY, n_jobs=2, verbose=0, **EVAL)
    results = run_experiment(ExperimentSettings("ood", "PuckMass-v0", **run))
    assert [r["status"] for r in results] == ["finished"] * 6

    pids = set()
    for algo in ALGOS:
        for seed in (0, 1):
            cell = out / algo / f"seed_{seed}"
            result = read(cell / "result.json")
            assert result["num_timesteps"] == 300 and result["wall_time_s"] > 0
            assert set(result["versions"]) >= {"python", "torch", "stable_baselines3", "sb3_causaldyna"}
            assert result["machine"]["cpu_model"] == result["sessions"][0]["cpu_model"]
            assert result["sessions"][0]["cpu_capability"] == str(th.backends.cpu.get_cpu_capability())
            assert result["command"].startswith("run_experiment(ExperimentSettings('ood', 'PuckMass-v0'")
            assert result["hyperparams"]["learning_starts"] == 100 and result["hyperparams"]["n_timesteps"] == 300
            assert ("counterfactual_ratio" in result["hyperparams"]) == (algo == "causaldyna")
            pids.add(result["sessions"][0]["pid"])
            assert pd.read_csv(cell / "learning_curve.csv")["timesteps"].tolist() == [0, 100, 200, 300]
            assert sorted(pd.read_csv(cell / "sweep.csv")["value"].unique()) == [
                0.5,
                0.75,
                1.0,
                1.25,
                1.5,
                2.0,
                2.5,
                3.0,
                3.5,
                4.0,
            ]
            assert read(cell / "checkpoint" / "state.json")["num_timesteps"] == 300
    assert len(pids) == 2 and os.getpid() not in pids  # two worker processes shared the six cells
    report = (out / "report.md").read_text()
    for algo in ALGOS:
        assert f"| {algo} | 2 |" in report
    assert "no paper counterpart" in report and (out / "fsr_sweep.png").is_file() and (out / "learning_curves.png").is_file()
    assert report.count("| finished | 300 |") == 6  # the milestones: a row per cell

    # a larger budget continues a finished cell from its checkpoint
    curve_before = pd.read_csv(out / "sac" / "seed_0" / "learning_curve.csv")
    other_before = (out / "causaldyna" / "seed_0" / "result.json").read_text()
    run_experiment(
        ExperimentSettings("ood", "PuckMass-v0", **{**run, "algos": ["sac"], "seeds": [0], "timesteps": 500, "n_jobs": 1})
    )
    cell = out / "sac" / "seed_0"
    result = read(cell / "result.json")
    assert result["num_timesteps"] == 500 and read(cell / "checkpoint" / "state.json")["num_timesteps"] == 500
    assert [(s["from_timesteps"], s["resumed"]) for s in result["sessions"]] == [(0, False), (300, True)]
    # Each stretch and each invocation names the code it ran (this checkout's commit).
    commit = source_commit()
    assert all(s["commit"] == commit for s in result["sessions"])
    assert all(i["commit"] == commit for i in read(out / "experiment.json")["invocations"])
    curve = pd.read_csv(cell / "learning_curve.csv")
    assert curve["timesteps"].tolist() == [0, 100, 200, 300, 400, 500]
    pd.testing.assert_frame_equal(curve.iloc[:4], curve_before)  # appended, not recomputed
    assert (out / "causaldyna" / "seed_0" / "result.json").read_text() == other_before

    # the original command again: every cell is finished with enough steps and is skipped
    results = run_experiment(ExperimentSettings("ood", "PuckMass-v0", **{**run, "n_jobs": 1}))
    assert [r["status"] for r in results] == ["skipped"] * 6
    assert read(cell / "result.json")["num_timesteps"] == 500


def test_killed_run_resumes_from_checkpoint(tmp_path):
    out = tmp_path / "exp"
    args = [
        "ood",
        "--env",
        "PuckMass-v0",
        "--algos",
        "sac",
        "--seeds",
        "0",
        "--timesteps",
        "1200",
        "--out",
        str(out),
        "--n-jobs",
        "1",
    ]
    args += [
        "--eval-freq",
        "100",
        "--checkpoint-freq",
        "100",
        "--eval-episodes",
        "1",
        "--sweep-episodes",
        "1",
        "--hyperparams",
        *TINY_ARGS,
        "-q",
    ]
    state_path = out / "sac" / "seed_0" / "checkpoint" / "state.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sb3_causaldyna.experiments", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 90
        while not state_path.is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait()
    killed_at = read(state_path)["num_timesteps"]
    assert 100 <= killed_at < 1200, "the run ended before it could be killed"
    assert read(out / "sac" / "seed_0" / "result.json")["status"] == "running"

    assert main(args) == 0
    result = read(out / "sac" / "seed_0" / "result.json")
    assert result["status"] == "finished" and result["num_timesteps"] == 1200
    assert result["command"] == shlex.join(["causaldyna-experiment", *args])
    assert result["sessions"][-1]["from_timesteps"] == killed_at and result["sessions"][-1]["resumed"]
    assert pd.read_csv(out / "sac" / "seed_0" / "learning_curve.csv")["timesteps"].tolist() == list(range(0, 1300, 100))
    # every transition and update is there: the resume dropped none (the work after the checkpoint was redone)
    assert checkpoint_counts(out / "sac" / "seed_0") == (1200, 1200, 1100)
    assert len(read(out / "experiment.json")["invocations"]) == 2


def test_a_cell_resumes_on_another_matmul_backend_and_records_it(tmp_path, monkeypatch):
    """matmul_backend is an execution setting: not part of the cell's identity (a long cell may finish on oneDNN),
    recorded per session, and refused before any checkpoint is touched where it cannot hold."""
    from sb3_causaldyna.common import matmul
    from sb3_causaldyna.experiments.runner import RunnerError

    if matmul.check_onednn_float32() is not None:
        pytest.skip(f"oneDNN float32 products: {matmul.check_onednn_float32()}")
    out = tmp_path / "exp"
    run = dict(out=out, algos=["mbpo"], seeds=[0], timesteps=200, hyperparams=TINY, n_jobs=1, verbose=0, **EVAL)
    assert [r["status"] for r in run_experiment(ExperimentSettings("ood", "PuckMass-v0", **run))] == ["finished"]
    cell = out / "mbpo" / "seed_0"
    identity = (cell / "config.json").read_text()
    onednn = {**run, "timesteps": 300, "hyperparams": {**TINY, "matmul_backend": "onednn"}}
    assert [r["status"] for r in run_experiment(ExperimentSettings("ood", "PuckMass-v0", **onednn))] == ["finished"]
    result = read(cell / "result.json")
    assert result["num_timesteps"] == 300
    assert [s["execution"] for s in result["sessions"]] == [{"matmul_backend": "default"}, {"matmul_backend": "onednn"}]
    # each session records the cell's wall time at its start (the report times sessions cut off with it)
    first, second = result["sessions"]
    # (the checkpoint's: before the first session's final sweep, which its own wall time includes)
    assert first["cell_wall_time_s_at_start"] == 0.0 and 0 < second["cell_wall_time_s_at_start"] <= first["wall_time_s"]
    assert (cell / "config.json").read_text() == identity and "matmul_backend" not in identity
    # A session runs what its command says: without the setting, back on torch's default (though saved with oneDNN).
    assert [r["status"] for r in run_experiment(ExperimentSettings("ood", "PuckMass-v0", **{**run, "timesteps": 350}))] == [
        "finished"
    ]
    assert read(cell / "result.json")["sessions"][-1]["execution"] == {"matmul_backend": "default"}
    # What is trained is still part of the identity.
    with pytest.raises(RunnerError, match="trained with other settings"):
        run_experiment(ExperimentSettings("ood", "PuckMass-v0", **{**onednn, "hyperparams": {**TINY, "gamma": 0.9}}))
    # A backend that cannot hold here is refused naming it, and no checkpoint is moved aside for it.
    monkeypatch.setattr(matmul, "check_onednn_float32", lambda: "a probe error of 1e-3")
    checkpoints = sorted(p.name for p in (cell / "checkpoint").iterdir())
    with pytest.raises(ValueError, match=r"mbpo on PuckMass-v0 .*matmul_backend='onednn' is not available here: a probe error"):
        run_experiment(ExperimentSettings("ood", "PuckMass-v0", **{**onednn, "timesteps": 400}))
    assert sorted(p.name for p in (cell / "checkpoint").iterdir()) == checkpoints
    assert read(cell / "result.json")["num_timesteps"] == 350
    # SB3's SAC has no such parameter: its train() runs on oneDNN through a callback, and its session says so.
    during_train = []
    original = SAC.train

    def train(self, gradient_steps, batch_size=64):
        during_train.append(th.backends.mkldnn.matmul.fp32_precision)
        return original(self, gradient_steps, batch_size)

    monkeypatch.undo()  # oneDNN available again
    monkeypatch.setattr(SAC, "train", train)
    sac = {**run, "algos": ["sac"], "hyperparams": {**TINY, "matmul_backend": "onednn"}}
    assert [r["status"] for r in run_experiment(ExperimentSettings("ood", "PuckMass-v0", **sac))] == ["finished"]
    sac_result = read(out / "sac" / "seed_0" / "result.json")
    assert [s["execution"] for s in sac_result["sessions"]] == [{"matmul_backend": "onednn"}]
    assert during_train and set(during_train) == {"bf16"} and th.backends.mkldnn.matmul.fp32_precision != "bf16"
    checkpoints = out / "sac" / "seed_0" / "checkpoint"
    saved = SAC.load(checkpoints / read(checkpoints / "state.json")["directory"] / "model.zip")
    assert "matmul_backend" not in saved.__dict__  # nothing of it is saved with the model
    assert "execution settings, every method" in (out / "report.md").read_text()
    # and where it cannot hold, the runner refuses it up front for SAC too (SAC builds without it)
    monkeypatch.setattr(matmul, "check_onednn_float32", lambda: "a probe error of 1e-3")
    with pytest.raises(RunnerError, match=r"sac/seed_0: matmul_backend='onednn' is not available here: a probe error"):
        run_experiment(ExperimentSettings("ood", "PuckMass-v0", **{**sac, "timesteps": 300}))


def test_a_resume_checks_its_execution_settings_before_loading(tmp_path, monkeypatch):
    """run_cell on its own (no runner's up-front check): a matmul_backend that cannot hold fails the session naming
    it; it is not taken for a damaged checkpoint (which would be moved aside)."""
    from sb3_causaldyna.common import matmul
    from sb3_causaldyna.experiments.cell import CellSpec, run_cell

    config = load_config("mbpo", "PuckMass-v0", TINY)
    spec = CellSpec(str(tmp_path), "ood", "PuckMass-v0", config, 0, 200, 100, 1, 1, 100)
    assert run_cell(spec, verbose=0)["status"] == "finished"
    monkeypatch.setattr(matmul, "check_onednn_float32", lambda: "a probe error of 1e-3")
    onednn = CellSpec(
        str(tmp_path),
        "ood",
        "PuckMass-v0",
        load_config("mbpo", "PuckMass-v0", {**TINY, "matmul_backend": "onednn"}),
        0,
        300,
        100,
        1,
        1,
        100,
    )
    checkpoints = sorted(p.name for p in (spec.cell_dir / "checkpoint").iterdir())
    failed = run_cell(onednn, verbose=0)
    assert failed["status"] == "failed"
    assert failed["error"].startswith("ValueError: matmul_backend='onednn' is not available here: a probe error")
    assert sorted(p.name for p in (spec.cell_dir / "checkpoint").iterdir()) == checkpoints  # none moved aside
    assert read(spec.cell_dir / "result.json")["num_timesteps"] == 200
