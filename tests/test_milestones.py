"""The report's milestones (``sb3_causaldyna.experiments.milestones``): FSR marks, the goal-approach rise, session speeds."""

import json

import pandas as pd
from test_report import section, unbalanced_cells, write_folder

from sb3_causaldyna.experiments import build_report
from sb3_causaldyna.experiments.milestones import cell_wall_time, first_reaching, first_rise, session_speeds


def curve(fsr, goal):
    steps = [10_000 * i for i in range(len(fsr))]
    return pd.DataFrame({"timesteps": steps, "fsr_all": fsr, "reward_goal_approach_train": goal})


def test_first_reaching_is_the_first_evaluation_at_or_above_the_mark():
    c = curve([0.0, 0.3, 0.5, 0.2, 0.9], [0] * 5)
    assert first_reaching(c, "fsr_all", 0.5) == 20_000  # at the mark counts
    assert first_reaching(c, "fsr_all", 0.8) == 40_000
    assert first_reaching(c, "fsr_all", 0.95) is None
    assert first_reaching(c, "fsr_tail", 0.5) is None  # no such column
    assert first_reaching(c.iloc[::-1], "fsr_all", 0.5) == 20_000  # by step, whatever the row order


def test_the_goal_approach_rises_at_three_evaluations_in_a_row_above_the_level():
    assert first_rise(curve([0] * 7, [0, 0.6, 0.1, 0.3, 0.3, 0.3, 0.0])) == 30_000
    assert first_rise(curve([0] * 6, [0, 0.6, 0.6, 0.1, 0.3, 0.3])) is None  # one spike, then two: not three
    assert first_rise(curve([0] * 6, [0, 0.3, 0.3, 0.3, 0, 0]), step=20_000) is None  # the third lies past the step
    assert first_rise(curve([0] * 4, [0, 0.25, 0.25, 0.25])) is None  # above, not at
    assert first_rise(pd.DataFrame({"timesteps": [0, 1, 2]})) is None  # a task without the term


def test_session_speeds_from_end_records_and_from_the_next_sessions_start():
    result = {
        "wall_time_s": 3000.0,
        "sessions": [
            {"from_timesteps": 0},  # died with its process, before sessions recorded the cell's wall time: left out
            {"from_timesteps": 95_000, "to_timesteps": 160_000, "wall_time_s": 5200.0, "cpu_capability": "AVX512"},
            # died with its process: timed by the next session's start
            {"from_timesteps": 160_000, "cell_wall_time_s_at_start": 1000.0, "execution": {"matmul_backend": "default"}},
            {"from_timesteps": 170_000, "cell_wall_time_s_at_start": 1500.0, "execution": {"matmul_backend": "onednn"}},
        ],
    }
    speeds = session_speeds(result)
    assert [(r["from_timesteps"], r["to_timesteps"]) for r in speeds] == [(95_000, 160_000), (160_000, 170_000)]
    assert speeds[0]["s_per_10k"] == 800.0 and speeds[1]["s_per_10k"] == 500.0
    assert speeds[1]["execution"] == {"matmul_backend": "default"}  # the session's own settings
    assert cell_wall_time(result) == (160_000, 3000.0)  # the last end record's step, with the cell's wall time
    assert cell_wall_time({"sessions": [{"from_timesteps": 0}]}) == (None, None)


def test_the_report_lists_every_cells_milestones_finished_or_running(tmp_path):
    out = write_folder(
        tmp_path / "exp", "unbalanced", "PushingMassUnbalanced-v0", (0.015, 0.045), unbalanced_cells([0.9], [0.85])
    )
    running = out / "mbpo" / "seed_1"
    running.mkdir(parents=True)
    curve([0.0, 0.2, 0.6, 0.4], [0.0, 0.4, 0.5, 0.3]).to_csv(running / "learning_curve.csv", index=False)
    sessions = [
        {"from_timesteps": 0, "to_timesteps": 20_000, "wall_time_s": 1600.0, "cpu_capability": "AVX512",
         "execution": {"matmul_backend": "default"}},
        {"from_timesteps": 20_000, "cell_wall_time_s_at_start": 1600.0, "cpu_capability": "AVX512",
         "execution": {"matmul_backend": "onednn"}},
    ]  # fmt: skip
    record = {
        "status": "running",
        "num_timesteps": 20_000,
        "total_timesteps": 600_000,
        "wall_time_s": 1600.0,
        "sessions": sessions,
    }
    (running / "result.json").write_text(json.dumps(record))
    (running / "checkpoint").mkdir()  # the run folder's latest checkpoint times the running session
    (running / "checkpoint" / "state.json").write_text(json.dumps({"num_timesteps": 30_000, "wall_time_s": 2100.0}))
    milestones = section(build_report(out).read_text(), "Milestones")
    rows = {
        line.split(" | ")[0].strip("| "): line for line in milestones.splitlines() if line.startswith("| ") and "/seed_" in line
    }
    assert set(rows) == {"causaldyna/seed_0", "mbpo/seed_0", "mbpo/seed_1"}
    # the synthetic finished cells' curves end at their AUCRatio column value (0.45 and 0.425): no mark reached
    assert "| finished | 3,000 | not reached | not reached |" in rows["causaldyna/seed_0"]
    assert rows["mbpo/seed_1"].startswith(
        "| mbpo/seed_1 | running | 30,000 | 20,000 | not reached | 10,000 | 700 s (2,100 s for 30,000 steps) | "
        "0-20,000: 800 s (AVX512, matmul_backend=default); "
        "20,000-30,000: 500 s (AVX512, matmul_backend=onednn, to its latest checkpoint) |"
    )
    assert "`fsr_all` >= 0.5 first at" in milestones and "goal approach rises at" in milestones


def test_the_running_session_is_timed_to_the_cells_latest_checkpoint():
    """A running (or cut off) last session has no end record and no next session: the latest checkpoint times it."""
    result = {
        "wall_time_s": 1600.0,
        "sessions": [
            {"from_timesteps": 0, "to_timesteps": 20_000, "wall_time_s": 1600.0},
            {"from_timesteps": 20_000, "cell_wall_time_s_at_start": 1600.0, "execution": {"matmul_backend": "onednn"}},
        ],
    }
    checkpoint = {"num_timesteps": 50_000, "wall_time_s": 3700.0, "saved_at": "2026-12-24T16:33:25"}
    speeds = session_speeds(result, checkpoint)
    assert [(r["from_timesteps"], r["to_timesteps"], r["to_checkpoint"]) for r in speeds] == [
        (0, 20_000, False),
        (20_000, 50_000, True),
    ]
    assert speeds[1]["s_per_10k"] == 700.0
    assert cell_wall_time(result, checkpoint) == (50_000, 3700.0)
    # without it, or with one taken when the session started (nothing kept since), the session is left out
    assert len(session_speeds(result)) == len(session_speeds(result, {"num_timesteps": 20_000, "wall_time_s": 1600.0})) == 1
    assert cell_wall_time(result, {"num_timesteps": 20_000, "wall_time_s": 1600.0}) == (20_000, 1600.0)
