"""Tests of the report's statistics, the paper's numbers and the plots' labels, on small synthetic experiment folders."""

from __future__ import annotations

import itertools
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import LineCollection
from scipy import stats

from sb3_causaldyna.evaluation import compare_seeds, mean_std, metrics, seed_statistics, support_group_fsr
from sb3_causaldyna.evaluation import plots as plots_module
from sb3_causaldyna.experiments import build_report, paper

MASSES = (0.01, 0.02, 0.03, 0.04, 0.05, 0.07, 0.1)  # one value below the training range 0.015-0.045


def write_folder(
    out: Path, protocol: str, env_id: str, support: tuple[float, float], cells: dict[tuple[str, int], dict], steps: int = 3000
) -> Path:
    """A finished experiment folder as the runner writes it, with chosen numbers.

    ``cells[(algo, seed)]``: ``{"sweep": {value: fsr}, "auc": {column: value}, "summary": {...}}``; the
    learning curve rises linearly from 0.1 to the cell's last AUCRatio column value.
    """
    algos = list(dict.fromkeys(a for a, _ in cells))
    seeds = sorted({s for _, s in cells})
    (out).mkdir(parents=True)
    experiment = {"protocol": protocol, "env_id": env_id, "algos": algos, "seeds": seeds, "training_support": list(support)}
    experiment["invocations"] = [{"command": "causaldyna-experiment (synthetic)"}]
    (out / "experiment.json").write_text(json.dumps(experiment))
    prop = "friction" if "Friction" in env_id else "mass"
    for (algo, seed), cell in cells.items():
        d = out / algo / f"seed_{seed}"
        d.mkdir(parents=True)
        pd.DataFrame([{"property": prop, "value": v, "fsr": f, "episode": 0} for v, f in cell["sweep"].items()]).to_csv(
            d / "sweep.csv", index=False
        )
        columns = ("fsr_train", "fsr_test") if protocol == "ood" else ("fsr_train", "fsr_head", "fsr_tail", "fsr_all")
        curve = pd.DataFrame({"timesteps": [0, steps // 2, steps]})
        for col in columns:
            curve[col] = [0.1, 0.3, cell["auc"].get(col, 0.5)]
        curve.to_csv(d / "learning_curve.csv", index=False)
        result = {
            "status": "finished",
            "num_timesteps": steps,
            "total_timesteps": steps,
            "wall_time_s": 1.0,
            "sweep_summary": cell.get("summary", {}),
            "auc_ratio": {col: cell["auc"].get(col, 0.5) for col in columns},
            "versions": {"python": "3"},
            "machine": {"cpu_model": "test", "cpu_count": 1},
            "hyperparams": {"seed": seed},
        }
        (d / "result.json").write_text(json.dumps(result))
    return out


def ood_cells(n_seeds: int, cd_unseen: list[float], mbpo_unseen: list[float]) -> dict[tuple[str, int], dict]:
    """OOD cells: seen masses at 0.8, the mass below the range at 0.0, the masses above it at the given unseen FSR."""
    cells = {}
    for algo, unseen in (("causaldyna", cd_unseen), ("mbpo", mbpo_unseen)):
        for seed in range(n_seeds):
            sweep = {v: (0.0 if v < 0.015 else 0.8 if v <= 0.045 else unseen[seed]) for v in MASSES}
            cells[(algo, seed)] = {"sweep": sweep, "auc": {"fsr_train": 0.4 + 0.01 * seed, "fsr_test": unseen[seed] / 2}}
    return cells


def unbalanced_cells(cd_tail: list[float], mbpo_tail: list[float]) -> dict[tuple[str, int], dict]:
    cells = {}
    for algo, tails in (("causaldyna", cd_tail), ("mbpo", mbpo_tail)):
        for seed, tail in enumerate(tails):
            cells[(algo, seed)] = {
                "sweep": {0.002: tail, 0.01: 0.9, 0.05: tail},
                "auc": {"fsr_all": tail / 2},
                "summary": {"head": 0.9, "tail": tail},
            }
    return cells


def section(report: str, title: str) -> str:
    """The text of one ``## title`` section of a report."""
    return report.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


@pytest.fixture
def captured_figures(monkeypatch):
    """The figures the report draws, kept open for inspection (each is still saved as the report saves it)."""
    figures = {}

    def keep(fig, out_path):
        figures[Path(out_path).name] = fig
        fig.tight_layout()
        fig.savefig(out_path, dpi=40)  # as the report saves it, but left open
        return str(out_path)

    monkeypatch.setattr(plots_module, "save_figure", keep)
    yield figures
    import matplotlib.pyplot as plt

    for fig in figures.values():
        plt.close(fig)


def legend_labels(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def all_text(fig) -> str:
    """Every text drawn on the figure's axes, line breaks (from wrapping) as spaces."""
    return " ".join(" ".join(t.get_text().split()) for ax in fig.axes for t in ax.texts)


# --- statistics ---


def test_mean_std_is_the_sample_sd_and_says_n():
    values = [0.1, 0.4, 0.5, float("nan"), 0.8]
    mean, sd = mean_std(values)
    assert mean == pytest.approx(0.45) and sd == pytest.approx(np.std([0.1, 0.4, 0.5, 0.8], ddof=1))
    assert sd > np.std([0.1, 0.4, 0.5, 0.8])  # not the population SD
    one = seed_statistics([0.3])
    assert one.n == 1 and math.isnan(one.sd) and one.format() == "0.300 (no SD: n=1)"
    assert seed_statistics([]).format() == "n/a" and seed_statistics([0.1, 0.3]).format() == "0.200 ± 0.141"


def test_compare_seeds_exact_rank_test_welch_interval_and_small_n():
    a, b = [0.8, 0.7, 0.9, 0.75, 0.85], [0.5, 0.1, 0.6, 0.4, 0.65]
    comp = compare_seeds(a, b)
    assert comp.meaningful and comp.u_statistic == 25.0
    assert comp.u_pvalue == pytest.approx(2 / math.comb(10, 5)) and comp.u_min_pvalue == pytest.approx(2 / 252)
    # Welch's interval by hand
    va, vb = np.var(a, ddof=1) / 5, np.var(b, ddof=1) / 5
    df = (va + vb) ** 2 / (va**2 / 4 + vb**2 / 4)
    half = stats.t.ppf(0.975, df) * math.sqrt(va + vb)
    diff = np.mean(a) - np.mean(b)
    assert comp.difference == pytest.approx(diff) and comp.welch_df == pytest.approx(df)
    assert (comp.ci_low, comp.ci_high) == pytest.approx((diff - half, diff + half))
    assert comp.relative == pytest.approx(diff / np.mean(b))

    # ties: the exact p is the permutation distribution of U with midranks, enumerated here by brute force
    a, b = [0.2, 0.5, 0.5, 0.7], [0.1, 0.2, 0.5, 0.3]
    pooled = np.array(a + b)
    ranks = stats.rankdata(pooled)
    u_of = [ranks[list(idx)].sum() - 4 * 5 / 2 for idx in itertools.combinations(range(8), 4)]
    u_obs = ranks[:4].sum() - 10
    centre = 8.0
    p_brute = np.mean([abs(u - centre) >= abs(u_obs - centre) - 1e-12 for u in u_of])
    assert compare_seeds(a, b).u_pvalue == pytest.approx(p_brute)

    # below three seeds per method: no test, interval or relative change
    small = compare_seeds([0.9, 0.8], [0.1, 0.2, 0.3])
    assert not small.meaningful and small.difference == pytest.approx(0.65)
    assert all(math.isnan(x) for x in (small.u_pvalue, small.ci_low, small.ci_high, small.relative, small.welch_pvalue))
    assert metrics.MIN_SEEDS_FOR_COMPARISON == 3
    with pytest.raises(ValueError, match="confidence=1.5"):
        compare_seeds(a, b, confidence=1.5)


def test_support_group_fsr_splits_unseen_below_and_above():
    sweep = pd.DataFrame({"value": [0.01, 0.015, 0.03, 0.045, 0.06, 0.1, 0.1], "fsr": [0.0, 0.9, 0.7, 0.5, 0.4, 0.2, 0.0]})
    groups = support_group_fsr(sweep, (0.015, 0.045))
    assert groups["seen"] == pytest.approx(0.7) and groups["unseen_below"] == pytest.approx(0.0)
    assert groups["unseen_above"] == pytest.approx((0.4 + 0.1) / 2)
    assert groups["unseen"] == pytest.approx((0.0 + 0.4 + 0.1) / 3)
    assert math.isnan(support_group_fsr(sweep[sweep["value"] >= 0.015], (0.015, 0.045))["unseen_below"])


# --- the paper's numbers ---


def test_paper_numbers_budgets_and_notes():
    assert paper.paper_number("ood", "PickingMass-v0", "unseen", "mbpo") == 0.37
    assert paper.paper_number("ood", "PickingMass-v0", "unseen", "causaldyna") == 0.47
    assert paper.paper_number("ood", "PushingMass-v0", "unseen", "causaldyna") == 0.87
    assert paper.paper_number("ood", "PushingFriction-v0", "unseen", "causaldyna") is None  # "similar": words only
    assert paper.paper_value("ood", "PushingFriction-v0", "unseen", "mbpo").startswith("similar")
    assert paper.paper_number("unbalanced", "PickingMassUnbalanced-v0", "tail", "causaldyna") == 0.73
    assert paper.paper_value("unbalanced", "PickingMassUnbalanced-v0", "head_tail_gap", "mbpo") == "0.20-0.30"
    assert paper.paper_value("unbalanced", "PushingMassUnbalanced-v0", "tail", "mbpo") == paper.NOT_REPORTED
    assert paper.paper_value("unbalanced", "PuckMassUnbalanced-v0", "tail", "mbpo") == paper.NO_COUNTERPART
    assert paper.paper_budget("ood", "PickingMass-v0") == 1_200_000 and paper.paper_budget("ood", "PushingMass-v0") == 600_000
    assert {paper.paper_budget("unbalanced", f"{t}Unbalanced-v0") for t in paper.PAPER_TASKS} == {600_000}
    assert paper.PAPER_SEEDS == {"ood": 5, "unbalanced": 6}
    assert "Picking Mass" in " ".join(paper.paper_notes("ood", "PushingMass-v0"))  # the text's naming slip is stated


# --- the report ---


def test_report_gives_per_seed_values_sample_sd_tests_and_the_paper(tmp_path, captured_figures):
    cd, mbpo = [0.6, 0.7, 0.65, 0.75, 0.8], [0.2, 0.3, 0.1, 0.5, 0.4]
    out = write_folder(tmp_path / "exp", "ood", "PushingMass-v0", (0.015, 0.045), ood_cells(5, cd, mbpo))
    report = build_report(out).read_text()

    results = section(report, "Results: mean ± sample SD over seeds (ddof=1)")
    assert "| causaldyna | 5 |" in results and f"{np.mean(cd):.3f} ± {np.std(cd, ddof=1):.3f}" in results
    assert "unseen FSR below (< 0.015)" in results and "| 0.000 ± 0.000 |" in results  # the lighter mass, apart
    per_seed = section(report, "Per-seed values")
    for seed, value in enumerate(mbpo):
        assert re.search(rf"\| mbpo \| {seed} \| 3,000 \| 0\.800 \| 0\.000 \| {value:.3f} \|", per_seed)

    comparison = section(report, "CausalDyna vs MBPO")
    headline = next(line for line in comparison.splitlines() if line.startswith("| unseen FSR above (> 0.045)"))
    # the percentage sits beside the interval and both tests
    diff = np.mean(cd) - np.mean(mbpo)
    assert f"+{100 * diff / np.mean(mbpo):.0f}%" in headline and f"{diff:+.3f} [" in headline
    assert "U = 25.0, p = 0.008" in headline and "t = " in headline
    shows = section(report, "What this shows")
    assert "CausalDyna is above MBPO" in shows and "exact Mann-Whitney p = 0.008, n = 5 vs 5" in shows
    assert "3,000 env steps per cell (0.5% of the paper's 600,000)" in shows and "Not the same budget" in shows

    beside = section(report, "The paper's numbers beside ours")
    assert "paper at 600,000 env steps (5 seeds)" in beside
    assert re.search(r"\| unseen FSR above \(> 0.045\) \| causaldyna \| .* \| 0\.87 \|", beside)
    assert re.search(r"\| unseen FSR above \(> 0.045\) \| mbpo \| .* \| 0\.70 \|", beside)
    assert "converges as fast as MBPO" in beside

    # the sweep plot: both boundaries labelled by the side they separate, the unit, the paper's lines
    sweep_ax = captured_figures["fsr_sweep.png"].axes[0]
    boundary_text = {round(t.get_position()[0], 4): t.get_text().strip() for t in sweep_ax.texts if "|" in t.get_text()}
    assert boundary_text == {0.015: "unseen | seen", 0.045: "seen | unseen"}
    assert sweep_ax.get_xlabel() == "object mass (kg)"
    paper_lines = [c for c in sweep_ax.collections if isinstance(c, LineCollection) and "paper" in c.get_label()]
    drawn = {c.get_label().split(": ")[1]: c.get_segments()[0] for c in paper_lines}
    assert set(drawn) == {"causaldyna 0.87", "mbpo 0.70"}
    np.testing.assert_allclose(drawn["causaldyna 0.87"], [[0.045, 0.87], [0.1, 0.87]])  # over the unseen range
    labels = legend_labels(sweep_ax)
    assert any(lbl.startswith("causaldyna (n=5, unseen > 0.045") for lbl in labels)
    assert sweep_ax.get_legend().get_title().get_text() == "mean ± sample SD over seeds (ddof=1)"

    curves = captured_figures["learning_curves.png"]
    assert all(any("n=5, AUCRatio" in lbl for lbl in legend_labels(ax)) for ax in curves.axes)
    assert "CausalDyna converges as fast as MBPO" in all_text(curves) and "exact Mann-Whitney p" in all_text(curves)


def test_report_below_three_seeds_says_not_meaningful_and_claims_no_percentage(tmp_path):
    out = write_folder(tmp_path / "exp", "ood", "PuckMass-v0", (0.015, 0.045), ood_cells(2, [0.9, 0.8], [0.1, 0.2]))
    report = build_report(out).read_text()
    assert "comparison is not meaningful" in section(report, "What this shows")
    assert "**the comparison is not meaningful**" in section(report, "CausalDyna vs MBPO")
    for title in ("What this shows", "CausalDyna vs MBPO", "Results: mean ± sample SD over seeds (ddof=1)"):
        assert not re.search(r"[+-]\d+%", section(report, title)), title
    assert "p = " not in section(report, "CausalDyna vs MBPO")
    assert "| causaldyna | 2 |" in report and "no paper counterpart" in report


def test_report_says_n_once_and_lists_a_resumed_command_once_with_its_sessions(tmp_path):
    out = write_folder(tmp_path / "exp", "unbalanced", "PushingMassUnbalanced-v0", (0.01, 0.05), unbalanced_cells([0.4], [0.2]))
    experiment = json.loads((out / "experiment.json").read_text())
    run, other = "causaldyna-experiment unbalanced --out X", "causaldyna-experiment unbalanced --out X --n-jobs 1"
    starts = ["2026-12-19T21:32:00", "2026-12-20T00:34:16", "2026-12-20T03:00:00"]
    experiment["invocations"] = [{"command": c, "started": t} for c, t in zip((run, other, run), starts, strict=True)]
    (out / "experiment.json").write_text(json.dumps(experiment))
    report = build_report(out).read_text()
    beside = section(report, "The paper's numbers beside ours")
    assert "| tail FSR | causaldyna | 0.400 (no SD: n=1) |" in beside and "(n=1) (n=1)" not in report
    commands = report.split("Commands run in this folder", 1)[1]
    assert commands.count(f"    {run}\n") == 1 and commands.count(f"    {other}\n") == 1
    assert "(2 times, 2026-12-19T21:32:00 to 2026-12-20T03:00:00)" in commands
    assert "(started 2026-12-20T00:34:16)" in commands


def test_report_unbalanced_draws_the_paper_on_the_bars_and_curves(tmp_path, captured_figures):
    cd, mbpo = [0.7, 0.75, 0.8], [0.3, 0.72, 0.5]
    out = write_folder(tmp_path / "exp", "unbalanced", "PickingMassUnbalanced-v0", (0.002, 0.05), unbalanced_cells(cd, mbpo))
    report = build_report(out).read_text()
    shows = section(report, "What this shows")
    assert "no difference between CausalDyna and MBPO is shown" in shows
    assert "cannot reach p < 0.05 at all (smallest possible p 0.100)" in shows
    beside = section(report, "The paper's numbers beside ours")
    assert "paper at 600,000 env steps (6 seeds)" in beside and "| 0.73 |" in beside and "| 0.20-0.30 |" in beside
    assert "about 17% above MBPO" in beside

    bars = captured_figures["head_tail.png"].axes[0]
    # the paper's tail FSR as diamonds; the head it implies (tail + gap) as a point (CausalDyna) and a range (MBPO)
    diamonds = sorted(round(float(y), 3) for line in bars.lines if line.get_marker() == "D" for y in line.get_ydata())
    assert diamonds == [0.56, 0.73, 0.76, 0.83, 0.86]
    ranges = [seg for c in bars.collections if isinstance(c, LineCollection) for seg in c.get_segments()]
    assert any(np.allclose(sorted(seg[:, 1]), [0.76, 0.86]) for seg in ranges)
    assert any(lbl.startswith("paper, 600,000 env steps") for lbl in legend_labels(bars))
    assert any(lbl.startswith("causaldyna (n=3, tail") for lbl in legend_labels(bars))

    sweep_ax = captured_figures["fsr_sweep.png"].axes[0]
    assert not [t for t in sweep_ax.texts if "|" in t.get_text()]  # no seen/unseen boundary in this protocol
    assert {c.get_label() for c in sweep_ax.collections if "paper" in c.get_label()} == {
        "paper, 600,000 env steps, tail FSR: causaldyna 0.73",
        "paper, 600,000 env steps, tail FSR: mbpo 0.56",
    }
    assert "about 17% above MBPO's" in all_text(captured_figures["learning_curves.png"])


# --- the plots ---


def test_sweep_plot_labels_units_and_sample_sd_band():
    import matplotlib.pyplot as plt

    sweep = pd.DataFrame(
        [
            {"method": "mbpo", "seed": s, "property": "friction", "value": v, "fsr": f}
            for s, f in ((0, 0.2), (1, 0.4))
            for v in (0.3, 0.6, 0.8)
        ]
    )
    fig, ax = plt.subplots()
    try:
        plots_module.draw_fsr_sweep(ax, sweep, seen_range=(0.3, 0.6), paper_values={"mbpo": 0.5}, note="a note")
        assert ax.get_xlabel() == "friction coefficient"
        # the low end is the first swept value: no boundary there; the high end reads seen | unseen
        assert [t.get_text().strip() for t in ax.texts if "|" in t.get_text()] == ["seen | unseen"]
        band = next(c for c in ax.collections if not isinstance(c, LineCollection))
        top = band.get_paths()[0].vertices[:, 1].max()
        assert top == pytest.approx(0.3 + np.std([0.2, 0.4], ddof=1))  # mean ± sample SD
        assert any(t.get_text() == "a note" for t in ax.texts)
        assert legend_labels(ax) == ["mbpo (n=2)", "paper: mbpo 0.50"]
        with pytest.raises(ValueError, match="seen_range"):
            plots_module.draw_fsr_sweep(ax, sweep, seen_range=(0.6, 0.3))
        with pytest.raises(ValueError, match="spread='sd'"):
            plots_module.draw_fsr_sweep(ax, sweep, spread="sd")
    finally:
        plt.close(fig)
    assert plots_module.property_axis_label("mass") == "object mass (kg)"


def test_report_shows_the_curves_of_unfinished_cells_so_far(tmp_path):
    """Long runs grow for days: their evaluations so far are in the report (table and progress.png),
    and they enter no comparison."""
    out = write_folder(tmp_path / "exp", "ood", "PuckMass-v0", (0.015, 0.045), ood_cells(3, [0.9, 0.8, 0.7], [0.1, 0.2, 0.3]))
    running = out / "sac" / "seed_0"
    running.mkdir(parents=True)
    pd.DataFrame(
        {"timesteps": [0, 1000], "fsr_train": [0.0, 0.25], "fsr_test": [0.0, 0.125], "return_train": [-3.0, 1.5]}
    ).to_csv(running / "learning_curve.csv", index=False)
    (running / "result.json").write_text(json.dumps({"status": "running", "num_timesteps": 1000, "total_timesteps": 5000}))
    report = build_report(out).read_text()
    progress = section(report, "Progress of unfinished cells")
    assert "| 1,000 | 0.250 | 0.125 | 1.500 |" in progress
    assert "![progress](progress.png)" in report and (out / "progress.png").is_file()
    assert "| sac |" not in section(report, "Results: mean ± sample SD over seeds (ddof=1)")
    # the result of a running cell holds where its session started; how far it got comes from its curve
    unfinished = section(report, "Unfinished cells")
    assert (
        "- sac/seed_0: running (as last recorded), its current session from step 1,000; evaluated to 1,000 of 5,000 steps"
        in unfinished
    )
    # the count is of the planned grid (experiment.json's methods x seeds, and any cell beyond it), not of the cells started
    assert "Cells finished: 6 of 7." in report
    experiment = json.loads((out / "experiment.json").read_text())
    (out / "experiment.json").write_text(json.dumps({**experiment, "algos": [*experiment["algos"], "sac"]}))
    pd.DataFrame({"timesteps": [0, 1000, 2000], "fsr_train": [0.0, 0.25, 0.5], "fsr_test": [0.0, 0.1, 0.2]}).to_csv(
        running / "learning_curve.csv", index=False
    )
    (running / "result.json").write_text(json.dumps({"status": "interrupted", "num_timesteps": 1500, "total_timesteps": 5000}))
    report = build_report(out).read_text()
    assert "Cells finished: 6 of 9 (7 started)." in report
    assert "- sac/seed_0: interrupted at step 1,500; evaluated to 2,000 of 5,000 steps" in section(report, "Unfinished cells")
    # once no cell is unfinished, the progress figure of an earlier report goes with its section
    shutil.rmtree(running)
    report = build_report(out).read_text()
    assert "Progress of unfinished cells" not in report and not (out / "progress.png").exists()


def test_report_gives_the_evaluation_return_beside_fsr_and_says_when_the_headline_is_all_zeros(tmp_path):
    """At a budget where no cell scores, FSR comparisons compare zeros; the return (a measure the paper does not
    report, labelled so) is where progress shows."""
    tails = [0.0, 0.0, 0.0]
    out = write_folder(tmp_path / "exp", "unbalanced", "PushingMassUnbalanced-v0", (0.01, 0.05), unbalanced_cells(tails, tails))
    assert "Evaluation return" not in build_report(out).read_text(), "curves without a return: no section"
    returns = {
        "causaldyna": [(1.0, 4.0, 7.0), (1.0, 5.0, 8.0), (1.0, 6.0, 9.0)],
        "mbpo": [(1.0, 2.0, 3.0)] * 2 + [(1.0, 1.0, 2.0)],
    }
    for algo, per_seed in returns.items():
        for seed, values in enumerate(per_seed):
            path = out / algo / f"seed_{seed}" / "learning_curve.csv"
            curve = pd.read_csv(path)
            curve["return_train"] = values
            curve["reward_goal_approach_train"] = [0.0, 0.5, values[2] / 10]
            curve.to_csv(path, index=False)
    report = build_report(out).read_text()
    shows = section(report, "What this shows")
    assert "tail FSR is 0 in every CausalDyna and MBPO cell: the test above compares zeros" in shows
    assert (
        "- Evaluation return at the last evaluation (not the paper's measure): no difference between CausalDyna and MBPO" in shows
    )
    part = section(report, "Evaluation return (not the paper's measure)")
    # steps 1..1499 hold the step-0 evaluation, 1500..2999 the middle one, 3000 the last (N = 3000, piecewise constant)
    means = {a: [(1499 * v[0] + 1500 * v[1] + v[2]) / 3000 for v in per_seed] for a, per_seed in returns.items()}
    cd_mean = seed_statistics(means["causaldyna"])
    assert f"| causaldyna | 3 | 1.000 -> 8.000 | 8.000 ± 1.000 | {cd_mean.format()} | 0.800 ± 0.100 |" in part
    assert "goal approach reward, last" in part
    comparison = stats.mannwhitneyu([7.0, 8.0, 9.0], [3.0, 3.0, 2.0], alternative="two-sided", method="exact")
    assert f"U = 9.0, p = {comparison.pvalue:.3f} (smallest possible 0.100)" in part
    assert "- mbpo/seed_2: 1.000 -> 2.000, mean" in part
    # the headline sentence is not said where a cell scored
    (out / "mbpo" / "seed_0" / "result.json").write_text(
        json.dumps(
            {**json.loads((out / "mbpo" / "seed_0" / "result.json").read_text()), "sweep_summary": {"head": 0.9, "tail": 0.1}}
        )
    )
    assert "compares zeros" not in build_report(out).read_text()


def test_learning_curve_steps_axis_is_labelled_in_k_and_m():
    """At 150k steps the plain tick labels ran together ("100000120000140000")."""
    assert [plots_module.steps_label(x) for x in (0, 500, 2500, 20000, 150000, 1_200_000)] == [
        "0",
        "500",
        "2.5k",
        "20k",
        "150k",
        "1.2M",
    ]
    import matplotlib.pyplot as plt

    curves = pd.DataFrame({"timesteps": [0, 75000, 150000], "fsr_all": [0.0, 0.2, 0.4], "method": "mbpo", "seed": 0})
    fig, ax = plt.subplots()
    plots_module.draw_learning_curves(ax, curves, "fsr_all")
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    plt.close(fig)
    assert "140k" in labels and all(len(label) <= 4 for label in labels), labels


def test_report_names_the_cpu_models_and_which_cells_ran_on_each(tmp_path):
    """Exact float results hold on one CPU model: a grid whose cells ran on two says which ran where."""
    out = write_folder(tmp_path / "exp", "ood", "PuckMass-v0", (0.015, 0.045), ood_cells(3, [0.9, 0.8, 0.7], [0.1, 0.2, 0.3]))
    assert "Machine: test (1 cores)." in section(build_report(out).read_text(), "Setup")
    # an older record (no cpu_model per session) counts by its `machine`; a newer one by each session's
    older = out / "mbpo" / "seed_2" / "result.json"
    result = json.loads(older.read_text())
    older.write_text(json.dumps({**result, "machine": {"cpu_model": "Intel(R) Xeon(R) Processor", "cpu_count": 2}}))
    resumed = out / "causaldyna" / "seed_1" / "result.json"
    result = json.loads(resumed.read_text())
    # one CPU model name with two kernel levels (torch's AVX2 / AVX512): two machines for exact floats
    sessions = [
        {"cpu_model": "Intel(R) Xeon(R) Processor"},
        {"cpu_model": "AMD EPYC", "cpu_capability": "AVX2"},
        {"cpu_model": "AMD EPYC", "cpu_capability": "AVX512"},
    ]
    resumed.write_text(json.dumps({**result, "sessions": sessions, "machine": {"cpu_model": "AMD EPYC", "cpu_count": 2}}))
    setup = section(build_report(out).read_text(), "Setup")
    assert (
        "Machines (1/2 cores): test (causaldyna/seed_0, causaldyna/seed_2, mbpo/seed_0, mbpo/seed_1); "
        "Intel(R) Xeon(R) Processor (causaldyna/seed_1, mbpo/seed_2); AMD EPYC (AVX2) (causaldyna/seed_1); "
        "AMD EPYC (AVX512) (causaldyna/seed_1). Exact float results differ across CPU models" in setup
    )
    running = out / "sac" / "seed_0"
    running.mkdir(parents=True)
    pd.DataFrame({"timesteps": [0], "fsr_train": [0.0], "fsr_test": [0.0]}).to_csv(running / "learning_curve.csv", index=False)
    (running / "result.json").write_text(json.dumps({"status": "running", "num_timesteps": 0, "total_timesteps": 3000}))
    assert "Not recorded (yet) for sac/seed_0." in section(build_report(out).read_text(), "Setup")


def test_report_puts_the_hand_written_notes_under_its_title_verbatim(tmp_path):
    """What no record says (a run folder lost with its machine, where its records went) is the folder's ``notes.md``."""
    out = write_folder(tmp_path / "exp", "ood", "PuckMass-v0", (0.015, 0.045), ood_cells(3, [0.9, 0.8, 0.7], [0.1, 0.2, 0.3]))
    assert "## Notes" not in build_report(out).read_text()
    (out / "notes.md").write_text("  \n\n")  # blank: no section
    assert "## Notes" not in build_report(out).read_text()
    note = "- 2026-12-24 19:00 UTC: folder lost with the machine at 410k;\n  restarted from step 0 (`| a | table |` kept as is)."
    (out / "notes.md").write_text(note + "\n")
    report = build_report(out).read_text()
    notes = section(report, "Notes")
    assert note in notes and "not by the runner" in notes
    # under the title, before the results
    assert report.index("Cells finished:") < report.index("## Notes") < report.index("## What this shows")
