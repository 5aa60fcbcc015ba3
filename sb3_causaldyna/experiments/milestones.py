"""When a cell's learning curve reaches its marks, and how fast its sessions ran: the report's milestones.

For every cell of an experiment folder, finished or still running (a long run's report shows them as they come):

- the first evaluation at which the curve's FSR (the protocol's learning column: all values equally weighted in
  the unbalanced protocol, the training distribution in the out-of-distribution one) reaches each of
  :data:`FSR_LEVELS`;
- the first evaluation at which the goal-approach reward term **rises**: its episode sum above
  :data:`RISE_LEVEL` there and at the next two evaluations (the rule issue 33 fixed before its 150k records came
  in: a pushing policy's sum is several times that; single noisy records reach ~0.6);
- the wall time per 10k env steps, of the cell and of each session (a session's CPU kernel level and
  execution settings beside it: a cell may span machines and matrix libraries).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

#: The FSR marks of the report: the first evaluation at or above each.
FSR_LEVELS = (0.5, 0.8)
#: The goal-approach episode sum a rise must exceed at three evaluations in a row.
RISE_LEVEL = 0.25
#: The learning-curve column of the goal-approach term on the training distribution (the TriFinger pushing tasks).
GOAL_APPROACH = "reward_goal_approach_train"


def first_reaching(curve: pd.DataFrame, column: str, level: float) -> int | None:
    """The step of the first evaluation whose ``column`` is at least ``level`` (None if none is, or no such column)."""
    if column not in curve:
        return None
    rows = curve.sort_values("timesteps")
    hit = rows[rows[column] >= level]
    return None if hit.empty else int(hit["timesteps"].iloc[0])


def first_rise(
    curve: pd.DataFrame, step: int | None = None, level: float = RISE_LEVEL, column: str = GOAL_APPROACH
) -> int | None:
    """The first evaluation's step whose ``column`` is above ``level`` there and at the next two evaluations, all at
    most ``step`` (None: all evaluations); None if there is none, or no such column."""
    if column not in curve:
        return None
    rows = curve.sort_values("timesteps")
    if step is not None:
        rows = rows[rows["timesteps"] <= step]
    rows = rows.reset_index(drop=True)
    values = rows[column].to_numpy()
    for i in range(len(values) - 2):
        if (values[i : i + 3] > level).all():
            return int(rows["timesteps"][i])
    return None


#: What a cell's latest checkpoint record holds for the report (from ``checkpoint/state.json``; an export copies
#: these keys into the cell's :data:`LAST_CHECKPOINT_FILE`, without the checkpoint).
LAST_CHECKPOINT_KEYS = ("num_timesteps", "wall_time_s", "saved_at")
#: The latest checkpoint's record in an exported cell folder (which has no checkpoint).
LAST_CHECKPOINT_FILE = "last_checkpoint.json"


def latest_checkpoint(cell_dir: str | Path) -> dict[str, Any] | None:
    """A cell's latest checkpoint record (:data:`LAST_CHECKPOINT_KEYS`): from ``checkpoint/state.json`` in a run
    folder, from :data:`LAST_CHECKPOINT_FILE` in an export; ``None`` without either (or unreadable: it only
    times the running session)."""
    cell_dir = Path(cell_dir)
    for path in (cell_dir / "checkpoint" / "state.json", cell_dir / LAST_CHECKPOINT_FILE):
        try:
            state = json.loads(path.read_text()) if path.is_file() else None
        except (OSError, ValueError):
            state = None
        if isinstance(state, dict) and state.get("num_timesteps") is not None:
            return {key: state[key] for key in LAST_CHECKPOINT_KEYS if key in state}
    return None


def session_speeds(result: Mapping[str, Any], checkpoint: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
    """Per session of a cell's ``result.json`` whose kept work is known: its steps, wall time and seconds per 10k
    env steps, with its CPU kernel level and execution settings.

    A session that ended (finished, or stopped with a checkpoint) records its steps and wall time; one that died
    with its process (no end record) is timed by the cell's wall time at the next session's start, where both
    sessions record it (``cell_wall_time_s_at_start``); the last one, running or cut off, by the cell's latest
    checkpoint (``checkpoint``: its ``num_timesteps`` and ``wall_time_s``), marked ``to_checkpoint``. Work after a
    session's last checkpoint, redone by the next, counts for neither; a finished session's wall time includes the
    final sweep.

    :param result: the cell's ``result.json``.
    :param checkpoint: the cell's latest checkpoint record (:data:`LAST_CHECKPOINT_KEYS` of its
        ``checkpoint/state.json``), or ``None``.
    """
    sessions = list(result.get("sessions") or [])
    rows = []
    for i, session in enumerate(sessions):
        start = session.get("from_timesteps")
        end, wall = session.get("to_timesteps"), session.get("wall_time_s")
        to_checkpoint = False
        if end is None or not wall:
            following = sessions[i + 1] if i + 1 < len(sessions) else None
            if "cell_wall_time_s_at_start" not in session:
                continue
            if following is not None:
                if "cell_wall_time_s_at_start" not in following:
                    continue
                end = following.get("from_timesteps")
                wall = following["cell_wall_time_s_at_start"] - session["cell_wall_time_s_at_start"]
            elif checkpoint is not None and checkpoint.get("wall_time_s") is not None:
                end, to_checkpoint = checkpoint.get("num_timesteps"), True
                wall = float(checkpoint["wall_time_s"]) - session["cell_wall_time_s_at_start"]
            else:
                continue
        if start is None or end is None or end <= start or wall <= 0:
            continue
        rows.append(
            {
                "from_timesteps": int(start),
                "to_timesteps": int(end),
                "wall_time_s": float(wall),
                "s_per_10k": 1e4 * float(wall) / (int(end) - int(start)),
                "cpu_capability": session.get("cpu_capability"),
                "execution": session.get("execution"),
                "to_checkpoint": to_checkpoint,
            }
        )
    return rows


def cell_wall_time(result: Mapping[str, Any], checkpoint: Mapping[str, Any] | None = None) -> tuple[int | None, float | None]:
    """``(steps, wall time in s)`` of a cell to its last checkpoint: the cell's latest checkpoint record
    (``checkpoint``) when it is beyond the last session's end, else the cell's wall time written when a session
    ended (``wall_time_s``) with the step the last session with an end record ended at."""
    ended = [s for s in result.get("sessions") or [] if s.get("to_timesteps") is not None]
    wall = result.get("wall_time_s")
    last_end = int(ended[-1]["to_timesteps"]) if ended and wall else None
    beyond = checkpoint is not None and checkpoint.get("wall_time_s") and checkpoint.get("num_timesteps")
    if beyond and (last_end is None or int(checkpoint["num_timesteps"]) > last_end):
        return int(checkpoint["num_timesteps"]), float(checkpoint["wall_time_s"])
    if last_end is None:
        return None, None
    return last_end, float(wall)


def _step(value: int | None) -> str:
    return "not reached" if value is None else f"{value:,}"


def _session_text(row: Mapping[str, Any]) -> str:
    where = [str(row["cpu_capability"])] if row.get("cpu_capability") else []
    where += [f"{key}={value}" for key, value in (row.get("execution") or {}).items()]
    if row.get("to_checkpoint"):
        where.append("to its latest checkpoint")
    return f"{row['from_timesteps']:,}-{row['to_timesteps']:,}: {row['s_per_10k']:,.0f} s" + (
        f" ({', '.join(where)})" if where else ""
    )


def milestones_section(cells: Sequence[Mapping[str, Any]], learning: str, title: str) -> list[str]:
    """The report's ``Milestones`` section: one row per cell with a learning curve (markdown lines; none without).

    :param cells: the folder's cells (:func:`~sb3_causaldyna.experiments.report.load_cells`).
    :param learning: the curve column of the FSR marks (the protocol's learning column).
    :param title: that column's title.
    """
    rows = [c for c in cells if c.get("curve") is not None and len(c["curve"])]
    if not rows:
        return []
    has_goal = any(GOAL_APPROACH in c["curve"] for c in rows)
    header = ["cell", "status", "evaluated to", *(f"`{learning}` >= {level:g} first at" for level in FSR_LEVELS)]
    if has_goal:
        header.append("goal approach rises at")
    header += ["wall time per 10k env steps", "by session (steps: s per 10k)"]
    lines = [
        "## Milestones",
        "",
        f"Every cell, finished or not. The first evaluation at which the FSR on the {title} (`{learning}`) reaches each mark"
        + (
            f"; the first at which the goal-approach term's episode sum rises (above {RISE_LEVEL:g} there and at the next "
            "two evaluations: a pushing policy's sum is several times that)"
            if has_goal
            else ""
        )
        + "; the cell's wall time per 10k env steps (to its last checkpoint) and each session's, with the session's "
        "CPU kernel level and execution settings (a session cut off with its machine is timed where the next one "
        "records the cell's wall time at its start, the last one to the cell's latest checkpoint; sessions before "
        "that record are left out).",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for c in rows:
        curve, result = c["curve"], c["result"] or {}
        checkpoint = c.get("checkpoint")
        steps, wall = cell_wall_time(result, checkpoint)
        overall = f"{1e4 * wall / steps:,.0f} s ({wall:,.0f} s for {steps:,} steps)" if steps and wall else "-"
        speeds = "; ".join(_session_text(r) for r in session_speeds(result, checkpoint)) or "-"
        cols = [f"{c['algo']}/seed_{c['seed']}", str(result.get("status", "?")), f"{int(curve['timesteps'].max()):,}"]
        cols += [_step(first_reaching(curve, learning, level)) for level in FSR_LEVELS]
        if has_goal:
            cols.append(_step(first_rise(curve)))
        cols += [overall, speeds]
        lines.append("| " + " | ".join(cols) + " |")
    return [*lines, ""]


__all__ = [
    "FSR_LEVELS",
    "LAST_CHECKPOINT_FILE",
    "LAST_CHECKPOINT_KEYS",
    "GOAL_APPROACH",
    "RISE_LEVEL",
    "cell_wall_time",
    "first_reaching",
    "first_rise",
    "latest_checkpoint",
    "milestones_section",
    "session_speeds",
]
