"""``benchmarks/mbpo_mujoco.py`` (issue 12, item 7): a short run end to end, the skip of finished runs, the report."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from benchmark_scripts import load_benchmark

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def script():
    return load_benchmark("mbpo_mujoco")


def test_a_short_run_writes_its_curve_and_record_and_a_rerun_skips_it(script, tmp_path, capsys):
    argv = ["run", "--env", "InvertedPendulum-v5", "--algos", "mbpo", "--seeds", "0", "--timesteps", "300"]
    argv += ["--eval-freq", "150", "--eval-episodes", "1", "--out", str(tmp_path)]
    argv += [
        "--hyperparams",
        "learning_starts=200",
        "gradient_steps=1",
        "batch_size=64",
        "n_rollouts=200",
        "model_train_freq=100",
    ]
    argv += ["model_kwargs=dict(max_epochs=2, first_fit_max_epochs=2, ensemble_size=2, n_elites=2, holdout_eval_size=100)"]
    script.main(argv)
    run_dir = tmp_path / "mbpo" / "seed_0"
    curve = pd.read_csv(run_dir / "curve.csv")
    assert curve["timesteps"].tolist() == [150, 300]
    record = json.loads((run_dir / "run.json").read_text())
    assert record["timesteps"] == 300 and record["algo"] == "mbpo" and record["seed"] == 0
    assert record["overrides"]["gradient_steps"] == 1 and record["wall_s"] > 0
    summary = (tmp_path / "summary.md").read_text()
    assert (tmp_path / "curves.png").is_file() and "| mbpo | 1 | 300 |" in summary
    assert "(one seed: no SD) |" in summary and "± 0.0" not in summary
    # the per-run table: finished, its first crossing of the solved return (never, at 300 steps), the reference points
    assert "| mbpo | 0 | finished | 300 |" in summary and "| first >= 1,000 |" in summary
    assert f"| {curve['mean_return'].iloc[-1]:.1f} | never |" in summary and "MBPO paper, Fig. 2" in summary

    mtime = (run_dir / "run.json").stat().st_mtime_ns
    capsys.readouterr()
    script.main(argv)
    assert "mbpo seed 0: finished earlier (300 steps), skipped" in capsys.readouterr().out
    assert (run_dir / "run.json").stat().st_mtime_ns == mtime
    # Another budget is another run: not skipped.
    assert script.finished_run(tmp_path, "mbpo", 0, 600) is None
    assert script.finished_run(tmp_path, "mbpo", 0, None)["timesteps"] == 300


def test_a_cut_off_run_resumes_from_its_checkpoint_and_a_larger_budget_continues(script, tmp_path, capsys):
    base = ["run", "--env", "InvertedPendulum-v5", "--algos", "sac", "--seeds", "0", "--eval-freq", "100"]
    base += ["--eval-episodes", "1", "--out", str(tmp_path)]
    base += ["--checkpoint-interval-s", "0", "--checkpoint-freq", "100"]
    base += ["--hyperparams", "learning_starts=100", "gradient_steps=1", "batch_size=32", "buffer_size=2000"]
    script.main([*base, "--timesteps", "300"])
    run_dir = tmp_path / "sac" / "seed_0"
    first = pd.read_csv(run_dir / "curve.csv")
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    # the final checkpoint and the one before it are kept
    assert state["num_timesteps"] == 300 and [p["num_timesteps"] for p in state["previous"]] == [200]

    # Cut off between 200 and 300 steps: no run.json, the final checkpoint never written.
    (run_dir / "run.json").unlink()
    (run_dir / "checkpoint" / "state.json").unlink()
    for step_dir in (run_dir / "checkpoint").glob("step_300*"):
        for f in step_dir.iterdir():
            f.unlink()
        step_dir.rmdir()
    capsys.readouterr()
    script.main([*base, "--timesteps", "300"])
    assert "sac seed 0: resuming from step_200 (200 steps)" in capsys.readouterr().out
    resumed = pd.read_csv(run_dir / "curve.csv")
    assert resumed["timesteps"].tolist() == [100, 200, 300]
    # the rows before the checkpoint come back as they were; the wall time goes on from the checkpoint's
    pd.testing.assert_frame_equal(resumed.iloc[:2], first.iloc[:2])
    assert resumed["wall_s"].iloc[2] >= resumed["wall_s"].iloc[1]
    record = json.loads((run_dir / "run.json").read_text())
    assert record["sessions"][-1]["from_timesteps"] == 200 and record["timesteps"] == 300

    # A larger budget continues from the final checkpoint; the earlier session stays in the record.
    capsys.readouterr()
    script.main([*base, "--timesteps", "400"])
    assert "sac seed 0: resuming from step_300 (300 steps)" in capsys.readouterr().out
    assert pd.read_csv(run_dir / "curve.csv")["timesteps"].tolist() == [100, 200, 300, 400]
    record = json.loads((run_dir / "run.json").read_text())
    assert [(s["from_timesteps"], s["to_timesteps"]) for s in record["sessions"]] == [(200, 300), (300, 400)]
    # a checkpoint beyond the budget asked for is an error, not a silent truncation
    (run_dir / "run.json").unlink()
    with pytest.raises(SystemExit, match="beyond --timesteps 300"):
        script.main([*base, "--timesteps", "300"])


def test_first_crossing_is_the_first_evaluation_at_or_above_the_threshold(script):
    frame = pd.DataFrame({"timesteps": [1000, 2000, 3000, 4000], "mean_return": [10.0, 1000.0, 400.0, 1000.0]})
    assert script.first_crossing(frame, 1000.0) == 2000
    assert script.first_crossing(frame, 400.0) == 2000 and script.first_crossing(frame, 5.0) == 1000
    assert script.first_crossing(frame, 1000.1) is None
