"""``causaldyna-experiment export``: an experiment's records copied out of its run folder, the report rebuilt there."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from test_report import ood_cells, unbalanced_cells, write_folder

from sb3_causaldyna.experiments import build_report
from sb3_causaldyna.experiments.control import RunnerError
from sb3_causaldyna.experiments.export import CELL_RECORDS, export_experiment
from sb3_causaldyna.experiments.runner import main


def run_folder(tmp_path):
    """A finished OOD folder as a run leaves it: records, plus checkpoints, SB3 logs and a model-error table."""
    out = write_folder(
        tmp_path / "runs" / "exp", "ood", "PuckMass-v0", (0.015, 0.045), ood_cells(3, [0.9, 0.8, 0.7], [0.1, 0.2, 0.3])
    )
    for cell in out.glob("*/seed_*"):
        (cell / "config.json").write_text(json.dumps({"algo": cell.parent.name}))
        (cell / "checkpoint").mkdir()
        (cell / "checkpoint" / "model.zip").write_bytes(b"\0" * 1000)
        (cell / "logs" / "session_0").mkdir(parents=True)
        (cell / "logs" / "session_0" / "progress.csv").write_text("time/total_timesteps\n1\n")
    (out / "model_error_by_property.md").write_text("| value | error |\n")
    return out


def test_export_copies_the_records_only_and_rebuilds_the_same_report(tmp_path):
    source = run_folder(tmp_path)
    destination = tmp_path / "repo" / "results" / "exp"
    summary = export_experiment(source, destination)
    copied = sorted(p.relative_to(destination).as_posix() for p in destination.rglob("*") if p.is_file())
    cells = [f"{algo}/seed_{seed}" for algo in ("causaldyna", "mbpo") for seed in range(3)]
    records = sorted(f"{c}/{name}" for c in cells for name in CELL_RECORDS)
    assert (summary.files, summary.cells) == (len(records) + 2, 6)
    # no checkpoint, no log; the report and its plots are the destination's own
    assert [p for p in copied if p not in records and p not in ("experiment.json", "model_error_by_property.md")] == [
        "fsr_sweep.png",
        "learning_curves.png",
        "report.md",
    ]
    for name in records + ["experiment.json"]:
        assert (destination / name).read_bytes() == (source / name).read_bytes(), name
    assert not (source / "report.md").exists(), "export writes nothing into the source"
    assert summary.report == destination / "report.md"
    assert destination.joinpath("report.md").read_text() == build_report(source).read_text()


def test_export_records_the_latest_checkpoints_step_and_wall_time_not_the_checkpoint(tmp_path):
    source = run_folder(tmp_path)
    cell = source / "mbpo" / "seed_0"
    state = {"num_timesteps": 3000, "wall_time_s": 90.5, "saved_at": "2026-12-24T16:33:25", "directory": "step_3000"}
    (cell / "checkpoint" / "state.json").write_text(json.dumps(state))
    destination = tmp_path / "copy"
    summary = export_experiment(source, destination)
    copied = json.loads((destination / "mbpo" / "seed_0" / "last_checkpoint.json").read_text())
    assert copied == {"num_timesteps": 3000, "wall_time_s": 90.5, "saved_at": "2026-12-24T16:33:25"}
    assert not (destination / "mbpo" / "seed_0" / "checkpoint").exists()
    assert not (destination / "mbpo" / "seed_1" / "last_checkpoint.json").exists()  # no state.json there
    assert summary.files == 6 * len(CELL_RECORDS) + 2 + 1
    # the copy's report reads it as the run folder's reads the checkpoint
    assert destination.joinpath("report.md").read_text() == build_report(source).read_text()


def test_export_again_updates_the_copy_and_removes_nothing(tmp_path):
    """The workflow of a long run: export as the curves grow, commit, export again."""
    source = write_folder(tmp_path / "run", "unbalanced", "PuckMassUnbalanced-v0", (0.01, 0.05), unbalanced_cells([0.5], [0.4]))
    running = source / "sac" / "seed_0"
    running.mkdir(parents=True)
    pd.DataFrame({"timesteps": [0, 1000], "fsr_train": [0.0, 0.25]}).to_csv(running / "learning_curve.csv", index=False)
    (running / "result.json").write_text(json.dumps({"status": "running", "num_timesteps": 0, "total_timesteps": 3000}))
    destination = tmp_path / "copy"
    export_experiment(source, destination)
    assert (
        "- sac/seed_0: running (as last recorded), its current session from step 0; evaluated to 1,000 of 3,000 steps"
        in (destination / "report.md").read_text()
    )
    (destination / "NOTES.md").write_text("kept\n")
    pd.DataFrame({"timesteps": [0, 1000, 2000], "fsr_train": [0.0, 0.25, 0.5]}).to_csv(
        running / "learning_curve.csv", index=False
    )
    export_experiment(source, destination)
    assert len(pd.read_csv(destination / "sac" / "seed_0" / "learning_curve.csv")) == 3
    assert "evaluated to 2,000 of 3,000 steps" in (destination / "report.md").read_text()
    assert (destination / "NOTES.md").read_text() == "kept\n"


@pytest.mark.parametrize(
    "case, expected",
    [
        ("inside", "overlap: give a folder outside the experiment folder"),
        ("source-inside", "overlap"),
        ("other-experiment", "holds a 'unbalanced' experiment (protocol), not the source's 'ood'"),
        ("other-run", "holds another 'ood' experiment on 'PuckMass-v0' (its first invocation differs"),
        ("foreign", "is neither empty nor an experiment folder"),
        ("run-folder", "is a folder an experiment runs in"),
        ("file", "is a file, not a folder"),
        ("not-experiment", "is not an experiment folder (it has no experiment.json)"),
        ("restarted-cell", "holds another start of mbpo/seed_1 (its first session started at another time"),
        ("unreadable-copy", "--to"),
        ("unreadable-source", "--out"),
    ],
)
def test_export_refuses_with_one_line_and_writes_nothing(tmp_path, capsys, case, expected):
    source = run_folder(tmp_path)
    destination = {
        "inside": source / "copy",
        "source-inside": source.parent,
        "other-experiment": write_folder(
            tmp_path / "other", "unbalanced", "PuckMassUnbalanced-v0", (0.01, 0.05), unbalanced_cells([0.5], [0.4])
        ),
        "other-run": tmp_path / "other-run",
        "foreign": tmp_path / "foreign",
        "run-folder": tmp_path / "run-copy",
        "file": tmp_path / "a-file",
        "not-experiment": tmp_path / "fresh",
        "restarted-cell": tmp_path / "earlier-export",
        "unreadable-copy": tmp_path / "half-written",
        "unreadable-source": tmp_path / "fresh",
    }[case]
    if case == "other-run":
        other = json.loads((source / "experiment.json").read_text())
        destination.mkdir()
        (destination / "experiment.json").write_text(json.dumps({**other, "invocations": [{"command": "another run"}]}))
    if case == "foreign":
        destination.mkdir()
        (destination / "paper.txt").write_text("x")
    if case == "run-folder":
        export_experiment(source, destination, report=False)
        (destination / "sac" / "seed_0" / "checkpoint").mkdir(parents=True)
    if case == "file":
        destination.write_text("x")
    if case == "not-experiment":
        (source / "experiment.json").unlink()
    if case == "restarted-cell":
        # the cell was restarted from step 0 in a rebuilt run folder after the copy was made
        for folder, started in ((source, "2026-12-19T18:40:00"), (destination, "2026-12-15T21:14:56")):
            if folder == destination:
                export_experiment(source, destination, report=False)
            result = folder / "mbpo" / "seed_1" / "result.json"
            result.write_text(json.dumps({**json.loads(result.read_text()), "sessions": [{"started": started}]}))
    if case == "unreadable-copy":
        destination.mkdir()
        (destination / "experiment.json").write_text('{"protocol": ')
    if case == "unreadable-source":
        (source / "experiment.json").write_text('{"protocol": ')
    if case.startswith("unreadable"):
        expected += " " + str(destination if case == "unreadable-copy" else source) + ": experiment.json is unreadable ("
    before = sorted(p for p in tmp_path.rglob("*"))
    assert main(["export", "--out", str(source), "--to", str(destination)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and "causaldyna-experiment: error:" in err
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_export_with_logs_adds_each_sessions_progress_csv(tmp_path):
    source = run_folder(tmp_path)
    (source / "mbpo" / "seed_0" / "logs" / "session_1").mkdir()
    (source / "mbpo" / "seed_0" / "logs" / "session_1" / "progress.csv").write_text("time/total_timesteps\n2\n")
    summary = export_experiment(source, tmp_path / "copy", report=False, with_logs=True)
    logs = sorted(p.relative_to(tmp_path / "copy").as_posix() for p in (tmp_path / "copy").glob("*/seed_*/logs/*/*"))
    assert logs == sorted(
        [f"{a}/seed_{s}/logs/session_0/progress.csv" for a in ("causaldyna", "mbpo") for s in range(3)]
        + ["mbpo/seed_0/logs/session_1/progress.csv"]
    )
    assert summary.files == 26 + 7
    assert (tmp_path / "copy" / "mbpo" / "seed_0" / "logs" / "session_1" / "progress.csv").read_text().endswith("2\n")


def test_export_cli_prints_what_it_copied(tmp_path, capsys):
    source = run_folder(tmp_path)
    assert main(["export", "-f", str(source), "--to", str(tmp_path / "copy"), "--no-report"]) == 0
    out = capsys.readouterr().out
    assert f"copied 26 files of 6 cells from {source} to {tmp_path / 'copy'}" in out
    assert "report:" not in out and not (tmp_path / "copy" / "report.md").exists()


def test_export_accepts_a_copy_of_the_same_start_of_each_cell(tmp_path):
    """A resumed cell keeps its first session: a copy made before the resume is updated, not refused."""
    source = run_folder(tmp_path)
    result_path = source / "mbpo" / "seed_1" / "result.json"
    result = json.loads(result_path.read_text())
    first = {"started": "2026-12-19T18:40:00", "from_timesteps": 0}
    result_path.write_text(json.dumps({**result, "sessions": [first]}))
    destination = tmp_path / "copy"
    export_experiment(source, destination, report=False)
    result_path.write_text(json.dumps({**result, "sessions": [first, {"started": "2026-12-20T09:00:00", "from_timesteps": 61}]}))
    export_experiment(source, destination, report=False)
    assert len(json.loads((destination / "mbpo" / "seed_1" / "result.json").read_text())["sessions"]) == 2


def test_export_carries_the_notes_and_keeps_the_copys_own(tmp_path):
    """A run's history that no record holds (a lost folder, a restart) is written by hand in ``notes.md``: it travels
    with the records, and a note kept only in the committed copy survives later exports."""
    source = run_folder(tmp_path)
    destination = tmp_path / "copy"
    export_experiment(source, destination)
    assert not (destination / "notes.md").exists() and "## Notes" not in (destination / "report.md").read_text()
    # kept in the copy only (the run folder was lost and restarted; the note belongs with the committed records)
    (destination / "notes.md").write_text("The first start was lost at 410k; its records are in `exp-first-start/`.\n")
    export_experiment(source, destination)
    report = (destination / "report.md").read_text()
    assert "## Notes" in report and "The first start was lost at 410k; its records are in `exp-first-start/`." in report
    # written in the run folder, it is copied over the copy's
    (source / "notes.md").write_text("Restarted from step 0 on a new machine.\n")
    summary = export_experiment(source, destination)
    assert summary.files == 6 * len(CELL_RECORDS) + 3
    assert (destination / "notes.md").read_text() == "Restarted from step 0 on a new machine.\n"
    assert "Restarted from step 0 on a new machine." in (destination / "report.md").read_text()
    # a new copy may hold its notes before the first export; anything else there is still refused
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "notes.md").write_text("Second start.\n")
    (source / "notes.md").unlink()
    export_experiment(source, fresh)
    assert "Second start." in (fresh / "report.md").read_text()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.md").write_text("x\n")
    (other / "stray.txt").write_text("x\n")
    with pytest.raises(RunnerError, match="neither empty nor an experiment folder"):
        export_experiment(source, other)
