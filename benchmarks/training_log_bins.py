"""The training logs of runner cells, stitched across sessions and averaged per bin of env steps (issue 34).

The learning curves hold the periodic evaluations (the deterministic policy); the SB3 logs of each session
(``logs/session_<k>/progress.csv``, exported with ``--with-logs``) hold what the training itself did: the share of
the stochastic policy's recent episodes that succeeded (``rollout/success_rate``, SB3's mean over the last 100
episodes' ``is_success``), their return (``rollout/ep_rew_mean``), the world model's holdout error. This script
reduces them to one row per bin of env steps, so that the figures quoted in ``results/README.md`` come from a
command anyone can rerun on the committed logs::

    python benchmarks/training_log_bins.py \\
        --cell results/experiments/pushing-unbalanced-600k-first-start/mbpo/seed_0 \\
        --cell results/experiments/pushing-unbalanced-600k-first-start/causaldyna/seed_0 \\
        --bin 20000 --out results/experiments/pushing-unbalanced-600k-first-start/training_log_bins

Stitching: a resumed session starts from its checkpoint (``from_timesteps`` in the cell's ``result.json``), so the
steps that the session before it logged past that checkpoint were redone; those rows are dropped and the resumed
session's kept, one row per logged step. A session that ``result.json`` does not list (the last one of a cell cut
off with its machine is listed, an older record may miss it) is taken to start at its first logged step. Every bin
is ``[start, start + bin)`` of ``time/total_timesteps``; a column that a bin's rows never logged is left empty.

Writes ``<out>.csv`` (cell, bin start, bin end, rows, one column per mean) and ``<out>.md`` (the command, the
rule, one table per cell).
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_causaldyna.experiments.records import read_json

#: The step column of SB3's logger.
STEP = "time/total_timesteps"
#: The columns averaged by default.
DEFAULT_COLUMNS = ("rollout/success_rate", "rollout/ep_rew_mean", "model/holdout_mse")
#: Where a session's log lies in a cell folder.
SESSION_LOG = re.compile(r"session_(\d+)")


def session_logs(cell: Path) -> list[tuple[int, Path]]:
    """The cell's session logs, ``(k, path)`` ordered by session number ``k`` (not by name: ``session_10`` after ``9``)."""
    found = []
    for path in (cell / "logs").glob("session_*/progress.csv"):
        match = SESSION_LOG.fullmatch(path.parent.name)
        if match:
            found.append((int(match.group(1)), path))
    if not found:
        raise SystemExit(f"--cell {cell}: no logs/session_<k>/progress.csv (export the cell with --with-logs)")
    return sorted(found)


def session_starts(cell: Path) -> dict[int, int]:
    """The step each listed session resumed from (``result.json``'s ``sessions[k]["from_timesteps"]``)."""
    sessions = (read_json(cell / "result.json") or {}).get("sessions") or []
    return {k: int(s["from_timesteps"]) for k, s in enumerate(sessions) if s.get("from_timesteps") is not None}


def stitch(cell: Path) -> pd.DataFrame:
    """One training log for the cell: each session's rows up to the step the next session resumed from.

    :param cell: a runner cell folder with ``logs/session_<k>/progress.csv``.
    :return: the rows kept, ordered by step, with a ``session`` column.
    """
    logs = session_logs(cell)
    frames = []
    for k, path in logs:
        # a session that logged nothing bounds no other; SB3 writes the header with the first row, so a session cut
        # off before its first dump left 0 bytes
        if not path.stat().st_size:
            continue
        frame = pd.read_csv(path)
        if STEP not in frame:
            raise SystemExit(f"{path}: no {STEP} column")
        if len(frame):
            frames.append(frame.assign(session=k))
    if not frames:  # no session logged a row: an empty log, as before any session ran
        return pd.DataFrame({STEP: pd.Series(dtype=float), "session": pd.Series(dtype=int)})
    listed = session_starts(cell)
    # the step each session starts after: as listed (its checkpoint), else just before its first logged step
    # (steps are whole numbers, so half a step below keeps that row in this session and out of the one before)
    starts = [float(listed.get(f["session"].iat[0], f[STEP].min() - 0.5)) for f in frames]
    kept = []
    for i, frame in enumerate(frames):
        end = starts[i + 1] if i + 1 < len(frames) else np.inf
        kept.append(frame[(frame[STEP] > starts[i]) & (frame[STEP] <= end)])
    return pd.concat(kept, ignore_index=True).sort_values(STEP, kind="stable").reset_index(drop=True)


def bins(log: pd.DataFrame, width: int, columns: tuple[str, ...]) -> pd.DataFrame:
    """Per bin ``[start, start + width)`` of env steps: how many rows, and the mean of each column over them.

    :param log: a stitched log (:func:`stitch`).
    :param width: the bin width in env steps (at least 1).
    :param columns: the columns to average; one absent from the log gives an empty column.
    """
    grouped = log.groupby((log[STEP] // width) * width, sort=True)
    table = grouped.size().rename("rows").rename_axis("bin_start").reset_index()
    table.insert(1, "bin_end", table["bin_start"] + width)
    for column in columns:
        table[column] = grouped[column].mean().to_numpy() if column in log else np.nan
    return table


def _markdown(cell: str, table: pd.DataFrame, columns: tuple[str, ...]) -> list[str]:
    header = ["env steps", "rows", *(f"`{c}`" for c in columns)]
    lines = [f"### `{cell}`", "", "| " + " | ".join(header) + " |", "|" + "---:|" * len(header)]
    for _, row in table.iterrows():
        values = ["" if pd.isna(row[c]) else f"{row[c]:.4g}" for c in columns]
        lines.append(f"| {int(row['bin_start']):,}-{int(row['bin_end']):,} | {int(row['rows'])} | " + " | ".join(values) + " |")
    return [*lines, ""]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cell", action="append", required=True, type=Path, help="a cell folder (repeat for more)")
    parser.add_argument("--bin", type=int, default=20_000, help="bin width in env steps (default 20000)")
    parser.add_argument("--columns", nargs="+", default=list(DEFAULT_COLUMNS), help="SB3 log columns to average")
    parser.add_argument("--out", type=Path, required=True, help="output path without suffix (.csv and .md)")
    args = parser.parse_args(argv)
    if args.bin < 1:
        parser.error(f"--bin must be at least 1 env step, got {args.bin}")
    columns = tuple(args.columns)
    tables, lines = [], []
    for cell in args.cell:
        table = bins(stitch(cell), args.bin, columns)
        tables.append(table.assign(cell=cell.as_posix()))
        lines += _markdown(cell.as_posix(), table, columns)
    command = "python benchmarks/training_log_bins.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    frame = pd.concat(tables, ignore_index=True)
    frame[["cell", "bin_start", "bin_end", "rows", *columns]].to_csv(args.out.with_suffix(".csv"), index=False)
    head = [
        "# Training logs per bin of env steps",
        "",
        f"- command: `{command}`",
        "- rows: SB3's logger rows of every session, each session's kept up to the step the next one resumed from "
        "(`result.json`'s `from_timesteps`); each cell's mean per bin of the columns below "
        "(`rollout/success_rate`: the stochastic policy's last 100 training episodes, a session's first rows over fewer)",
        "",
    ]
    args.out.with_suffix(".md").write_text("\n".join(head + lines))
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
