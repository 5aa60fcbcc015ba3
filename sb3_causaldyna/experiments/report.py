"""The report of an experiment folder: the paper's plots and ``report.md`` (ours beside the paper's numbers).

Built from the files on disk only (``experiment.json`` and every ``<algo>/seed_<k>/``), so it can be
rebuilt at any time with ``causaldyna-experiment report --out <folder>``. Only finished cells enter
the tables and the plots; unfinished or failed ones are listed. What the files cannot say (a run folder lost
with its machine and restarted from step 0, where the lost start's records went) is written by hand in the
folder's :data:`NOTES_FILE`, which the report puts under its title, verbatim.

Statistics: every "±" is the sample standard deviation over seeds (``ddof=1``) and every table gives
n; CausalDyna and MBPO are compared on the protocol's headline measure (unseen FSR above the training
range for ``ood``, tail FSR for ``unbalanced``) and on AUCRatio with an exact Mann-Whitney U test,
Welch's t test and Welch's 95% interval on the difference of means. A relative change is printed only
beside them, and not at all below :data:`~sb3_causaldyna.evaluation.metrics.MIN_SEEDS_FOR_COMPARISON`
seeds per method, where the report says that the comparison is not meaningful.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_causaldyna.evaluation.metrics import (
    MIN_SEEDS_FOR_COMPARISON,
    SeedComparison,
    auc_ratio,
    compare_seeds,
    seed_statistics,
    support_group_fsr,
)
from sb3_causaldyna.experiments import paper
from sb3_causaldyna.experiments.cell import execution_overrides
from sb3_causaldyna.experiments.milestones import latest_checkpoint, milestones_section
from sb3_causaldyna.experiments.records import read_cell_record, read_json
from sb3_causaldyna.hyperparams.schema import GROUP_LABELS

#: A hand-written Markdown file of an experiment folder (its history: a lost folder, a restart), put in the report as is.
NOTES_FILE = "notes.md"
#: Significance level of the report's sentences on what the comparison supports.
ALPHA = 0.05

#: Per protocol: the FSR measures of the tables, the headline measure, the learning-curve columns
#: plotted, the curve columns whose AUCRatio is reported (the first one is compared in the sentences),
#: and the curve column whose first and last point tell whether the policies learned at all.
PROTOCOL_VIEWS: dict[str, dict[str, Any]] = {
    "ood": {
        "measures": ("seen", "unseen_below", "unseen_above"),
        "headline": "unseen_above",
        "curves": ("fsr_train", "fsr_test"),
        "auc": ("fsr_train", "fsr_test"),
        "learning": "fsr_train",
    },
    "unbalanced": {
        "measures": ("head", "tail", "head_tail_gap"),
        "headline": "tail",
        "curves": ("fsr_all", "fsr_head", "fsr_tail"),
        "auc": ("fsr_all",),
        "learning": "fsr_all",
    },
}
#: Titles of the learning-curve columns ``fsr_<group>``: the group names both front-ends print.
CURVE_TITLES = {f"fsr_{group}": label for group, label in GROUP_LABELS.items()}
#: The paper's metric names for the measures that it reports.
PAPER_METRICS = {"unseen_above": "unseen", "tail": "tail", "head_tail_gap": "head_tail_gap"}


def load_cells(out_dir: str | Path) -> list[dict[str, Any]]:
    """Every cell of an experiment folder: ``{"algo", "seed", "dir", "result", "curve", "sweep", "checkpoint"}`` (frames
    ``None`` if missing; ``checkpoint``: the latest checkpoint's record, :func:`~.milestones.latest_checkpoint`)."""
    cells = []
    for result_path in sorted(Path(out_dir).glob("*/seed_*/result.json")):
        cell_dir = result_path.parent
        curve_path, sweep_path = cell_dir / "learning_curve.csv", cell_dir / "sweep.csv"
        cells.append(
            {
                "algo": cell_dir.parent.name,
                "seed": int(cell_dir.name.removeprefix("seed_")),
                "dir": cell_dir,
                "result": read_cell_record(result_path),
                "curve": pd.read_csv(curve_path) if curve_path.is_file() else None,
                "sweep": pd.read_csv(sweep_path) if sweep_path.is_file() else None,
                "checkpoint": latest_checkpoint(cell_dir),
            }
        )
    return cells


def _unfinished_line(cell: dict[str, Any]) -> str:
    """One line on an unfinished cell: its status and how far it got.

    ``num_timesteps`` of a running cell is where its current session started (the result is written when a
    session starts and ends), so the progress comes from its learning curve; an interrupted cell's is the
    checkpoint it resumes from.
    """
    result, curve = cell["result"], cell["curve"]
    status, total = result.get("status"), result.get("total_timesteps")
    evaluated = int(curve["timesteps"].iloc[-1]) if curve is not None and len(curve) else None
    parts = [f"- {cell['algo']}/seed_{cell['seed']}: {status}"]
    if status == "running":
        parts.append(f" (as last recorded), its current session from step {int(result.get('num_timesteps', 0)):,}")
    elif result.get("num_timesteps") is not None:
        parts.append(f" at step {int(result['num_timesteps']):,}")
    if evaluated is not None:
        parts.append(f"; evaluated to {evaluated:,}")
    parts.append(f" of {total:,} steps" if isinstance(total, int) else "")
    if result.get("error"):
        parts.append(f" -- {result['error']}")
    return "".join(parts)


def _g(value: float, digits: int = 2) -> str:
    """A number with ``digits`` significant decimals, compact (no trailing zeros), for axis ranges."""
    return f"{value:.{digits}g}" if abs(value) < 1 else f"{value:g}"


def measure_titles(protocol: str, support: tuple[float, float]) -> dict[str, str]:
    """Column titles of the protocol's measures, with the value ranges they cover."""
    low, high = support
    return {
        "seen": f"seen FSR ({_g(low)}-{_g(high)})",
        "unseen_below": f"unseen FSR below ({'<'} {_g(low)})",
        "unseen_above": f"unseen FSR above (> {_g(high)})",
        "head": "head FSR",
        "tail": "tail FSR",
        "head_tail_gap": "head-tail gap",
        **{f"auc:{c}": f"AUCRatio ({CURVE_TITLES.get(c, c)})" for c in CURVE_TITLES},
    }


def per_seed_table(done: list[dict[str, Any]], protocol: str, support: tuple[float, float]) -> pd.DataFrame:
    """One row per finished cell: method, seed, env steps, the protocol's FSR measures, AUCRatios, first and last curve point.

    Out of distribution, the group FSRs are recomputed from ``sweep.csv`` and the training support, so
    that the unseen values below and above the training range are told apart (the paper's unseen range
    is above it: heavier objects, higher friction); unbalanced, they come from ``result.json``.
    """
    view = PROTOCOL_VIEWS[protocol]
    rows = []
    for c in done:
        result = c["result"]
        row: dict[str, Any] = {"method": c["algo"], "seed": c["seed"], "env_steps": int(result["num_timesteps"])}
        if protocol == "ood":
            row.update(support_group_fsr(c["sweep"], support))
        else:
            row.update(result["sweep_summary"])
            row["head_tail_gap"] = row["head"] - row["tail"]
        row.update({f"auc:{col}": result["auc_ratio"][col] for col in view["auc"]})
        curve = c["curve"].sort_values("timesteps")
        row["curve_first_step"] = int(curve["timesteps"].iloc[0])
        row["curve_first"] = float(curve[view["learning"]].iloc[0])
        row["curve_last"] = float(curve[view["learning"]].iloc[-1])
        rows.append(row)
    return pd.DataFrame(rows)


def _values(table: pd.DataFrame, method: str, key: str) -> list[float]:
    return table.loc[table["method"] == method, key].tolist()


def _p(p: float) -> str:
    return "n/a" if np.isnan(p) else (f"{p:.3f}" if p >= 0.001 else "< 0.001")


def _signed(x: float, digits: int = 3) -> str:
    return "n/a" if np.isnan(x) else f"{x:+.{digits}f}"


#: The header of a CausalDyna-vs-MBPO table, whose rows :func:`_comparison_row` writes.
COMPARISON_HEADER = (
    "| measure | CausalDyna | MBPO | difference of means [95% CI, Welch] | relative to MBPO's mean | "
    "Mann-Whitney U (CausalDyna), exact two-sided p | Welch's t, two-sided p |",
    "|---|---|---|---|---|---|---|",
)


def _comparison_row(title: str, comp: SeedComparison) -> str:
    """A table row: both methods, the difference with its interval, the relative change, both tests."""
    interval = f"[{_signed(comp.ci_low)}, {_signed(comp.ci_high)}]"
    relative = "n/a" if np.isnan(comp.relative) else f"{100 * comp.relative:+.0f}%"
    welch = (
        "n/a (no spread)"
        if np.isnan(comp.welch_t)
        else f"t = {comp.welch_t:.2f}, df = {comp.welch_df:.1f}, p = {_p(comp.welch_pvalue)}"
    )
    return (
        f"| {title} | {comp.a.format()} | {comp.b.format()} | {_signed(comp.difference)} {interval} | {relative} | "
        f"U = {comp.u_statistic:.1f}, p = {_p(comp.u_pvalue)} (smallest possible {_p(comp.u_min_pvalue)}) | {welch} |"
    )


def _verdict(title: str, comp: SeedComparison) -> str:
    """A plain sentence on what the comparison of one measure supports."""
    if not comp.meaningful:
        return (
            f"{title}: with {comp.a.n} CausalDyna and {comp.b.n} MBPO seeds the comparison is not meaningful "
            f"(fewer than {MIN_SEEDS_FOR_COMPARISON} seeds per method); nothing is claimed."
        )
    facts = (
        f"difference {_signed(comp.difference)}, 95% CI [{_signed(comp.ci_low)}, {_signed(comp.ci_high)}], "
        f"exact Mann-Whitney p = {_p(comp.u_pvalue)}, n = {comp.a.n} vs {comp.b.n}"
    )
    if comp.u_pvalue < ALPHA:
        side = "above" if comp.difference > 0 else "below"
        return f"{title}: CausalDyna is {side} MBPO ({facts}): a difference at the {ALPHA:g} level."
    floor = ""
    if comp.u_min_pvalue >= ALPHA:
        floor = f" With {comp.a.n} vs {comp.b.n} seeds the exact test cannot reach p < {ALPHA:g} at all (smallest possible p {_p(comp.u_min_pvalue)})."
    return f"{title}: no difference between CausalDyna and MBPO is shown ({facts}).{floor}"


def _budget_sentence(steps: list[int], paper_steps: int | None, paper_seeds: int, n_by_method: dict[str, int]) -> str:
    ours = ", ".join(f"{s:,}" for s in steps)
    seeds = ", ".join(f"{m} {n}" for m, n in n_by_method.items())
    if paper_steps is None:
        return f"Our budget: {ours} env steps per cell; seeds: {seeds}."
    share = ", ".join(f"{100 * s / paper_steps:.1f}%" for s in steps)
    return (
        f"Our budget: {ours} env steps per cell ({share} of the paper's {paper_steps:,}); seeds: {seeds} "
        f"(the paper: {paper_seeds} per method). **Not the same budget**: the paper's numbers are printed beside ours "
        "for reference, they are not what our runs should reach at this budget."
    )


def _ratio_note(comp: SeedComparison | None) -> str:
    """Our CausalDyna-vs-MBPO AUCRatio, with its test (or why there is none), for a plot."""
    if comp is None:
        return "ours: CausalDyna and MBPO are not both here"
    if not comp.meaningful:
        return f"ours: n = {comp.a.n} vs {comp.b.n} seeds, no comparison (fewer than {MIN_SEEDS_FOR_COMPARISON})"
    ratio = comp.a.mean / comp.b.mean if comp.b.mean else float("nan")
    return (
        f"ours: CausalDyna / MBPO AUCRatio = {ratio:.2f}, difference {_signed(comp.difference, 2)} "
        f"[{_signed(comp.ci_low, 2)}, {_signed(comp.ci_high, 2)}], exact Mann-Whitney p = {_p(comp.u_pvalue)} (n = {comp.a.n} vs {comp.b.n})"
    )


def paper_head_tail(env_id: str) -> dict[str, dict[str, float | tuple[float, float]]]:
    """The paper's unbalanced tail FSR per method and the head FSR its text implies (tail + head-tail gap), for the bars."""
    out: dict[str, dict[str, float | tuple[float, float]]] = {}
    for method in ("causaldyna", "mbpo"):
        tail = paper.paper_number("unbalanced", env_id, "tail", method)
        gap = paper.paper_number("unbalanced", env_id, "head_tail_gap", method)
        if tail is None:
            continue
        out[method] = {"tail": tail}
        if gap is not None:
            out[method]["head"] = (tail + gap[0], tail + gap[1]) if isinstance(gap, tuple) else tail + gap
    return out


@dataclass(frozen=True)
class _Folder:
    """What the report reads from an experiment folder, once.

    :param out_dir: the experiment folder.
    :param experiment: its ``experiment.json``.
    :param cells: every cell (:func:`load_cells`), in the experiment's method order, then by seed.
    """

    out_dir: Path
    experiment: dict[str, Any]
    cells: list[dict[str, Any]]

    @property
    def protocol(self) -> str:
        return self.experiment["protocol"]

    @property
    def env_id(self) -> str:
        return self.experiment["env_id"]

    @property
    def view(self) -> dict[str, Any]:
        return PROTOCOL_VIEWS[self.protocol]

    @property
    def support(self) -> tuple[float, float]:
        low, high = (float(v) for v in self.experiment["training_support"])
        return low, high

    @property
    def done(self) -> list[dict[str, Any]]:
        """The finished cells: only they enter the tables and the plots."""
        return [c for c in self.cells if c["result"].get("status") == "finished"]

    @property
    def unfinished(self) -> list[dict[str, Any]]:
        return [c for c in self.cells if c["result"].get("status") != "finished"]

    @property
    def methods(self) -> list[str]:
        """The methods with a finished cell."""
        return list(dict.fromkeys(c["algo"] for c in self.done))

    @property
    def task(self) -> str | None:
        """The paper task of the env (``None``: not a paper task)."""
        return paper.paper_task(self.env_id)

    @property
    def paper_steps(self) -> int | None:
        return paper.paper_budget(self.protocol, self.env_id)

    @property
    def paper_seeds(self) -> int:
        return paper.PAPER_SEEDS[self.protocol]

    @property
    def paper_section(self) -> int:
        """The paper's section of the protocol: 5.2 or 5.3."""
        return 2 if self.protocol == "ood" else 3


def _read_folder(out_dir: Path) -> _Folder:
    """The experiment record and the cells of a folder.

    :raises FileNotFoundError: without ``experiment.json``.
    """
    experiment = read_json(out_dir / "experiment.json")
    if experiment is None:
        raise FileNotFoundError(f"{out_dir / 'experiment.json'} is missing: not an experiment folder")
    order = {algo: i for i, algo in enumerate(experiment.get("algos", []))}
    cells = sorted(load_cells(out_dir), key=lambda c: (order.get(c["algo"], len(order)), c["algo"], c["seed"]))
    return _Folder(out_dir, experiment, cells)


@dataclass(frozen=True)
class _Results:
    """The finished cells' numbers, which the report's sections share.

    :param table: :func:`per_seed_table`.
    :param titles: :func:`measure_titles`.
    :param measures: the protocol's FSR measures that have values (e.g. none below the training range).
    :param auc_keys: the table's AUCRatio columns.
    :param steps: the budgets of the finished cells, sorted.
    :param n_by_method: finished cells per method.
    :param stats: mean and SD over seeds per (method, measure).
    :param comparisons: CausalDyna against MBPO on the headline and the AUCRatios (empty without both).
    """

    table: pd.DataFrame
    titles: dict[str, str]
    measures: list[str]
    auc_keys: list[str]
    steps: list[int]
    n_by_method: dict[str, int]
    stats: dict[tuple[str, str], Any]
    comparisons: dict[str, SeedComparison]

    @property
    def keys(self) -> tuple[str, ...]:
        """The measures of the tables: the FSR measures, then the AUCRatios."""
        return (*self.measures, *self.auc_keys)

    @property
    def compared(self) -> bool:
        """Whether CausalDyna and MBPO both have finished cells."""
        return bool(self.comparisons)

    @property
    def budget(self) -> str:
        """The budgets, as the report prints them."""
        return ", ".join(f"{s:,}" for s in self.steps)


def _results(folder: _Folder) -> _Results:
    """The per-seed table of the finished cells and the statistics computed from it."""
    view, methods = folder.view, folder.methods
    table = per_seed_table(folder.done, folder.protocol, folder.support)
    measures = [m for m in view["measures"] if table[m].notna().any()]
    auc_keys = [f"auc:{c}" for c in view["auc"]]
    compared = "causaldyna" in methods and "mbpo" in methods
    return _Results(
        table=table,
        titles=measure_titles(folder.protocol, folder.support),
        measures=measures,
        auc_keys=auc_keys,
        steps=sorted(table["env_steps"].unique().tolist()),
        n_by_method={m: int((table["method"] == m).sum()) for m in methods},
        stats={(m, k): seed_statistics(_values(table, m, k)) for m in methods for k in (*measures, *auc_keys)},
        comparisons={
            k: compare_seeds(_values(table, "causaldyna", k), _values(table, "mbpo", k))
            for k in (view["headline"], *auc_keys)
            if compared
        },
    )


def _frames(cells: list[dict[str, Any]], key: str) -> pd.DataFrame:
    """The cells' ``curve`` or ``sweep`` frames in one, each row with its method and seed."""
    return pd.concat([c[key].assign(method=c["algo"], seed=c["seed"]) for c in cells], ignore_index=True)


def _paper_label(folder: _Folder) -> str:
    return f"paper, {folder.paper_steps:,} env steps" if folder.task else "paper"


def _paper_lines(folder: _Folder) -> dict[str, float]:
    """The paper's headline FSR per method, where its text gives one number (drawn dashed on the sweep)."""
    metric = PAPER_METRICS[folder.view["headline"]]
    return {
        m: v
        for m in ("causaldyna", "mbpo")
        if isinstance(v := paper.paper_number(folder.protocol, folder.env_id, metric, m), float)
    }


def _paper_note(folder: _Folder, res: _Results) -> str:
    """What the figures draw of the paper (or why they draw nothing of it)."""
    paper_metric = PAPER_METRICS[folder.view["headline"]]
    if folder.task is None:
        return f"{folder.env_id} is not a paper task: no paper numbers to draw."
    if _paper_lines(folder):
        return (
            f"Dashed: the paper's {paper_metric} FSR from its text (section 5.{folder.paper_section}), "
            f"{folder.paper_steps:,} env steps, {folder.paper_seeds} seeds; ours: {res.budget} env steps."
        )
    return (
        f"Paper ({folder.paper_steps:,} env steps), no number in its text: "
        + paper.paper_notes(folder.protocol, folder.env_id)[0]
    )


def _sweep_figure(folder: _Folder, res: _Results) -> str:
    """``fsr_sweep.png``: FSR per property value, the training range shaded, the paper's headline dashed."""
    from sb3_causaldyna.evaluation.plots import plot_fsr_sweep, property_axis_label

    sweeps = _frames(folder.done, "sweep")
    prop = str(sweeps["property"].iloc[0]) if "property" in sweeps else "property value"
    # the TriFinger tasks observe SI units; other envs (the puck) have their own scale
    x_label = property_axis_label(prop) if folder.task else f"{prop} ({folder.env_id} units)"
    headline, ood = folder.view["headline"], folder.protocol == "ood"
    return plot_fsr_sweep(
        sweeps,
        folder.out_dir / "fsr_sweep.png",
        seen_range=folder.support if ood else None,
        legend_values={m: seed_statistics(_values(res.table, m, headline)).mean for m in dict.fromkeys(res.table["method"])},
        legend_name=f"unseen > {_g(folder.support[1])}" if ood else "tail",
        property_name=x_label,
        title=f"{folder.env_id}: FSR per property value after {res.budget} env steps",
        paper_values=_paper_lines(folder),
        paper_span=(folder.support[1], float(sweeps["value"].max())) if ood else None,
        paper_label=f"{_paper_label(folder)}, {PAPER_METRICS[headline]} FSR",
        note=_paper_note(folder, res),
    )


def _curves_figure(folder: _Folder, res: _Results) -> str:
    """``learning_curves.png``: FSR during training, with our AUCRatio comparison and what the paper says of it."""
    from sb3_causaldyna.evaluation.plots import plot_learning_curves

    auc_column = folder.view["auc"][0]
    auc_note = _ratio_note(res.comparisons.get(f"auc:{auc_column}"))
    if folder.task is not None:
        auc_note = (
            f"paper ({folder.paper_steps:,} steps): CausalDyna's AUCRatio about {100 * paper.PAPER_AUC_GAIN_UNBALANCED:.0f}% above "
            f"MBPO's, about {paper.PAPER_FEWER_STEPS_UNBALANCED // 1000}k fewer env steps to converge\n"
            if folder.protocol == "unbalanced"
            else f"paper ({folder.paper_steps:,} steps): CausalDyna converges as fast as MBPO (no number)\n"
        ) + auc_note
    return plot_learning_curves(
        _frames(folder.done, "curve"),
        folder.out_dir / "learning_curves.png",
        folder.view["curves"],
        n_steps=res.steps[-1] if len(res.steps) == 1 else None,  # the budget, as in the table
        titles=CURVE_TITLES,
        suptitle=f"{folder.env_id}: FSR during training",
        notes={auc_column: auc_note},
    )


def _head_tail_figure(folder: _Folder, res: _Results) -> str:
    """``head_tail.png`` (unbalanced): head against tail FSR per seed, the paper's text drawn where it gives them."""
    from sb3_causaldyna.evaluation.plots import plot_head_tail

    note = _paper_note(folder, res)
    if folder.task is not None and paper_head_tail(folder.env_id):
        note = (
            f"Black: the paper's text (section 5.3, {folder.paper_steps:,} env steps, {folder.paper_seeds} seeds): diamonds at its tail FSR "
            "and at the head FSR its head-tail gap implies; a range where the gap is a range. Ours: "
            f"{res.budget} env steps."
        )
    return plot_head_tail(
        res.table[["method", "seed", "head", "tail"]],
        folder.out_dir / "head_tail.png",
        title=f"{folder.env_id}: head vs tail FSR after {res.budget} env steps",
        paper_values=paper_head_tail(folder.env_id),
        paper_label=f"{_paper_label(folder)} (head: tail + the text's gap)",
        note=note,
    )


def _figures(folder: _Folder, res: _Results) -> list[str]:
    """The paper's plot forms for this folder, with the paper's numbers drawn where its text gives them."""
    figures = [_sweep_figure(folder, res), _curves_figure(folder, res)]
    if folder.protocol == "unbalanced":
        figures.append(_head_tail_figure(folder, res))
    return figures


#: The learning curves' evaluation return on the training distribution, and the prefix and suffix of the
#: reward terms they record beside it (``reward_<term>_train``, the TriFinger tasks' shaped reward).
RETURN_COLUMN = "return_train"
REWARD_TERM_PREFIX, REWARD_TERM_SUFFIX = "reward_", "_train"


def return_table(done: list[dict[str, Any]]) -> pd.DataFrame | None:
    """One row per finished cell: its evaluation return at the first and last evaluation, the mean over env
    steps 1..N (the AUCRatio of the return curve, piecewise constant, N = the cell's budget) and each reward
    term at the last evaluation; ``None`` unless every cell's curve records the return."""
    if not done or any(RETURN_COLUMN not in c["curve"] for c in done):
        return None
    terms = [
        k
        for k in done[0]["curve"].columns
        if k.startswith(REWARD_TERM_PREFIX) and k.endswith(REWARD_TERM_SUFFIX) and all(k in c["curve"] for c in done)
    ]
    rows = []
    for c in done:
        curve = c["curve"].sort_values("timesteps")
        returns = curve[RETURN_COLUMN].to_numpy(dtype=float)
        row = {
            "method": c["algo"],
            "seed": c["seed"],
            "return_first": returns[0],
            "return_last": returns[-1],
            "return_mean": auc_ratio(curve["timesteps"], returns, int(c["result"]["num_timesteps"])),
        }
        row.update({k: float(curve[k].iloc[-1]) for k in terms})
        rows.append(row)
    return pd.DataFrame(rows)


def _term_title(column: str) -> str:
    return column.removeprefix(REWARD_TERM_PREFIX).removesuffix(REWARD_TERM_SUFFIX).replace("_", " ") + " reward, last"


def return_section(table: pd.DataFrame, methods: list[str]) -> tuple[list[str], dict[str, SeedComparison]]:
    """The report's section on the evaluation return, a measure beside FSR that the paper does not report.

    :return: the markdown lines and CausalDyna's comparisons with MBPO (last and mean return; empty without both).
    """
    titles = {"return_last": "return, last evaluation", "return_mean": "mean return over env steps 1..N"}
    titles.update({k: _term_title(k) for k in table.columns if k.startswith(REWARD_TERM_PREFIX)})
    keys = list(titles)
    compared = "causaldyna" in methods and "mbpo" in methods
    comparisons = (
        {k: compare_seeds(_values(table, "causaldyna", k), _values(table, "mbpo", k)) for k in ("return_last", "return_mean")}
        if compared
        else {}
    )
    lines = [
        "## Evaluation return (not the paper's measure)",
        "",
        "The env's reward summed over an evaluation episode, mean over the evaluation episodes on the training "
        "distribution, from the learning curves (the reward terms: their sums over the episode, at the last "
        "evaluation). It shows progress that FSR does not (reaching the object, moving it towards the goal); the paper "
        "reports FSR only, so nothing in this section is the paper's claim. Mean ± sample SD over seeds (ddof=1).",
        "",
        "| method | n | return first -> last (means) | " + " | ".join(titles[k] for k in keys) + " |",
        "|" + "---|" * (len(keys) + 3),
    ]
    for m in methods:
        first, last = (seed_statistics(_values(table, m, k)).mean for k in ("return_first", "return_last"))
        cells = [seed_statistics(_values(table, m, k)).format() for k in keys]
        lines.append(f"| {m} | {int((table['method'] == m).sum())} | {first:.3f} -> {last:.3f} | " + " | ".join(cells) + " |")
    lines.append("")
    if comparisons and all(c.meaningful for c in comparisons.values()):
        lines += [
            *COMPARISON_HEADER,
            *(_comparison_row(titles[k], comp) for k, comp in comparisons.items()),
            "",
            "These rows are further measures on the cells compared above, on the training distribution: with several "
            "measures tested on the same cells, one p below 0.05 among them is weaker evidence than it reads alone.",
            "",
        ]
    lines += [
        "Per seed (return first -> last, mean over env steps):",
        "",
        *(
            f"- {r['method']}/seed_{r['seed']}: {r['return_first']:.3f} -> {r['return_last']:.3f}, mean {r['return_mean']:.3f}"
            for _, r in table.iterrows()
        ),
        "",
    ]
    return lines, comparisons


def progress_section(out_dir: Path, unfinished: list[dict[str, Any]], env_id: str) -> tuple[list[str], list[str]]:
    """Learning curves of the cells still running (long runs grow over days): a table of their
    evaluations and a figure ``progress.png``. Not part of the comparison: only finished cells are.

    :return: the markdown lines and the figure paths.
    """
    from sb3_causaldyna.evaluation.plots import plot_learning_curves

    # AUCRatio (in the legend) needs at least one evaluation after step 0
    growing = [c for c in unfinished if c["curve"] is not None and len(c["curve"]) and c["curve"]["timesteps"].max() > 0]
    figure_path = out_dir / "progress.png"
    if not growing:
        # the last cells have finished: a figure left from an earlier report would show curves it no longer lists
        figure_path.unlink(missing_ok=True)
        return [], []
    lines = ["## Progress of unfinished cells", ""]
    lines.append("Their evaluations so far (not compared: a comparison needs finished cells with equal budgets).")
    lines.append("")
    for c in growing:
        curve = c["curve"]
        columns = [k for k in curve.columns if k == "timesteps" or k.startswith(("fsr_", "return_", "reward_"))]
        lines += [f"{c['algo']}/seed_{c['seed']}:", "", "| " + " | ".join(columns) + " |"]
        lines.append("|" + "---:|" * len(columns))
        lines += [
            "| " + " | ".join(f"{int(row[k]):,}" if k == "timesteps" else f"{float(row[k]):.3f}" for k in columns) + " |"
            for _, row in curve.iterrows()
        ]
        lines.append("")
    curves = pd.concat([c["curve"].assign(method=c["algo"], seed=c["seed"]) for c in growing], ignore_index=True)
    # FSR panels only (the plot's axis is FSR); returns and reward terms are in the table
    panels = [k for k in curves.columns if k.startswith("fsr_")]
    figure = plot_learning_curves(
        curves,
        figure_path,
        panels,
        titles=CURVE_TITLES,
        suptitle=f"{env_id}: unfinished cells so far",
    )
    return lines, [figure]


def cell_cpu_models(result: Mapping[str, Any]) -> list[str]:
    """The CPU models a cell ran on, in order: each session's ``cpu_model`` with its torch kernel level where
    recorded (``AMD EPYC (AVX512)``); for records older than that field, the finished cell's ``machine`` (its last
    session's)."""
    models = [_cpu_name(s) for s in result.get("sessions", []) if s.get("cpu_model")]
    if not models and result.get("machine", {}).get("cpu_model"):
        models = [_cpu_name(result["machine"])]
    return list(dict.fromkeys(models))


def _cpu_name(record: Mapping[str, Any]) -> str:
    capability = record.get("cpu_capability")
    return f"{record['cpu_model']} ({capability})" if capability else str(record["cpu_model"])


def machines_line(cells: Sequence[Mapping[str, Any]]) -> str:
    """One sentence on the machines: the CPU model, or, where cells ran on several, which cells ran on which."""
    by_model: dict[str, list[str]] = {}
    unknown = []
    for c in cells:
        name = f"{c['algo']}/seed_{c['seed']}"
        models = cell_cpu_models(c["result"])
        for model in models:
            by_model.setdefault(model, []).append(name)
        if not models:
            unknown.append(name)
    cores = sorted({c["result"]["machine"]["cpu_count"] for c in cells if "machine" in c["result"]})
    cores_text = f" ({'/'.join(map(str, cores))} cores)" if cores else ""
    # unfinished cells of code older than the per-session record name no CPU until they finish
    missing = f" Not recorded (yet) for {', '.join(unknown)}." if unknown and by_model else ""
    if len(by_model) <= 1:
        return f"Machine: {next(iter(by_model), 'not recorded')}{cores_text}.{missing}"
    return (
        f"Machines{cores_text}: "
        + "; ".join(f"{model} ({', '.join(names)})" for model, names in by_model.items())
        + ". Exact float results differ across CPU models, so a cell is bit for bit reproducible only on the CPU it ran on."
        + missing
    )


def _title_section(folder: _Folder) -> list[str]:
    """The title, the paper task (or that there is none) and how many cells finished."""
    experiment, cells = folder.experiment, folder.cells
    lines = [f"# {folder.protocol} experiment on {folder.env_id}", ""]
    lines.append(
        f"Paper task: {paper.PAPER_TASK_NAMES[folder.task]} (paper section 5.{folder.paper_section}; its budget "
        f"{folder.paper_steps:,} env steps, {folder.paper_seeds} seeds per method)."
        if folder.task
        else f"{folder.env_id}: {paper.NO_COUNTERPART} (it is this package's fast test env)."
    )
    # the grid the runner was asked for (every invocation's methods x seeds) and any cell found beyond it
    planned = {(a, int(s)) for a in experiment.get("algos", []) for s in experiment.get("seeds", [])}
    planned |= {(c["algo"], c["seed"]) for c in cells}
    started = f" ({len(cells)} started)" if len(cells) < len(planned) else ""
    return [*lines, "", f"Cells finished: {len(folder.done)} of {len(planned)}{started}.", ""]


def _notes_section(out_dir: Path) -> list[str]:
    """``Notes``: the folder's hand-written :data:`NOTES_FILE`, verbatim; nothing when it is missing or blank."""
    path = out_dir / NOTES_FILE
    text = path.read_text(encoding="utf-8").strip() if path.is_file() else ""
    if not text:
        return []
    return ["## Notes", "", f"Written by hand beside the records (`{NOTES_FILE}`), not by the runner:", "", text, ""]


def _findings_section(folder: _Folder, res: _Results, return_comparisons: dict[str, SeedComparison]) -> list[str]:
    """``What this shows``: what the folder supports, in plain sentences."""
    table, view, headline = res.table, folder.view, folder.view["headline"]
    lines = ["## What this shows", ""]
    if res.compared:
        lines += [f"- {_verdict(res.titles[key], comp)}" for key, comp in res.comparisons.items()]
    else:
        lines.append("- CausalDyna and MBPO are not both in this folder: no comparison between them.")
    no_learning = [
        m
        for m in folder.methods
        if seed_statistics(_values(table, m, "curve_last")).mean <= seed_statistics(_values(table, m, "curve_first")).mean
    ]
    if no_learning:
        lines.append(
            f"- {', '.join(no_learning)}: the final learning-curve FSR ({CURVE_TITLES[view['learning']]}) is not above the "
            "untrained policy's at the first evaluation: no learning is visible at this budget."
        )
    if res.compared and all(v == 0 for m in ("causaldyna", "mbpo") for v in _values(table, m, headline)):
        lines.append(
            f"- {res.titles[headline]} is 0 in every CausalDyna and MBPO cell: the test above compares zeros, and nothing "
            "about the paper's claim can be read from it at this budget."
        )
    if "return_last" in return_comparisons:
        title = "Evaluation return at the last evaluation (not the paper's measure)"
        lines.append("- " + _verdict(title, return_comparisons["return_last"]))
    lines.append(f"- {_budget_sentence(res.steps, folder.paper_steps, folder.paper_seeds, res.n_by_method)}")
    if folder.task is None:
        lines.append(
            "- The paper has no such env: this folder can show whether the mechanism helps here, not whether the "
            "paper's TriFinger numbers hold."
        )
    lines.append("")
    if len(res.steps) > 1:
        lines += ["**Warning: the finished cells have different budgets; their AUCRatios are not comparable.**", ""]
    return lines


def _summary_section(folder: _Folder, res: _Results) -> list[str]:
    """``Results``: mean ± SD over seeds per method, and what the measures are."""
    learning = folder.view["learning"]
    header = ["method", "n", *(res.titles[k] for k in res.keys), f"curve FSR first -> last ({learning})"]
    lines = [
        "## Results: mean ± sample SD over seeds (ddof=1)",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for m in folder.methods:
        first, last = (seed_statistics(_values(res.table, m, k)).mean for k in ("curve_first", "curve_last"))
        row = [m, str(res.n_by_method[m]), *(res.stats[(m, k)].format() for k in res.keys), f"{first:.3f} -> {last:.3f}"]
        lines.append("| " + " | ".join(row) + " |")
    protocol_note = (
        "Out of distribution the headline is the unseen FSR above the training range: the paper's test range "
        "(heavier objects, higher friction); values below the training range are reported apart. "
        if folder.protocol == "ood"
        else "Head-tail gap: head FSR minus tail FSR, per seed. "
    )
    return [
        *lines,
        "",
        "FSR of an episode: mean fractional success over its last 20 steps. Group FSR: final sweep, mean over the "
        "group's values of the per-value mean (each value counts the same). "
        + protocol_note
        + f"AUCRatio: paper Eq. 2 over env steps 1..N with N = the cell's budget ({res.budget}), "
        "piecewise-constant curve (each evaluation holds until the next). The last column is the learning curve's "
        f"first evaluation (step {int(res.table['curve_first_step'].min()):,}, the untrained policy) and last one.",
        "",
    ]


def _comparison_section(folder: _Folder, res: _Results) -> list[str]:
    """``CausalDyna vs MBPO``: the tests, or why there are none."""
    lines = ["## CausalDyna vs MBPO", ""]
    if not res.compared:
        return [*lines, "Not both methods in this folder.", ""]
    if not all(c.meaningful for c in res.comparisons.values()):
        return [
            *lines,
            f"CausalDyna n = {res.n_by_method['causaldyna']}, MBPO n = {res.n_by_method['mbpo']}: fewer than "
            f"{MIN_SEEDS_FOR_COMPARISON} seeds per method, **the comparison is not meaningful**. No test, interval or "
            "percentage is given; the per-seed values are below.",
            "",
        ]
    return [
        *lines,
        *COMPARISON_HEADER,
        *(_comparison_row(res.titles[k], comp) for k, comp in res.comparisons.items()),
        "",
        f"The headline measure is {res.titles[folder.view['headline']]}, the paper's; the AUCRatio rows are "
        "further measures on the same cells, not separate evidence. The exact test's p accounts for ties "
        "(the permutation distribution of U with midranks); 'smallest possible' is the p of a complete "
        "separation of the two methods' seeds at these seed counts. The relative change is the difference "
        "over MBPO's mean; read it with the interval and the test beside it.",
        "",
    ]


def _paper_section(folder: _Folder, res: _Results) -> list[str]:
    """``The paper's numbers beside ours`` (for an env that is no paper task: what the paper reports on its tasks)."""
    protocol, env_id = folder.protocol, folder.env_id
    lines = ["## The paper's numbers beside ours", ""]
    if folder.task is None:
        return [
            *lines,
            f"{env_id} is not a paper task. For reference, what the paper reports for this protocol on its TriFinger "
            f"tasks (section 5.{folder.paper_section}):",
            "",
            *(f"- {paper.PAPER_TASK_NAMES[t]}: {' '.join(paper.PAPER_NOTES[protocol][t])}" for t in paper.PAPER_TASKS),
            "",
        ]
    lines += [
        f"| measure | method | ours at {res.budget} env steps (mean ± SD, n) | "
        f"paper at our budget | paper at {folder.paper_steps:,} env steps ({folder.paper_seeds} seeds) |",
        "|---|---|---|---|---|",
    ]
    for key in (k for k in res.keys if k in PAPER_METRICS or k == res.auc_keys[0]):
        metric = PAPER_METRICS.get(key, "auc_ratio")
        for m in folder.methods:
            st = res.stats[(m, key)]
            ours = st.format() if st.n == 1 else f"{st.format()} (n={st.n})"  # format() names n=1 itself
            lines.append(
                f"| {res.titles[key]} | {m} | {ours} | not in the text (figures only) | {paper.paper_value(protocol, env_id, metric, m)} |"
            )
    return [*lines, "", *(f"- Paper: {note}" for note in paper.paper_notes(protocol, env_id)), ""]


def _per_seed_section(folder: _Folder, res: _Results) -> list[str]:
    """``Per-seed values``: one row per finished cell."""
    keys, learning = res.keys, folder.view["learning"]
    lines = [
        "## Per-seed values",
        "",
        "| method | seed | env steps | " + " | ".join(res.titles[k] for k in keys) + f" | curve first -> last ({learning}) |",
        "|" + "---|" * (len(keys) + 4),
    ]
    for _, r in res.table.iterrows():
        values = " | ".join("n/a" if pd.isna(r[k]) else f"{r[k]:.3f}" for k in keys)
        lines.append(
            f"| {r['method']} | {r['seed']} | {r['env_steps']:,} | {values} | {r['curve_first']:.3f} -> {r['curve_last']:.3f} |"
        )
    return [*lines, ""]


def _setup_section(folder: _Folder) -> list[str]:
    """``Setup``: the overrides, each method's hyperparameters, versions, machines, wall times and the commands run."""
    experiment, done = folder.experiment, folder.done
    lines = ["## Setup", "", f"Overrides (`--hyperparams`): {experiment.get('overrides') or 'none'}."]
    for algo, applied in (experiment.get("overrides_applied") or {}).items():
        lines.append(f"- applied to {algo}: {applied or 'none'}")
    execution = execution_overrides(experiment.get("overrides") or {})
    if execution:
        lines.append(
            f"- execution settings, every method (not part of a cell's identity; SB3's SAC gets them through "
            f"`MatmulBackendCallback` around its `train()`): {execution}"
        )
    lines.append("")
    for c in done:
        if c["seed"] == min(d["seed"] for d in done if d["algo"] == c["algo"]):
            lines.append(f"- {c['algo']} hyperparameters: `{c['result']['hyperparams']}`")
    lines.append("")
    if done:
        lines.append(f"Versions: {done[0]['result']['versions']}. {machines_line(folder.cells)}")
        walls = ", ".join(f"{c['algo']}/seed_{c['seed']} {c['result']['wall_time_s']:.0f}" for c in done)
        lines += [f"Wall time per cell (s): {walls}.", ""]
    lines += ["Commands run in this folder (a resume repeats the command):", ""]
    starts: dict[str, list[str]] = {}
    for inv in experiment.get("invocations", []):
        starts.setdefault(inv["command"], []).append(str(inv.get("started", "?")))
    for command, times in starts.items():
        when = f"started {times[0]}" if len(times) == 1 else f"{len(times)} times, {times[0]} to {times[-1]}"
        lines += [f"    {command}", "", f"  ({when})", ""]
    return lines


def _results_sections(folder: _Folder) -> tuple[list[str], list[str]]:
    """The sections on the finished cells, and their figures.

    :return: the markdown lines and the figure paths.
    """
    if not folder.done:
        return ["No finished cell yet.", ""], []
    res = _results(folder)
    returns = return_table(folder.done)
    return_lines, return_comparisons = return_section(returns, folder.methods) if returns is not None else ([], {})
    lines = [
        *_findings_section(folder, res, return_comparisons),
        *_summary_section(folder, res),
        *_comparison_section(folder, res),
        *return_lines,
        *_paper_section(folder, res),
        *_per_seed_section(folder, res),
    ]
    return lines, _figures(folder, res)


def build_report(out_dir: str | Path) -> Path:
    """Write the plots and ``report.md`` of an experiment folder; return the path of ``report.md``.

    :param out_dir: a folder written by :func:`sb3_causaldyna.experiments.runner.run_experiment`.
    """
    folder = _read_folder(Path(out_dir))
    result_lines, figures = _results_sections(folder)
    unfinished = folder.unfinished
    progress_lines, progress_figures = progress_section(folder.out_dir, unfinished, folder.env_id)
    figures += progress_figures
    learning = folder.view["learning"]
    lines = [*_title_section(folder), *_notes_section(folder.out_dir), *result_lines]
    lines += milestones_section(folder.cells, learning, CURVE_TITLES.get(learning, learning))
    lines += ["## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figures] + [""]
    lines += progress_lines
    if unfinished:
        lines += ["## Unfinished cells", "", *(_unfinished_line(c) for c in unfinished), ""]
    lines += _setup_section(folder)
    report = folder.out_dir / "report.md"
    report.write_text("\n".join(lines))
    return report
