"""``causaldyna-plot``: the learning curves of ``causaldyna-train`` runs, in the paper's metric, as a PNG file.

rl-zoo3's plot scripts do not serve this package's metric well: ``rl_zoo3.plots.all_plots -k
fractional_success`` rounds its printed results to whole numbers (a mean FSR of 0.26 reads ``0 +/- 0``) and
``plot_train`` only shows a window, so without a display it writes nothing. This command reads what the eval
callback (:class:`~sb3_causaldyna.zoo.callbacks.FractionalSuccessEvalCallback`) writes to each run's
``evaluations.npz`` -- ``fractional_success`` and ``successes`` (``info["is_success"]``), one row of episodes
per evaluation -- and

- draws the mean fractional success and the success rate against env steps, mean and spread over the
  runs of each algorithm (one run = one ``<log-folder>/<algo>/<env>_<id>`` folder, e.g. one seed), with
  :func:`~sb3_causaldyna.evaluation.plots.draw_learning_curves` (AUCRatio in the legend), into a PNG file
  with matplotlib's Agg backend (no display needed);
- prints the last evaluation of each algorithm with two decimals.

Usage: ``causaldyna-plot -e PuckMass-v0 [-f logs] [-a causaldyna mbpo sac] [-o curves.png]``, also
``python -m sb3_causaldyna.zoo plot ...`` and ``python -m sb3_causaldyna.zoo.plot ...``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

# pyplot from the plots module, which selects the Agg backend first: files only, no display needed
from sb3_causaldyna.evaluation.plots import SPREADS, draw_learning_curves, plt, save_figure, steps_label

PROG = "causaldyna-plot"

#: ``evaluations.npz`` key -> (column of the curves, panel title, y-axis label).
PANELS: dict[str, tuple[str, str, str]] = {
    "fractional_success": ("fractional_success", "mean fractional success", "fractional success rate (FSR)"),
    "successes": ("success_rate", "success rate (is_success: last step's FSR > 0.9)", "success rate"),
}


class PlotError(ValueError):
    """A problem with the command line or the log folder, with a message meant for the user."""


@dataclass
class Curves:
    """The evaluations of the runs found: one row per (algorithm, run, evaluation)."""

    frame: pd.DataFrame  # columns method, seed (the run folder), timesteps, and the panels' columns found
    panels: list[str]  # the keys of PANELS found in at least one run


def read_evaluations(log_folder: str | os.PathLike, env_id: str, algos: Sequence[str] | None = None) -> Curves:
    """The ``evaluations.npz`` of every ``<log_folder>/<algo>/<env_id>_<id>`` run folder.

    :param log_folder: rl-zoo3's log folder (``causaldyna-train -f``).
    :param env_id: the env id of the runs.
    :param algos: the algorithms to read (default: every algorithm folder with such runs).
    :return: the evaluations, each run's mean over its episodes per evaluation.
    :raises PlotError: when no run has an ``evaluations.npz`` with ``fractional_success`` or ``successes``.
    """
    root = Path(log_folder)
    if (root / "experiment.json").is_file():
        raise PlotError(
            f"-f {log_folder}: an experiment folder of causaldyna-experiment, not an rl-zoo3 log folder; its plots "
            f"(learning curves, progress.png) are written by: causaldyna-experiment report --out {log_folder}"
        )
    if not root.is_dir():
        raise PlotError(f"-f {log_folder}: no such folder (the log folder of causaldyna-train, default logs)")
    run_name = re.compile(rf"{re.escape(env_id)}_\d+")
    names = list(algos) if algos else sorted(p.name for p in root.iterdir() if p.is_dir())
    rows: list[dict[str, object]] = []
    for algo in names:
        runs = sorted(p for p in (root / algo).glob(f"{env_id}_*") if run_name.match(p.name) and p.is_dir())
        for run in runs:
            path = run / "evaluations.npz"
            if not path.is_file():
                continue
            with np.load(path) as data:
                found = {key: np.asarray(data[key], dtype=float) for key in PANELS if key in data.files}
                timesteps = np.asarray(data["timesteps"])
            for i, step in enumerate(timesteps):
                row: dict[str, object] = {"method": algo, "seed": run.name, "timesteps": int(step)}
                row.update({PANELS[key][0]: float(np.mean(values[i])) for key, values in found.items()})
                rows.append(row)
    frame = pd.DataFrame(rows)
    panels = [key for key in PANELS if PANELS[key][0] in frame.columns]
    if not panels:
        where = f"{root}/{{{','.join(names)}}}/{env_id}_<id>" if names else f"{root}/<algo>/{env_id}_<id>"
        raise PlotError(
            f"no evaluations.npz with fractional_success or successes in {where}: "
            "train with causaldyna-train --eval-freq N (N > 0) on a property env"
        )
    return Curves(frame, panels)


def summary_lines(curves: Curves) -> list[str]:
    """The last evaluation of each algorithm, mean ± sample SD over its runs, two decimals."""
    lines = []
    for method, rows in curves.frame.groupby("method", sort=False):
        last = rows.sort_values("timesteps").groupby("seed").tail(1)
        parts = []
        for key in curves.panels:
            column = PANELS[key][0]
            values = last[column].dropna()
            if len(values):
                spread = f" ± {values.std(ddof=1):.2f}" if len(values) > 1 else ""
                parts.append(f"{PANELS[key][1].split(' (')[0]} {values.mean():.2f}{spread}")
        steps = ", ".join(sorted({steps_label(s) for s in last["timesteps"]}, key=len))
        lines.append(f"{method}: {len(last)} run{'s' * (len(last) != 1)}, last evaluation at {steps} steps: {', '.join(parts)}")
    return lines


def plot_evaluations(curves: Curves, out_path: str | os.PathLike, title: str | None = None, spread: str = "std") -> str:
    """One panel per metric found (fractional success, success rate), curves per algorithm; write ``out_path`` (PNG).

    :return: ``out_path``.
    """
    fig, axes = plt.subplots(1, len(curves.panels), figsize=(5.4 * len(curves.panels), 4.4), squeeze=False)
    for ax, key in zip(axes[0], curves.panels, strict=True):
        column, panel_title, ylabel = PANELS[key]
        draw_learning_curves(ax, curves.frame.dropna(subset=[column]), column, spread=spread)
        ax.set_title(panel_title, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.yaxis.set_major_formatter("{x:.2f}")
    if title:
        fig.suptitle(title)
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    return save_figure(fig, out_path)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("-e", "--env", required=True, help="env id of the runs (e.g. PuckMass-v0)")
    parser.add_argument("-f", "--log-folder", default="logs", help="rl-zoo3's log folder (default: logs)")
    parser.add_argument("-a", "--algo", "--algos", nargs="+", default=None, help="algorithms (default: every one found)")
    parser.add_argument("-o", "--output", default=None, help="PNG file to write (default: <log-folder>/<env>_success.png)")
    parser.add_argument("--spread", choices=SPREADS, default="std", help="band over runs: sample SD (default) or min-max")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``causaldyna-plot``.

    :param argv: the arguments (default: ``sys.argv[1:]``).
    :return: 0, or 2 after a one-line error (no runs found, an experiment folder).
    """
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        curves = read_evaluations(args.log_folder, args.env, args.algo)
    except PlotError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    out = args.output or os.path.join(args.log_folder, f"{args.env}_success.png")
    n_runs = len(curves.frame[["method", "seed"]].drop_duplicates())
    print(f"{args.env}: {n_runs} runs in {args.log_folder} (mean ± sample SD over each algorithm's runs)")
    for line in summary_lines(curves):
        print(f"  {line}")
    print(f"Saved plot: {plot_evaluations(curves, out, title=args.env, spread=args.spread)}")
    return 0


def plot_main(argv: Sequence[str] | None = None) -> None:
    """``causaldyna-plot`` as a console script: :func:`main`'s status as the exit status."""
    raise SystemExit(main(argv))


if __name__ == "__main__":
    plot_main()
