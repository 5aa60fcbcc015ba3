"""The report of an experiment folder: the paper's plots and ``report.md`` (ours beside the paper's numbers).

Built from the files on disk only (``experiment.json`` and every ``<algo>/seed_<k>/``), so it can be
rebuilt at any time with ``causaldyna-experiment report --out <folder>``. Only finished cells enter
the table and the plots; unfinished or failed ones are listed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from sb3_causaldyna.evaluation.metrics import mean_std
from sb3_causaldyna.experiments.paper import paper_task, paper_value
from sb3_causaldyna.experiments.records import read_json

#: Per protocol: the sweep groups of the table, the learning-curve columns plotted, and the curve column whose AUCRatio is compared with the paper.
PROTOCOL_VIEWS: dict[str, dict[str, Any]] = {
    "ood": {"groups": ("seen", "unseen"), "curves": ("fsr_train", "fsr_test"), "auc": ("fsr_train", "fsr_test")},
    "unbalanced": {"groups": ("head", "tail"), "curves": ("fsr_all", "fsr_head", "fsr_tail"), "auc": ("fsr_all",)},
}
CURVE_TITLES = {
    "fsr_train": "training distribution",
    "fsr_test": "unseen range (counterfactual space)",
    "fsr_all": "all values, equally weighted",
    "fsr_head": "head value",
    "fsr_tail": "tail values",
}


def load_cells(out_dir: str | Path) -> list[dict[str, Any]]:
    """Every cell of an experiment folder: ``{"algo", "seed", "dir", "result", "curve", "sweep"}`` (frames ``None`` if missing)."""
    cells = []
    for result_path in sorted(Path(out_dir).glob("*/seed_*/result.json")):
        cell_dir = result_path.parent
        curve_path, sweep_path = cell_dir / "learning_curve.csv", cell_dir / "sweep.csv"
        cells.append(
            {
                "algo": cell_dir.parent.name,
                "seed": int(cell_dir.name.removeprefix("seed_")),
                "dir": cell_dir,
                "result": read_json(result_path),
                "curve": pd.read_csv(curve_path) if curve_path.is_file() else None,
                "sweep": pd.read_csv(sweep_path) if sweep_path.is_file() else None,
            }
        )
    return cells


def _fmt(values: list[float]) -> str:
    mean, std = mean_std(values)
    return "n/a" if pd.isna(mean) else f"{mean:.3f} ± {std:.3f}"


def _relative(ours: dict[str, list[float]]) -> str:
    """CausalDyna vs MBPO, relative change of the seed means."""
    a, b = mean_std(ours.get("causaldyna", []))[0], mean_std(ours.get("mbpo", []))[0]
    if pd.isna(a) or pd.isna(b) or b == 0:
        return "n/a"
    return f"{100 * (a - b) / abs(b):+.0f}%"


def build_report(out_dir: str | Path) -> Path:
    """Write the plots and ``report.md`` of an experiment folder; return the path of ``report.md``.

    :param out_dir: a folder written by :func:`sb3_causaldyna.experiments.runner.run_experiment`.
    """
    from sb3_causaldyna.evaluation.plots import plot_fsr_sweep, plot_head_tail, plot_learning_curves

    out_dir = Path(out_dir)
    experiment = read_json(out_dir / "experiment.json")
    if experiment is None:
        raise FileNotFoundError(f"{out_dir / 'experiment.json'} is missing: not an experiment folder")
    protocol, env_id = experiment["protocol"], experiment["env_id"]
    view = PROTOCOL_VIEWS[protocol]
    order = {algo: i for i, algo in enumerate(experiment.get("algos", []))}
    cells = sorted(load_cells(out_dir), key=lambda c: (order.get(c["algo"], len(order)), c["algo"], c["seed"]))
    done = [c for c in cells if c["result"].get("status") == "finished"]
    methods = list(dict.fromkeys(c["algo"] for c in done))

    lines = [f"# {protocol} experiment on {env_id}", ""]
    task = paper_task(env_id)
    lines.append(
        f"Paper task: {task} (paper section 5.{2 if protocol == 'ood' else 3})."
        if task
        else f"{env_id} has no counterpart in the paper (it is this package's fast test env): the paper columns read 'no paper counterpart'."
    )
    lines += ["", f"Cells finished: {len(done)} of {len(cells)}.", ""]

    figures = []
    if done:
        sweeps = pd.concat([c["sweep"].assign(method=c["algo"], seed=c["seed"]) for c in done], ignore_index=True)
        curves = pd.concat([c["curve"].assign(method=c["algo"], seed=c["seed"]) for c in done], ignore_index=True)
        per_method = {
            g: {m: [c["result"]["sweep_summary"][g] for c in done if c["algo"] == m] for m in methods} for g in view["groups"]
        }
        aucs = {col: {m: [c["result"]["auc_ratio"][col] for c in done if c["algo"] == m] for m in methods} for col in view["auc"]}
        steps = sorted({int(c["result"]["num_timesteps"]) for c in done})

        boundaries = []
        if protocol == "ood":
            low, high = experiment["training_support"]
            boundaries = [b for b in (low, high) if sweeps["value"].min() < b < sweeps["value"].max()]
        legend_group = "unseen" if protocol == "ood" else "tail"
        legend = {m: mean_std(per_method[legend_group][m])[0] for m in methods}
        figures.append(
            plot_fsr_sweep(
                sweeps, out_dir / "fsr_sweep.png", boundaries, legend, legend_group, title=f"{env_id}: FSR per property value"
            )
        )
        figures.append(
            plot_learning_curves(
                curves,
                out_dir / "learning_curves.png",
                view["curves"],
                n_steps=steps[-1] if len(steps) == 1 else None,  # the budget, as in the table
                titles=CURVE_TITLES,
                suptitle=f"{env_id}: FSR during training",
            )
        )
        if protocol == "unbalanced":
            summary = pd.DataFrame([{"method": c["algo"], "seed": c["seed"], **c["result"]["sweep_summary"]} for c in done])
            figures.append(plot_head_tail(summary, out_dir / "head_tail.png", title=f"{env_id}: head vs tail FSR"))

        header = [
            "method",
            "seeds",
            *(f"{g} FSR" for g in view["groups"]),
            *(f"AUCRatio ({CURVE_TITLES[c]})" for c in view["auc"]),
        ]
        paper_metric = "unseen" if protocol == "ood" else "tail"
        header += [f"paper {paper_metric} FSR", "paper AUCRatio"]
        lines += ["## Results (mean ± std over seeds)", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for m in methods:
            row = [m, str(len(per_method[view["groups"][0]][m]))]
            row += [_fmt(per_method[g][m]) for g in view["groups"]]
            row += [_fmt(aucs[col][m]) for col in view["auc"]]
            row += [paper_value(protocol, env_id, paper_metric, m), paper_value(protocol, env_id, "auc_ratio", m)]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        if "causaldyna" in methods and "mbpo" in methods:
            lines.append(
                f"CausalDyna vs MBPO (ours): {paper_metric} FSR {_relative(per_method[paper_metric])}, "
                f"AUCRatio ({CURVE_TITLES[view['auc'][0]]}) {_relative(aucs[view['auc'][0]])}. "
                "Paper: unseen FSR +24% (PickingMass), +27% (PushingMass), about equal (PushingFriction); "
                "unbalanced tail FSR +30% (PickingMass), AUCRatio about +17% (all tasks)."
            )
            lines.append("")
        lines += [
            f"FSR of an episode: mean fractional success over its last 20 steps. {' / '.join(view['groups'])} FSR: final sweep, "
            "mean over the values of each group of the per-value mean. "
            f"AUCRatio: paper Eq. 2 over env steps 1..N with N = the cell's budget ({', '.join(map(str, steps))}), "
            "piecewise-constant curve (each evaluation holds until the next).",
            "",
        ]
        if len(steps) > 1:
            lines += ["**Warning: the finished cells have different budgets; their AUCRatios are not comparable.**", ""]
    else:
        lines += ["No finished cell yet.", ""]

    lines += ["## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figures] + [""]
    unfinished = [c for c in cells if c["result"].get("status") != "finished"]
    if unfinished:
        lines += ["## Unfinished cells", ""]
        lines += [
            f"- {c['algo']}/seed_{c['seed']}: {c['result'].get('status')} at {c['result'].get('num_timesteps')} of "
            f"{c['result'].get('total_timesteps')} steps{(' -- ' + c['result']['error']) if c['result'].get('error') else ''}"
            for c in unfinished
        ]
        lines.append("")

    lines += ["## Setup", ""]
    lines.append(f"Overrides (`--hyperparams`): {experiment.get('overrides') or 'none'}.")
    for algo, applied in (experiment.get("overrides_applied") or {}).items():
        lines.append(f"- applied to {algo}: {applied or 'none'}")
    lines.append("")
    for c in done:
        if c["seed"] == min(d["seed"] for d in done if d["algo"] == c["algo"]):
            lines.append(f"- {c['algo']} hyperparameters: `{c['result']['hyperparams']}`")
    lines.append("")
    if done:
        first = done[0]["result"]
        lines.append(
            f"Versions: {first['versions']}. Machine: {first['machine']['cpu_model']} ({first['machine']['cpu_count']} cores)."
        )
        lines.append(
            "Wall time per cell (s): "
            + ", ".join(f"{c['algo']}/seed_{c['seed']} {c['result']['wall_time_s']:.0f}" for c in done)
            + "."
        )
        lines.append("")
    lines += ["Commands run in this folder:", ""] + [f"    {inv['command']}" for inv in experiment.get("invocations", [])] + [""]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    return report
