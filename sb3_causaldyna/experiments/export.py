"""``causaldyna-experiment export``: copy an experiment's records, not its checkpoints, into another folder.

Long experiments run in a folder outside the repository (a fresh checkout must not remove their checkpoints),
while their curves are committed as they grow. ``export`` copies what a report is built from -- the
experiment's ``experiment.json``, each cell's ``config.json``, ``result.json``, ``learning_curve.csv`` and
``sweep.csv``, its latest checkpoint's step and wall time (``last_checkpoint.json``, which times a running
session), the folder's ``model-error`` tables and hand-written ``notes.md`` -- and rebuilds the report in the copy. It leaves out
the checkpoints (models, replay buffers: hundreds of MB per cell) and, unless asked (``--with-logs``), the SB3
logs. It reads the source without taking its lock (every record is written atomically, so a running experiment
can be exported at any time: each record copied is one complete version of it; a log, appended line by line,
may end one line short) and never deletes anything in the destination.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from sb3_causaldyna.common.atomic import atomic_path
from sb3_causaldyna.experiments.analysis import MODEL_ERROR_FILE
from sb3_causaldyna.experiments.control import RunnerError
from sb3_causaldyna.experiments.milestones import LAST_CHECKPOINT_FILE, latest_checkpoint
from sb3_causaldyna.experiments.records import read_experiment_record, read_json
from sb3_causaldyna.experiments.report import NOTES_FILE, build_report

#: Files of the experiment folder itself that are records (the hand-written notes among them).
EXPERIMENT_RECORDS = ("experiment.json", f"{MODEL_ERROR_FILE}.csv", f"{MODEL_ERROR_FILE}.md", NOTES_FILE)
#: Files of a cell folder (``<method>/seed_<n>``) that are records.
CELL_RECORDS = ("config.json", "result.json", "learning_curve.csv", "sweep.csv")
#: The SB3 logger's CSV of each session of a cell (``--with-logs``): losses, entropy coefficient, model fits, training return.
CELL_LOGS = "logs/session_*/progress.csv"


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_experiment` copied.

    :param files: files copied.
    :param cells: cell folders (``<method>/seed_<n>``) with at least one record copied.
    :param report: the report written in the destination (``None`` with ``report=False``).
    """

    files: int
    cells: int
    report: Path | None


def _check_destination(source: Path, destination: Path, record: dict) -> None:
    """Refuse a destination inside the source (or the source inside it), a file, a run folder or another experiment's copy."""
    src, dst = source.resolve(), destination.resolve()
    if dst == src or src in dst.parents or dst in src.parents:
        raise RunnerError(f"--to {destination} and --out {source} overlap: give a folder outside the experiment folder")
    previous = read_experiment_record(destination, "--to")  # refuses a file
    # a new folder may hold the hand-written notes alone (written before the first export of a restarted run)
    if previous is None and (not destination.is_dir() or all(p.name == NOTES_FILE for p in destination.iterdir())):
        return
    if previous is None:
        raise RunnerError(
            f"--to {destination} is neither empty nor an experiment folder (no experiment.json): give a new or empty folder, "
            "or an earlier export of the same experiment"
        )
    for key in ("protocol", "env_id"):
        if previous.get(key) != record.get(key):
            raise RunnerError(
                f"--to {destination} holds a {previous.get(key)!r} experiment ({key}), not the source's {record.get(key)!r}; "
                "give another --to"
            )
    if previous.get("invocations", [])[:1] != record.get("invocations", [])[:1]:
        # same protocol and env, but another run of it (e.g. an earlier, smaller budget): mixing their cells would mislead
        raise RunnerError(
            f"--to {destination} holds another {record.get('protocol')!r} experiment on {record.get('env_id')!r} "
            "(its first invocation differs from the source's); give another --to"
        )
    starts = {name: (_first_session(source / name), _first_session(destination / name)) for name in _cell_names(source)}
    restarted = [name for name, (here, there) in starts.items() if here and there and here != there]
    if restarted:
        # the copy holds another start of these cells (e.g. one lost with its machine and restarted from step 0):
        # overwriting some of its files and keeping the others (a sweep, later sessions' logs) would mix two runs
        raise RunnerError(
            f"--to {destination} holds another start of {', '.join(restarted)} (its first session started at another time "
            "than the source's): remove those cell folders from --to (a committed copy stays in git history) or give another --to"
        )
    if any(destination.glob("*/seed_*/checkpoint")) or (destination / ".lock").exists():
        # a folder a runner writes into: its records are the run's own, an export must not overwrite them
        raise RunnerError(
            f"--to {destination} is a folder an experiment runs in (it has checkpoints or a lock); give another --to"
        )


def _cell_names(folder: Path) -> list[str]:
    """The cell folders (``<method>/seed_<n>``) of an experiment folder, as relative POSIX paths."""
    return sorted(c.relative_to(folder).as_posix() for c in folder.glob("*/seed_*") if c.is_dir())


def _first_session(cell: Path) -> str | None:
    """When the first session of a cell started (``result.json``); ``None`` when that is not recorded or readable."""
    try:
        result = read_json(cell / "result.json")
    except ValueError:
        return None
    sessions = (result or {}).get("sessions") or [{}]
    return sessions[0].get("started")


def _copy(src: Path, dst: Path) -> None:
    """Copy one file atomically (a temporary file beside ``dst``, then ``os.replace``), keeping its modification time."""
    with atomic_path(dst, durable=False) as tmp:
        shutil.copy2(src, tmp)


def export_experiment(
    source: str | os.PathLike, destination: str | os.PathLike, report: bool = True, with_logs: bool = False
) -> ExportSummary:
    """Copy the records of experiment folder ``source`` into ``destination`` and rebuild the report there.

    :param source: an experiment folder (it holds ``experiment.json``), finished or running.
    :param destination: a new or empty folder, or an earlier export of the same experiment (same protocol and env),
        outside ``source``; files already there are overwritten by the source's versions, none is removed.
    :param report: rebuild ``report.md`` and the plots in ``destination``.
    :param with_logs: also copy each cell's SB3 ``progress.csv`` of every session (:data:`CELL_LOGS`; a few hundred kB
        per cell), the training diagnostics that the records do not hold.
    :return: how many files and cells were copied, and the report's path.
    :raises RunnerError: if ``source`` is not an experiment folder or ``destination`` is refused (the message says why);
        nothing is written then.
    """
    source, destination = Path(source), Path(destination)
    if not source.is_dir():
        raise RunnerError(f"--out {source} is not a folder")
    record = read_experiment_record(source, "--out")
    if record is None:
        raise RunnerError(f"--out {source} is not an experiment folder (it has no experiment.json)")
    _check_destination(source, destination, record)
    files = [source / name for name in EXPERIMENT_RECORDS if (source / name).is_file()]
    cells = [source / name for name in _cell_names(source)]
    cell_files = [c / name for c in cells for name in CELL_RECORDS if (c / name).is_file()]
    logs = sorted(p for c in cells for p in c.glob(CELL_LOGS) if p.is_file()) if with_logs else []
    for path in files + cell_files + logs:
        _copy(path, destination / path.relative_to(source))
    # The latest checkpoint's step and wall time (not the checkpoint): the report times the running session by it.
    states = {c: latest_checkpoint(c) for c in cells if (c / "checkpoint").is_dir()}
    states = {c: state for c, state in states.items() if state is not None}
    for cell, state in states.items():
        with atomic_path(destination / cell.relative_to(source) / LAST_CHECKPOINT_FILE, durable=False) as tmp:
            Path(tmp).write_text(json.dumps(state, indent=2) + "\n")
    copied_cells = {path.parent for path in cell_files}
    path = build_report(destination) if report else None
    n_files = len(files) + len(cell_files) + len(logs) + len(states)
    return ExportSummary(files=n_files, cells=len(copied_cells), report=path)
