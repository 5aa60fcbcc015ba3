"""``causaldyna-experiment model-error`` and ``causaldyna-experiment compare`` on tiny experiment folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from runner_helpers import EVAL, TINY

from sb3_causaldyna.experiments import ExperimentSettings, run_experiment
from sb3_causaldyna.experiments.runner import main

ENV_ID = "PuckMass-v0"
SWEEP = [0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]  # PuckMass-v0's evaluation values; trained on U[0.5, 1.5]


def _run(out: Path, algos: list[str], seeds: list[int], **hyperparams) -> None:
    results = run_experiment(ExperimentSettings(
        "ood", ENV_ID, out, algos=algos, seeds=seeds, timesteps=150, hyperparams={**TINY, **hyperparams}, n_jobs=1,
        verbose=0, report=False, **EVAL,
    ))  # fmt: skip
    assert {r["status"] for r in results} == {"finished"}


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A CausalDyna + SAC experiment, and two SAC arms that differ in gamma only."""
    root = tmp_path_factory.mktemp("analysis")
    _run(root / "model", ["causaldyna", "sac"], [0])
    _run(root / "gamma99", ["sac"], [0, 1])
    _run(root / "gamma90", ["sac"], [0, 1, 2], gamma=0.9)
    return {"model": root / "model", "a": root / "gamma99", "b": root / "gamma90"}


def test_model_error_writes_one_row_per_model_based_cell_and_value(folders, capsys) -> None:
    out = folders["model"]
    assert main(["model-error", "--out", str(out), "--episodes", "1"]) == 0
    table = pd.read_csv(out / "model_error_by_property.csv")
    assert table["algo"].unique().tolist() == ["causaldyna"]  # SAC has no world model
    assert table["value"].tolist() == SWEEP
    assert table["seen"].tolist() == [0.5 <= v <= 1.5 for v in SWEEP]
    assert np.isfinite(table["one_step_mse"]).all() and (table["one_step_mse"] > 0).all()
    printed = capsys.readouterr().out
    assert printed == (out / "model_error_by_property.md").read_text()
    assert f"causaldyna-experiment model-error --out {out} --episodes 1 --seed 20000" in printed
    # the same episodes give the same error: the table is reproducible from the folder
    assert main(["model-error", "--out", str(out), "--episodes", "1"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(out / "model_error_by_property.csv"), table)
    # other episodes, other transitions
    assert main(["model-error", "--out", str(out), "--episodes", "1", "--seed", "7"]) == 0
    assert not np.allclose(pd.read_csv(out / "model_error_by_property.csv")["one_step_mse"], table["one_step_mse"])


def test_model_error_without_a_saved_model_is_a_one_line_error(folders, tmp_path, capsys) -> None:
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(folders["model"], out, ignore=shutil.ignore_patterns("checkpoint"))  # as committed: no checkpoints
    assert main(["model-error", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("causaldyna-experiment: error: ") and "no saved model" in err and err.count("\n") == 1


def test_compare_pairs_the_seeds_both_arms_finished(folders, tmp_path, capsys) -> None:
    out = tmp_path / "cmp" / "gamma.md"
    args = ["compare", "--arm", f"gamma99={folders['a']}", "--arm", f"gamma90={folders['b']}", "--out", str(out)]
    assert main([*args, "--title", "gamma"]) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["arms"] == ["gamma99", "gamma90"] and summary["seeds"] == [0, 1]  # seed 2 has no pair
    for i, folder in enumerate((folders["a"], folders["b"])):
        for k, seed in enumerate((0, 1)):
            cell = folder / "sac" / f"seed_{seed}"
            result = json.loads((cell / "result.json").read_text())
            sweep = pd.read_csv(cell / "sweep.csv")
            metrics = summary["metrics"]
            assert metrics["fsr_seen"]["ab"[i]][k] == result["sweep_summary"]["seen"]
            assert metrics["fsr_unseen"]["ab"[i]][k] == result["sweep_summary"]["unseen"]
            assert metrics["return"]["ab"[i]][k] == pytest.approx(sweep["return"].mean())
    for name, m in summary["metrics"].items():
        diffs = np.subtract(m["b"], m["a"])
        assert m["mean_diff"] == pytest.approx(diffs.mean())
        assert m["se_diff"] == pytest.approx(diffs.std(ddof=1) / np.sqrt(2))
        expected = "-" if name == "wall_time_s" else ("loss" if m["mean_diff"] < -2 * m["se_diff"] else "no loss detected")
        assert m["verdict"] == expected
    text = capsys.readouterr().out
    assert text == out.read_text() and text.startswith("# gamma\n")
    assert f"causaldyna-experiment compare --arm gamma99={folders['a']} --arm gamma90={folders['b']} --out {out}" in text


@pytest.mark.parametrize(
    ("arms", "message"),
    [
        (["x={A}"], "exactly two"),
        (["x={A}", "x={B}"], "given twice"),
        (["x={A}", "y"], "expected NAME=FOLDER"),
        (["x={A}", "y={M}"], "expected finished cells of one method"),
    ],
)
def test_compare_refuses_what_it_cannot_pair(folders, tmp_path, capsys, arms, message) -> None:
    items = [item.format(A=folders["a"], B=folders["b"], M=folders["model"]) for item in arms]
    args = ["compare", *(a for item in items for a in ("--arm", item)), "--out", str(tmp_path / "x.md")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("causaldyna-experiment: error: ") and message in err
    assert not (tmp_path / "x.md").exists()


#: The committed experiments (the puck ones: CausalDyna, MBPO and SAC, 5 seeds each): real folders to compare.
COMMITTED = Path(__file__).resolve().parents[1] / "results" / "experiments"


def test_compare_picks_one_method_of_each_folder_and_reads_the_unbalanced_measures(tmp_path, capsys) -> None:
    import shutil

    declared = COMMITTED / "puck-unbalanced"
    # a second arm: the same folder with MBPO's cells under CausalDyna's name
    other = tmp_path / "other"
    shutil.copytree(declared, other, ignore=shutil.ignore_patterns("*.png", "causaldyna"))
    (other / "mbpo").rename(other / "causaldyna")
    out = tmp_path / "cmp.md"
    args = ["compare", "--arm", f"declared={declared}", "--arm", f"other={other}", "--method", "causaldyna", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["protocol"] == "unbalanced" and summary["seeds"] == [0, 1, 2, 3, 4]
    assert list(summary["metrics"]) == ["fsr_head", "fsr_tail", "auc_all", "return", "wall_time_s"]
    for arm, folder in (("a", declared / "causaldyna"), ("b", declared / "mbpo")):
        results = [json.loads((folder / f"seed_{s}" / "result.json").read_text()) for s in range(5)]
        assert summary["metrics"]["fsr_tail"][arm] == [r["sweep_summary"]["tail"] for r in results]
        assert summary["metrics"]["auc_all"][arm] == [r["auc_ratio"]["fsr_all"] for r in results]
    tail = summary["metrics"]["fsr_tail"]
    assert tail["verdict"] == ("loss" if tail["mean_diff"] < -2 * tail["se_diff"] else "no loss detected")
    assert f"--arm other={other} --method causaldyna --out {out}" in capsys.readouterr().out
    # a folder of several methods needs --method; arms of two protocols do not pair
    for arms, message in (
        (["--arm", f"a={declared}", "--arm", f"b={other}"], "pick one with --method"),
        (["--arm", f"a={declared}", "--arm", f"b={COMMITTED / 'puck-ood'}", "--method", "causaldyna"], "different protocols"),
    ):
        assert main(["compare", *arms, "--out", str(tmp_path / "x.md")]) == 2
        assert message in capsys.readouterr().err
