"""Learning with ``precision="bfloat16"`` against float32: the comparison issue 4 asks for before
reduced precision may be considered as a default.

Usage::

    python benchmarks/precision_comparison.py --arm float32=results/bf16_comparison/puck-float32 \
        --arm bfloat16=results/bf16_comparison/puck-bfloat16 --out results/bf16_comparison/puck.md

Each arm is a ``causaldyna-experiment`` folder with the same algorithm, seeds and budget, differing
only in ``--hyperparams precision=...``. For every seed it reads the final sweep (``sweep.csv``:
fractional success on the seen and unseen property values, episode return) and the wall time, and
writes a table per seed, the means with standard deviations, and the seed-paired difference
(second arm minus first) with its standard error.

Verdict rule (fixed before the runs): a metric shows a **loss** when the mean paired difference is
below zero by more than two standard errors; otherwise **no loss detected**. With 3-5 seeds this
detects only large losses: "no loss detected" is not evidence of equality.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

METRICS = ("fsr_seen", "fsr_unseen", "return")


def cell_metrics(cell: Path) -> dict[str, float]:
    """Final-sweep FSR on seen / unseen values and mean return of one cell folder (``seed_N``)."""
    result = json.loads((cell / "result.json").read_text())
    with open(cell / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    returns = [float(r["return"]) for r in rows]
    summary = result["sweep_summary"]
    return {
        "fsr_seen": float(summary["seen"]),
        "fsr_unseen": float(summary["unseen"]),
        "return": sum(returns) / len(returns),
        "wall_time_s": float(result["wall_time_s"]),
    }


def arm_cells(folder: Path) -> dict[int, dict[str, float]]:
    """``seed -> metrics`` for the one algorithm folder inside an experiment folder."""
    algos = [p for p in folder.iterdir() if p.is_dir() and any(p.glob("seed_*/result.json"))]
    if len(algos) != 1:
        raise SystemExit(f"{folder}: expected one algorithm folder with finished cells, found {[p.name for p in algos]}")
    return {int(c.name.split("_")[1]): cell_metrics(c) for c in sorted(algos[0].glob("seed_*")) if (c / "result.json").is_file()}


def mean_std(values: list[float]) -> tuple[float, float]:
    m = sum(values) / len(values)
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1)) if len(values) > 1 else float("nan")
    return m, sd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", action="append", required=True, help="name=experiment_folder (two of them)")
    ap.add_argument("--title", default="Precision comparison")
    ap.add_argument("--out", required=True, help="markdown file to write (a .json beside it)")
    args = ap.parse_args()
    if len(args.arm) != 2:
        raise SystemExit("--arm: give exactly two, e.g. float32=DIR bfloat16=DIR")
    names, arms = [], []
    for item in args.arm:
        name, _, folder = item.partition("=")
        names.append(name)
        arms.append(arm_cells(Path(folder)))
    seeds = sorted(set(arms[0]) & set(arms[1]))
    if not seeds:
        raise SystemExit("the two arms have no finished seed in common")
    commands = [
        json.loads(next(Path(item.partition("=")[2]).glob("*/seed_*/result.json")).read_text())["command"] for item in args.arm
    ]

    lines = [
        f"# {args.title}",
        "",
        "Commands:",
        "",
        "```bash",
        *commands,
        f"python benchmarks/precision_comparison.py {' '.join('--arm ' + a for a in args.arm)} --out {args.out}",
        "```",
        "",
    ]
    lines += ["| seed | " + " | ".join(f"{n} {m}" for m in METRICS for n in names) + " |"]
    lines += ["|---:|" + "---:|" * (len(METRICS) * 2)]
    for s in seeds:
        lines.append(f"| {s} | " + " | ".join(f"{arms[i][s][m]:.3f}" for m in METRICS for i in range(2)) + " |")
    lines += [
        "",
        f"| metric | {names[0]} mean ± sd | {names[1]} mean ± sd | paired diff ({names[1]} - {names[0]}) ± se | verdict |",
        "|---|---:|---:|---:|---|",
    ]
    summary = {"arms": names, "seeds": seeds, "metrics": {}}
    for m in (*METRICS, "wall_time_s"):
        a = [arms[0][s][m] for s in seeds]
        b = [arms[1][s][m] for s in seeds]
        diffs = [y - x for x, y in zip(a, b, strict=True)]
        (ma, sa), (mb, sb), (md, sd) = mean_std(a), mean_std(b), mean_std(diffs)
        se = sd / math.sqrt(len(diffs)) if len(diffs) > 1 else float("nan")
        verdict = "-" if m == "wall_time_s" else ("loss" if md < -2 * se else "no loss detected")
        summary["metrics"][m] = {"a": a, "b": b, "mean_a": ma, "mean_b": mb, "mean_diff": md, "se_diff": se, "verdict": verdict}
        lines.append(f"| {m} | {ma:.3f} ± {sa:.3f} | {mb:.3f} ± {sb:.3f} | {md:+.3f} ± {se:.3f} | {verdict} |")
    lines += [
        "",
        f"{len(seeds)} seeds. Verdict rule (fixed before the runs): loss = mean paired difference below zero by more",
        "than two standard errors. With this few seeds only large losses are detectable.",
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
