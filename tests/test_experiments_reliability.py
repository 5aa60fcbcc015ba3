"""The experiment runner under faults, interruptions and bad input (issue 13 items 2-4 and its runner cases, issue 17 item 5).

Every run here is a tiny cell on PuckMass (a few hundred steps, 16-unit networks); runs that must be
killed or interrupted run as separate processes, the others in this process.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import time
from pathlib import Path

import gymnasium as gym
import pandas as pd
import pytest
from runner_helpers import EVAL, EVAL_ARGS, TINY, TINY_ARGS, checkpoint_counts, cli, curve_rows, read, snapshot, wait_for

import sb3_causaldyna_envs  # noqa: F401
from sb3_causaldyna import CausalDyna
from sb3_causaldyna.evaluation.fractional_success import sweep_fractional_success
from sb3_causaldyna.experiments import ExperimentSettings, prepare_experiment, run_experiment
from sb3_causaldyna.experiments.runner import build_parser, main
from sb3_causaldyna.hyperparams.schema import EVAL_SEED

FIXTURE = Path(__file__).parent / "fixtures" / "old_runner_experiment"

# --- issue 13 item 2: the final model is the reported model; resumes drop nothing ---------------------------------------


def test_final_model_reproduces_the_sweep_and_resume_is_lossless(tmp_path):
    out = tmp_path / "exp"
    # checkpoint_freq divides the budget: the case where the final save used to be skipped
    run = dict(algos=["causaldyna"], seeds=[0], hyperparams=TINY, n_jobs=1, verbose=0, checkpoint_freq=100, report=False, **EVAL)
    results = run_experiment(ExperimentSettings("ood", "PuckMass-v0", out, timesteps=300, **run))
    assert [r["status"] for r in results] == ["finished"]
    cell = out / "causaldyna" / "seed_0"
    # every transition stored and every update made (train() from step 101 on, one gradient step each)
    assert checkpoint_counts(cell) == (300, 300, 200)
    result = read(cell / "result.json")
    assert result["model"] == "checkpoint/step_300/model.zip"

    # the sweep recomputed from the saved model equals the recorded one
    model = CausalDyna.load(cell / result["model"], device="cpu")
    recomputed = sweep_fractional_success(model, gym.make("PuckMass-v0"), n_episodes=1, seed=EVAL_SEED)
    recomputed.to_csv(tmp_path / "recomputed.csv", index=False)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "recomputed.csv"), pd.read_csv(cell / "sweep.csv"))

    # extending resumes from the final checkpoint and loses no transition or update on the way
    results = run_experiment(ExperimentSettings("ood", "PuckMass-v0", out, timesteps=400, **run))
    assert [r["status"] for r in results] == ["finished"]
    assert checkpoint_counts(cell) == (400, 400, 300)
    assert curve_rows(cell) == [0, 100, 200, 300, 400]
    sessions = read(cell / "result.json")["sessions"]
    assert [(s["from_timesteps"], s["resumed"]) for s in sessions] == [(0, False), (300, True)]
    # the latest two checkpoints are kept: the fallback of the final one is the one before it
    state = read(cell / "checkpoint" / "state.json")
    assert state["directory"] == "step_400" and [p["num_timesteps"] for p in state["previous"]] == [300]
    assert sorted(p.name for p in (cell / "checkpoint").iterdir()) == ["state.json", "step_300", "step_400"]


def test_curve_reaches_the_end_and_default_eval_freq_follows_the_budget(tmp_path):
    plan = prepare_experiment(
        ExperimentSettings("ood", "PuckMass-v0", tmp_path / "a", algos=["sac"], seeds=[0], timesteps=3000, hyperparams=TINY)
    )
    assert {s.eval_freq for s in plan.specs} == {120}  # 3000 / 25, not the YAML budget's 30000 / 25
    assert {(s.checkpoint_freq, s.checkpoint_interval_s) for s in plan.specs} == {(None, 900.0)}  # every 15 minutes
    assert not (tmp_path / "a").exists()  # a plan writes nothing

    out = tmp_path / "b"
    run_experiment(
        ExperimentSettings(
            "ood",
            "PuckMass-v0",
            out,
            algos=["sac"],
            seeds=[0],
            timesteps=250,
            hyperparams=TINY,
            n_jobs=1,
            verbose=0,
            report=False,
            **EVAL,
        )
    )
    assert curve_rows(out / "sac" / "seed_0") == [0, 100, 200, 250]
    # a rerun without --eval-freq keeps the experiment's grid (its cells were made with it)
    again = prepare_experiment(
        ExperimentSettings("ood", "PuckMass-v0", out, algos=["sac"], seeds=[0], timesteps=1000, hyperparams=TINY)
    )
    assert {s.eval_freq for s in again.specs} == {100}


def test_time_based_checkpoints(tmp_path):
    out = tmp_path / "exp"
    run_experiment(ExperimentSettings(
        "ood", "PuckMass-v0", out, algos=["sac"], seeds=[0], timesteps=300, hyperparams=TINY, n_jobs=1, verbose=0,
        checkpoint_minutes=0.005, report=False, **EVAL,
    ))  # fmt: skip
    state = read(out / "sac" / "seed_0" / "checkpoint" / "state.json")
    assert state["num_timesteps"] == 300 and 0 < state["previous"][0]["num_timesteps"] < 300  # checkpoints every 0.3 s


# --- checkpoints: damaged files, the format of the runner before these changes ------------------------------------------


def test_truncated_checkpoint_falls_back_to_the_previous_one(tmp_path):
    out = tmp_path / "exp"
    run = dict(
        out=out, algos=["sac"], seeds=[0], hyperparams=TINY, n_jobs=1, verbose=0, checkpoint_freq=100, report=False, **EVAL
    )
    run_experiment(ExperimentSettings("ood", "PuckMass-v0", timesteps=300, **run))
    cell = out / "sac" / "seed_0"
    damaged = cell / "checkpoint" / "step_300" / "replay_buffer.pkl"
    damaged.write_bytes(damaged.read_bytes()[:1000])

    with pytest.warns(UserWarning, match=r"step_300/replay_buffer.pkl: \d+ bytes, \d+ written \(truncated"):
        results = run_experiment(ExperimentSettings("ood", "PuckMass-v0", timesteps=400, **run))
    assert [r["status"] for r in results] == ["finished"]
    result = read(cell / "result.json")
    assert result["sessions"][-1]["from_timesteps"] == 200 and result["sessions"][-1]["checkpoint"] == "step_200"
    assert "moved to damaged_step_300" in result["sessions"][-1]["checkpoint_fallbacks"][0]
    assert (cell / "checkpoint" / "damaged_step_300" / "replay_buffer.pkl").is_file()  # kept for inspection
    assert curve_rows(cell) == [0, 100, 200, 300, 400] and checkpoint_counts(cell) == (400, 400, 300)


def test_no_usable_checkpoint_names_the_file_and_deletes_nothing(tmp_path, capsys):
    out = tmp_path / "exp"
    shutil.copytree(FIXTURE / "experiment", out)
    step = out / "causaldyna" / "seed_0" / "checkpoint" / "step_200"
    (step / "replay_buffer.pkl").write_bytes((step / "replay_buffer.pkl").read_bytes()[:500])  # no hashes in this format
    args = fixture_args(out)
    for _ in range(2):  # the second rerun fails the same way: the cell is never silently restarted from step 0
        assert main(args) == 1
        result = read(out / "causaldyna" / "seed_0" / "result.json")
        assert result["status"] == "failed"
        assert "step_200/replay_buffer.pkl" in result["error"] and "delete" in result["error"]
        assert (step / "model.zip").is_file()
    assert "step_200/replay_buffer.pkl" in capsys.readouterr().err


def fixture_args(out: Path, timesteps: int = 400) -> list[str]:
    """The fixture's command (see its README), with this runner's defaults for the checkpoint and eval flags."""
    return [
        "ood", "--env", "PuckMass-v0", "--algos", "sac", "causaldyna", "--seeds", "0", "--timesteps", str(timesteps),
        "--out", str(out), "--n-jobs", "1", "--eval-episodes", "1", "--sweep-episodes", "1",
        "--hyperparams-dir", str(FIXTURE / "hyperparams"), "--no-report", "-q",
    ]  # fmt: skip


def test_resumes_an_experiment_of_the_previous_runner(tmp_path):
    """A folder written (and killed) by the runner of commit 6ca8905 resumes: no --eval-freq needed, nothing refused."""
    out = tmp_path / "exp"
    shutil.copytree(FIXTURE / "experiment", out)
    assert main(fixture_args(out, timesteps=500)) == 0
    for algo, resumed_from in (("causaldyna", 200), ("sac", 400)):
        cell = out / algo / "seed_0"
        result = read(cell / "result.json")
        assert result["status"] == "finished" and result["num_timesteps"] == 500
        assert [(s["from_timesteps"], s["resumed"]) for s in result["sessions"]] == [(0, False), (resumed_from, True)]
        assert curve_rows(cell) == [0, 100, 200, 300, 400, 500]
        # the old checkpoint at step n lacked step n's transition and update (it was taken before them);
        # every step after it is complete
        assert checkpoint_counts(cell) == (500, 500 - 1, 500 - 100 - 1)
    assert len(read(out / "experiment.json")["invocations"]) == 2


# --- refusals: nothing written ------------------------------------------------------------------------------------------


def test_refused_rerun_leaves_a_finished_experiment_untouched(tmp_path, capsys):
    out = tmp_path / "exp"
    base = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seeds", "0", "1", "-n", "200", "-f", str(out), *EVAL_ARGS, "-q"]
    assert main([*base, *TINY_ARGS]) == 0
    before = snapshot(out)
    capsys.readouterr()
    for args in (
        [*base, *TINY_ARGS, "gamma:0.9"],  # other hyperparameters
        ["unbalanced", *base[1:], *TINY_ARGS],  # another protocol (and env)
        [*base[:-1], "--eval-episodes", "2", "-q", *TINY_ARGS],  # other evaluation settings
    ):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("causaldyna-experiment: error: ") and "Traceback" not in err
        assert snapshot(out) == before  # result.json, experiment.json, report.md, config.json: byte for byte


def test_out_never_writes_into_a_folder_it_did_not_make(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("my own report\n")
    (mine / "fsr_sweep.png").write_bytes(b"my plot")
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", "-n", "200", "-f", str(mine), *EVAL_ARGS, *TINY_ARGS]
    assert main(args) == 2
    assert "is not an experiment folder" in capsys.readouterr().err
    assert snapshot(mine) == {"fsr_sweep.png": b"my plot", "report.md": b"my own report\n"}


@pytest.mark.parametrize("case", ["file", "unreadable"])
def test_out_that_is_a_file_or_holds_an_unreadable_record_is_refused(tmp_path, capsys, case):
    out = tmp_path / "out"
    if case == "file":
        out.write_text("x")
    else:
        out.mkdir()
        (out / "experiment.json").write_text('{"protocol": ')  # e.g. a copy cut short
    before = snapshot(tmp_path)
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", "-n", "200", "-f", str(out), *EVAL_ARGS, *TINY_ARGS]
    assert main(args) == 2
    err = capsys.readouterr().err
    expected = f"--out {out} is a file, not a folder" if case == "file" else f"--out {out}: experiment.json is unreadable ("
    assert err.count("\n") == 1 and expected in err
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    "extra, message",
    [
        (["-params", "counterfactual_ratio:1.5"], "counterfactual_ratio=1.5"),  # fails before the MBPO cells run
        (["-params", "alpha=0.5"], "counterfactual_ratio"),  # the paper's name gets a hint
        (["-params", "learning_starts"], "expected key=value or key:value"),
        (["-params", "learnin_starts=5"], "did you mean 'learning_starts'"),
        (["--env", "PuckMas-v0"], "PuckMas"),
        (["-n", "abc"], "invalid integer"),
        (["--eval-freq", "0"], "--eval-freq=0 must be >= 1"),
        (["--gpus-per-cell", "0.5"], "apply to --backend ray"),
        (["--seeds", "-1"], "--seeds [-1]: a seed must be an integer in [0, 2147483647]"),
        (["-params", "gamma:0.9", "--hyperparams", "gamma=0.8"], "'gamma' is given twice"),
    ],
)
def test_input_errors_are_one_line_exit_2_and_write_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "exp"
    args = ["ood", "--env", "PuckMass-v0", "--algos", "causaldyna", "mbpo", "--seed", "0", "-n", "200", "-f", str(out), *extra]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("causaldyna-experiment") and message in err and "Traceback" not in err
    assert not out.exists()


def test_a_yaml_budget_below_one_step_is_refused(tmp_path, capsys):
    import yaml

    from sb3_causaldyna.hyperparams.schema import HYPERPARAMS_DIR

    entries = yaml.safe_load((HYPERPARAMS_DIR / "sac.yml").read_text())
    entries["PuckMass-v0"]["n_timesteps"] = -5
    (tmp_path / "yml").mkdir()
    (tmp_path / "yml" / "sac.yml").write_text(yaml.safe_dump(entries))
    out = tmp_path / "exp"
    folder = ["-f", str(out), "--hyperparams-dir", str(tmp_path / "yml")]
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", *folder]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "n_timesteps=-5 must be a whole number of env steps >= 1" in err and not out.exists()


def test_hyperparams_given_twice_both_count():
    args = build_parser().parse_args(["ood", "--env", "E", "--out", "x", "-params", "a:1", "b:2", "--hyperparams", "c=3"])
    assert args.hyperparams == ["a:1", "b:2", "c=3"]


def test_a_damaged_cell_result_json_is_one_line_naming_the_file_and_the_fix(tmp_path, capsys):
    out = tmp_path / "exp"
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", "-n", "200", "-f", str(out), *EVAL_ARGS, "-q"]
    assert main([*args, *TINY_ARGS]) == 0
    result = out / "sac" / "seed_0" / "result.json"
    result.write_text('{"status": "fini')  # e.g. edited by hand, or a copy cut short
    before = snapshot(out)
    capsys.readouterr()
    for command in ([*args, "-n", "300", *TINY_ARGS], ["report", "--out", str(out)]):
        assert main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert f"{result} is unreadable (JSONDecodeError: " in err and "restore it from a copy" in err
        assert "delete it and rerun: the cell resumes from its latest checkpoint" in err
        assert snapshot(out) == before


def test_a_value_error_in_a_nested_stop_signal_block_reaches_the_caller():
    """(It became "RuntimeError: generator didn't stop after throw()", the third traceback of a damaged record.)"""
    from sb3_causaldyna.experiments.control import handle_stop_signals

    with handle_stop_signals(), pytest.raises(ValueError, match="bad record"), handle_stop_signals():
        raise ValueError("bad record")


def test_sigint_while_the_runner_starts_is_one_line_and_exit_130(tmp_path):
    out = tmp_path / "exp"
    proc = cli(["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", "-n", "200", "-f", str(out), *EVAL_ARGS])
    time.sleep(0.5)  # importing torch and SB3 takes longer
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.count("\n") == 1 and "interrupted" in err and not out.exists()


def test_sigint_while_starting_is_one_line_only_in_a_process_started_as_a_tool(monkeypatch, capsys):
    from sb3_causaldyna import _startup

    def exit_here(status):  # the handler ends the process with os._exit; here it raises instead
        raise SystemExit(status)

    monkeypatch.setattr(_startup, "_exit", exit_here)

    monkeypatch.setattr(sys, "orig_argv", ["python3", "script.py"])
    monkeypatch.setattr(sys, "argv", ["/venv/bin/causaldyna-experiment", "ood"])  # (as a worker inherits it)
    _startup.quiet_interrupt_while_starting()  # a library import, or a worker process: nothing changes
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    monkeypatch.setattr(sys, "orig_argv", ["/venv/bin/python3", "/venv/bin/causaldyna-experiment", "ood"])
    try:
        _startup.quiet_interrupt_while_starting()
        with pytest.raises(SystemExit) as info:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        assert info.value.code == 130
        assert capsys.readouterr().err == "causaldyna-experiment: interrupted while starting; nothing was written\n"
        _startup.started()  # main() has begun: Ctrl-C is a KeyboardInterrupt again
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def test_report_of_a_folder_that_is_not_an_experiment_is_one_line(tmp_path, capsys):
    assert main(["report", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "experiment.json" in err and not (tmp_path / "report.md").exists()


def test_train_cli_forms_are_accepted():
    zoo = build_parser().parse_args(
        ["ood", "--env", "E", "--algo", "sac", "--seed", "3", "-n", "3e4", "-f", "x", "-params", "a:1"]
    )
    ours = build_parser().parse_args(
        ["ood", "--env", "E", "--algos", "sac", "--seeds", "3", "--timesteps", "30000", "--out", "x"]
    )
    assert (zoo.algos, zoo.seeds, zoo.timesteps, zoo.out, zoo.hyperparams) == (["sac"], [3], 30000, "x", ["a:1"])
    assert (ours.algos, ours.seeds, ours.timesteps, ours.out) == (zoo.algos, zoo.seeds, zoo.timesteps, zoo.out)
    assert (zoo.checkpoint_minutes, zoo.checkpoint_freq, zoo.backend) == (15, None, "local")


# --- two runners, signals -----------------------------------------------------------------------------------------------


def test_sigint_checkpoints_marks_interrupted_and_resumes(tmp_path):
    out = tmp_path / "exp"
    # no step-based checkpoints: only the stop request writes one (the default interval is 15 minutes)
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "--seed", "0", "-n", "20000", "-f", str(out), *EVAL_ARGS]
    args += ["--no-report", *TINY_ARGS]
    proc = cli(args)
    cell = out / "sac" / "seed_0"
    wait_for(lambda: (cell / "learning_curve.csv").is_file() and len(curve_rows(cell)) >= 3, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "rerun the same command to resume" in err
    result = read(cell / "result.json")
    assert result["status"] == "interrupted" and result["interrupted_by"] == "SIGINT"
    at = result["resumes_from"]
    assert checkpoint_counts(cell) == (at, at, at - 100) and at >= 200
    assert not (out / ".stop-requested").exists()

    assert main([*args[: args.index("20000")], str(at + 50), *args[args.index("20000") + 1 :]]) == 0
    result = read(cell / "result.json")
    assert result["status"] == "finished" and result["sessions"][-1]["from_timesteps"] == at
    rows = curve_rows(cell)
    end = at + 50
    assert rows == [*range(0, end + 1, 100), *([end] if end % 100 else [])]  # no row lost or duplicated
    assert checkpoint_counts(cell) == (at + 50, at + 50, at - 50)


def test_second_runner_is_refused_and_sigterm_stops_the_worker_processes(tmp_path, capsys):
    out = tmp_path / "exp"
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "causaldyna", "--seed", "0", "-n", "20000", "-f", str(out)]
    args += ["--eval-freq", "100", "--eval-episodes", "1", "--sweep-episodes", "1", "--n-jobs", "2", "--no-report", *TINY_ARGS]
    proc = cli(args)
    cells = [out / "sac" / "seed_0", out / "causaldyna" / "seed_0"]
    try:
        wait_for(lambda: all((c / "learning_curve.csv").is_file() and len(curve_rows(c)) >= 2 for c in cells), proc, timeout=180)
        # a second runner (this process) on the same folder is refused, and writes nothing
        before = (out / "experiment.json").read_bytes()
        assert main(args) == 2
        err = capsys.readouterr().err
        assert f"is in use by another run (pid {proc.pid} on" in err and err.count("\n") == 1
        assert (out / "experiment.json").read_bytes() == before and proc.poll() is None

        proc.send_signal(signal.SIGTERM)  # to the runner only: its worker processes learn it from the stop file
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "rerun the same command to resume" in err
    for cell in cells:
        result = read(cell / "result.json")
        assert result["status"] == "interrupted" and result["resumes_from"] >= 100
        assert result["sessions"][0]["pid"] != proc.pid  # it ran in a worker process
        assert checkpoint_counts(cell)[:2] == (result["resumes_from"],) * 2


def test_ray_backend_without_ray_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as it does where Ray is not installed
    out = tmp_path / "exp"
    assert main(["ood", "--env", "PuckMass-v0", "--algos", "sac", "-n", "200", "-f", str(out), "--backend", "ray"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'sb3-causaldyna[ray]'" in err and err.count("\n") == 1 and not out.exists()


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, which an init that never reaps keeps, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the workers learn of a dead runner by PR_SET_PDEATHSIG")
def test_sigkill_of_the_runner_checkpoints_each_worker_once_and_the_workers_exit(tmp_path):
    """Issue 37.3: SIGKILL of the runner (``--n-jobs 2``), then a second SIGTERM to each worker: every worker
    checkpoints once (the second signal does not abort it) and exits (none is left re-parented to init)."""
    out = tmp_path / "exp"
    args = ["ood", "--env", "PuckMass-v0", "--algos", "sac", "causaldyna", "--seed", "0", "-n", "20000", "-f", str(out)]
    args += ["--eval-freq", "100", "--eval-episodes", "1", "--sweep-episodes", "1", "--n-jobs", "2", "--no-report", *TINY_ARGS]
    proc = cli(args)
    cells = [out / "sac" / "seed_0", out / "causaldyna" / "seed_0"]
    workers: list[int] = []
    try:
        wait_for(lambda: all((c / "learning_curve.csv").is_file() and len(curve_rows(c)) >= 2 for c in cells), proc, timeout=180)
        workers = [read(c / "result.json")["sessions"][-1]["pid"] for c in cells]
        proc.kill()
        proc.wait()
        for pid in workers:  # the kernel's SIGTERM (PR_SET_PDEATHSIG), then another
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + 120
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in workers if _alive(pid)], "a worker outlived its runner"
    finally:
        proc.kill()
        proc.wait()
        for pid in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    for cell in cells:
        result = read(cell / "result.json")
        assert result["status"] == "interrupted" and result["interrupted_by"] == "SIGTERM", result.get("interrupted_by")
        # the checkpoint of the stop: at the step where it stopped, not an older one
        assert checkpoint_counts(cell)[:2] == (result["resumes_from"],) * 2 and result["resumes_from"] >= 100
