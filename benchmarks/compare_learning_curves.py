"""Two arms of runner cells compared on their learning curves up to one env step (issue 33's 150k comparison).

Usage (the current table, ``results/experiments/pushing-unbalanced-150k-chosen/comparison.md``)::

    python benchmarks/compare_learning_curves.py --step 150000 \\
        --arm "paper model=results/experiments/pushing-unbalanced-150k/mbpo/seed_0,results/experiments/pushing-unbalanced-150k/mbpo/seed_1" \\
        --arm "chosen model=results/experiments/pushing-unbalanced-600k-first-start/mbpo/seed_0,results/experiments/pushing-unbalanced-150k-chosen/mbpo/seed_1" \\
        --out results/experiments/pushing-unbalanced-150k-chosen/comparison

An arm is ``name=cell,cell,...``; a cell is a folder with the runner's ``learning_curve.csv`` (its seed read
from the folder name ``seed_<n>``). Per cell, from the periodic evaluations (the training distribution's
return and reward terms, head / tail / all-values FSR):

- at ``--step``: head, tail and all-values FSR, the evaluation return and the goal-approach term's episode sum;
- over the records after 0 up to ``--step``: the mean return and the mean goal-approach sum (less noisy than one
  record), and the largest all-values FSR;
- the **first step at which the goal-approach sum rises**, by a rule fixed before the 150k records came in: the
  first record whose goal-approach sum is above :data:`RISE_LEVEL` at it and at the two records after it (a
  pushing policy's sum is several times that; the curves' noise puts single records up to ~0.6). ``never``
  where no record up to ``--step`` qualifies (the two after it must also be at most ``--step``).

Arms are compared seed by seed (same seeds in both), as the difference of the arm means. Writes ``--out`` +
``.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
from pathlib import Path

import pandas as pd
from bench_training import run_record, write_record  # noqa: E402  (benchmarks/ is on sys.path: scripts run from it)

from sb3_causaldyna.experiments import milestones
from sb3_causaldyna.experiments.milestones import GOAL_APPROACH as GOAL
from sb3_causaldyna.experiments.milestones import RISE_LEVEL

ROOT = Path(__file__).resolve().parent.parent
MEASURES = (
    ("fsr_head", "head FSR at the step"),
    ("fsr_tail", "tail FSR at the step"),
    ("fsr_all", "all-values FSR at the step"),
    ("return", "return at the step"),
    ("goal", "goal-approach sum at the step"),
    ("mean_return", "mean return over the records"),
    ("mean_goal", "mean goal-approach sum over the records"),
    ("max_fsr_all", "largest all-values FSR over the records"),
)


def first_rise(curve: pd.DataFrame, step: int, level: float = RISE_LEVEL) -> int | None:
    """The first record's step whose goal-approach sum is above ``level`` there and at the next two records
    (all at most ``step``); None if there is none (the report's rule, :func:`sb3_causaldyna.experiments.milestones.first_rise`)."""
    return milestones.first_rise(curve, step, level)


def cell_figures(cell: Path, step: int) -> dict:
    """The measures of one cell at ``step`` (its learning curve must reach it)."""
    curve = pd.read_csv(cell / "learning_curve.csv")
    at = curve[curve["timesteps"] == step]
    if at.empty:
        raise SystemExit(f"{cell}: no record at step {step} (last: {int(curve['timesteps'].max())})")
    row = at.iloc[-1]
    window = curve[(curve["timesteps"] > 0) & (curve["timesteps"] <= step)]
    seed = re.search(r"seed_(\d+)", str(cell))
    return {
        "cell": str(cell),
        "seed": int(seed.group(1)) if seed else None,
        "fsr_head": float(row["fsr_head"]),
        "fsr_tail": float(row["fsr_tail"]),
        "fsr_all": float(row["fsr_all"]),
        "return": float(row["return_train"]),
        "goal": float(row[GOAL]),
        "mean_return": float(window["return_train"].mean()),
        "mean_goal": float(window[GOAL].mean()),
        "max_fsr_all": float(window["fsr_all"].max()),
        "first_rise": first_rise(curve, step),
        "records": int(len(window)),
    }


def parse_arm(text: str) -> tuple[str, list[Path]]:
    """``name=cell,cell`` -> (name, cell folders, relative to the repository root unless absolute)."""
    name, sep, cells = text.partition("=")
    if not sep or not cells:
        raise SystemExit(f"--arm {text!r}: expected name=cell,cell,...")
    return name, [Path(c) if Path(c).is_absolute() else ROOT / c for c in cells.split(",")]


def render(result: dict) -> str:
    arms = result["arms"]
    names = list(arms)
    lines = [
        f"# {' vs '.join(names)}: learning curves up to {result['step']:,} env steps",
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}; commit: {result['commit']}",
        f"- goal-approach rise: the first record above {RISE_LEVEL} there and at the next two records",
        "",
        "| arm | seed | " + " | ".join(title for _, title in MEASURES) + " | goal-approach rises at |",
        "|---|---:|" + "---:|" * len(MEASURES) + "---:|",
    ]
    for name in names:
        for cell in arms[name]:
            rise = "never" if cell["first_rise"] is None else f"{cell['first_rise']:,}"
            lines.append(f"| {name} | {cell['seed']} | " + " | ".join(f"{cell[key]:.3f}" for key, _ in MEASURES) + f" | {rise} |")
        means = {key: statistics.mean(c[key] for c in arms[name]) for key, _ in MEASURES}
        lines.append(f"| {name}, mean | | " + " | ".join(f"{means[key]:.3f}" for key, _ in MEASURES) + " | |")
    if len(names) == 2:
        a, b = names
        diff = {key: statistics.mean(c[key] for c in arms[b]) - statistics.mean(c[key] for c in arms[a]) for key, _ in MEASURES}
        lines.append(f"| {b} - {a} | | " + " | ".join(f"{diff[key]:+.3f}" for key, _ in MEASURES) + " | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--step", type=int, required=True)
    ap.add_argument("--arm", action="append", required=True, help="name=cell,cell,... (repeat per arm)")
    ap.add_argument("--out", default=None, help="path of the .json and .md, without suffix (default: print only)")
    args = ap.parse_args(argv)
    arms = dict(parse_arm(a) for a in args.arm)
    result = {
        **run_record("compare_learning_curves.py", sys.argv[1:] if argv is None else argv),
        "step": args.step,
        "rise_level": RISE_LEVEL,
        "arms": {name: [cell_figures(c, args.step) for c in cells] for name, cells in arms.items()},
    }
    text = render(result)
    if args.out:
        write_record(args.out, result, text)
    else:
        print(text)


if __name__ == "__main__":
    main()
