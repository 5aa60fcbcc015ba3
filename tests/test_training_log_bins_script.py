"""``benchmarks/training_log_bins.py``: training logs stitched across resumed sessions, averaged per bin of steps."""

import json

import numpy as np
import pandas as pd
import pytest
from benchmark_scripts import load_benchmark


def write_session(cell, k, steps, success, extra=None):
    folder = cell / "logs" / f"session_{k}"
    folder.mkdir(parents=True)
    columns = {"time/total_timesteps": steps, "rollout/success_rate": success, **(extra or {})}
    pd.DataFrame(columns).to_csv(folder / "progress.csv", index=False)


def resumed_cell(tmp_path):
    """Session 0 logs to 5,000 steps but was checkpointed at 3,000; session 1 resumed there and redid 4,000-5,000;
    session 10 (ordered after 9, not after 1) resumed at 7,000 and is not listed in result.json."""
    cell = tmp_path / "mbpo" / "seed_0"
    write_session(cell, 0, [1000, 2000, 3000, 4000, 5000], [0.0, 0.0, 0.1, 0.9, 0.9], {"model/holdout_mse": [1, 1, 1, 1, 1]})
    write_session(cell, 1, [4000, 5000, 6000, 7000, 8000], [0.2, 0.3, 0.4, 0.9, 0.9])
    write_session(cell, 10, [7500, 9000], [0.5, 0.6])
    sessions = [{"from_timesteps": 0}, {"from_timesteps": 3000}]
    (cell / "result.json").write_text(json.dumps({"status": "running", "sessions": sessions}))
    return cell


def test_stitch_drops_the_steps_a_resumed_session_redid(tmp_path):
    bench = load_benchmark("training_log_bins")
    log = bench.stitch(resumed_cell(tmp_path))
    # session 0 to its checkpoint at 3,000, session 1 to session 10's first logged step, then session 10
    assert log["time/total_timesteps"].tolist() == [1000, 2000, 3000, 4000, 5000, 6000, 7000, 7500, 9000]
    assert log["session"].tolist() == [0, 0, 0, 1, 1, 1, 1, 10, 10]
    assert log["rollout/success_rate"].tolist() == [0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.9, 0.5, 0.6]
    # a session that logged no row bounds no other: SB3 leaves 0 bytes when cut off before its first dump
    write_session(tmp_path / "mbpo" / "seed_0", 5, [], [])
    assert bench.stitch(tmp_path / "mbpo" / "seed_0").equals(log)
    (tmp_path / "mbpo" / "seed_0" / "logs" / "session_6").mkdir()
    (tmp_path / "mbpo" / "seed_0" / "logs" / "session_6" / "progress.csv").write_bytes(b"")
    assert bench.stitch(tmp_path / "mbpo" / "seed_0").equals(log)


def test_a_cell_whose_sessions_logged_nothing_gives_empty_bins(tmp_path):
    bench = load_benchmark("training_log_bins")
    cell = tmp_path / "mbpo" / "seed_0"
    (cell / "logs" / "session_0").mkdir(parents=True)
    (cell / "logs" / "session_0" / "progress.csv").write_bytes(b"")
    write_session(cell, 1, [], [])
    log = bench.stitch(cell)
    assert len(log) == 0 and {"time/total_timesteps", "session"} <= set(log.columns)
    table = bench.bins(log, 20_000, ("rollout/success_rate",))
    assert len(table) == 0 and list(table.columns) == ["bin_start", "bin_end", "rows", "rollout/success_rate"]


def test_bins_average_each_column_and_leave_a_column_never_logged_empty(tmp_path):
    bench = load_benchmark("training_log_bins")
    log = bench.stitch(resumed_cell(tmp_path))
    table = bench.bins(log, 5000, ("rollout/success_rate", "model/holdout_mse", "model/absent"))
    assert table["bin_start"].tolist() == [0, 5000]
    assert table["rows"].tolist() == [4, 5]
    np.testing.assert_allclose(table["rollout/success_rate"], [0.3 / 4, (0.3 + 0.4 + 0.9 + 0.5 + 0.6) / 5])
    # session 0 logged the holdout error; its rows past 3,000 were dropped, session 1 never logged it
    np.testing.assert_allclose(table["model/holdout_mse"], [1.0, np.nan])
    assert table["model/absent"].isna().all()


def test_cli_writes_csv_and_markdown_with_its_command_and_refuses_bad_input(tmp_path, capsys):
    bench = load_benchmark("training_log_bins")
    cell = resumed_cell(tmp_path)
    out = tmp_path / "out" / "bins"
    assert bench.main(["--cell", str(cell), "--bin", "5000", "--out", str(out)]) == 0
    frame = pd.read_csv(out.with_suffix(".csv"))
    assert frame["rows"].tolist() == [4, 5] and set(frame["cell"]) == {cell.as_posix()}
    text = out.with_suffix(".md").read_text()
    assert f"python benchmarks/training_log_bins.py --cell {cell} --bin 5000 --out {out}" in text
    assert "| 5,000-10,000 | 5 | 0.54 |" in text
    with pytest.raises(SystemExit):
        bench.main(["--cell", str(cell), "--bin", "0", "--out", str(out)])
    assert "--bin must be at least 1 env step, got 0" in capsys.readouterr().err
    empty = tmp_path / "sac" / "seed_0"
    empty.mkdir(parents=True)
    with pytest.raises(SystemExit, match="no logs/session_<k>/progress.csv"):
        bench.main(["--cell", str(empty), "--out", str(out)])
