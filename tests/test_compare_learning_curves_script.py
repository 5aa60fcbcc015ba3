"""``benchmarks/compare_learning_curves.py``: the per-cell figures and the goal-approach rise rule."""

import pandas as pd
import pytest
from benchmark_scripts import load_benchmark


def curve(goal: list[float]) -> pd.DataFrame:
    steps = [10_000 * i for i in range(len(goal))]
    return pd.DataFrame(
        {
            "timesteps": steps,
            "fsr_head": [0.1 * i for i in range(len(goal))],
            "fsr_tail": 0.0,
            "fsr_all": [0.05 * i for i in range(len(goal))],
            "return_train": [float(i) for i in range(len(goal))],
            "reward_goal_approach_train": goal,
        }
    )


def test_a_rise_needs_three_records_in_a_row_above_the_level_within_the_step():
    bench = load_benchmark("compare_learning_curves")
    assert bench.first_rise(curve([0, 0.6, 0.1, 0.3, 0.3, 0.3, 0.0]), 60_000) == 30_000
    assert bench.first_rise(curve([0, 0.6, 0.6, 0.1, 0.3, 0.3]), 50_000) is None  # a single spike, then cut off
    assert bench.first_rise(curve([0, 0.3, 0.3, 0.3]), 20_000) is None  # the third record lies past the step


def test_cell_figures_at_the_step_and_over_the_records(tmp_path):
    bench = load_benchmark("compare_learning_curves")
    cell = tmp_path / "mbpo" / "seed_3"
    cell.mkdir(parents=True)
    curve([0.0, -1.0, 1.0, 0.5]).to_csv(cell / "learning_curve.csv", index=False)
    got = bench.cell_figures(cell, 20_000)
    assert got["seed"] == 3 and got["records"] == 2
    assert got["fsr_head"] == pytest.approx(0.2) and got["goal"] == 1.0
    assert got["mean_return"] == pytest.approx(1.5) and got["mean_goal"] == pytest.approx(0.0)
    with pytest.raises(SystemExit, match="no record at step 25000"):
        bench.cell_figures(cell, 25_000)
