"""Analyses of finished experiment folders: ``causaldyna-experiment model-error`` and ``causaldyna-experiment compare``.

- :func:`model_error_by_property`: how well the world models of an experiment's CausalDyna / MBPO
  cells predict real transitions, per value of the varied property. Counterfactual rollouts are only
  as good as the model at the counterfactual values, which the real data never showed it.
- :func:`compare_arms`: two experiment folders that differ in one setting (e.g. ``precision``), seed by
  seed: final-sweep FSR on seen and unseen values (out-of-distribution) or on the head and tail values
  (unbalanced), the AUCRatio of the unseen range / of all values, return and wall time, with the
  seed-paired difference and a verdict rule fixed in advance.

Both read only the files the runner wrote (and, for the model error, the cells' saved models, which
are checkpoints: present only where the cells ran) and write a Markdown table and a machine-readable
file beside it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_causaldyna.evaluation.metrics import mean_std
from sb3_causaldyna.experiments.records import read_cell_record, read_json, write_json
from sb3_causaldyna.experiments.report import load_cells
from sb3_causaldyna.hyperparams.schema import get_algorithm_class, is_model_based

#: Seed of the real episodes of :func:`model_error_by_property` (not the evaluation seed: other episodes
#: than the ones the policies were scored on).
MODEL_ERROR_SEED = 20_000
MODEL_ERROR_FILE = "model_error_by_property"

#: Per protocol, the measures :func:`compare_arms` compares: name -> (entry of ``result.json``, key), and ``return``.
COMPARED_MEASURES: dict[str, dict[str, tuple[str, str]]] = {
    "ood": {
        "fsr_seen": ("sweep_summary", "seen"),
        "fsr_unseen": ("sweep_summary", "unseen"),
        "auc_unseen": ("auc_ratio", "fsr_test"),
    },
    "unbalanced": {
        "fsr_head": ("sweep_summary", "head"),
        "fsr_tail": ("sweep_summary", "tail"),
        "auc_all": ("auc_ratio", "fsr_all"),
    },
}


class AnalysisError(ValueError):
    """A folder cannot be analysed (no finished cells, no saved model, ...), with a message naming it."""


# ------------------------------------------------------------------------------------ model error
def _saved_model(cell_dir: Path) -> Path:
    """The cell's final model: ``result.json``'s ``model``, else its latest checkpoint's."""
    result = read_cell_record(cell_dir / "result.json") or {}
    if result.get("model") and (cell_dir / result["model"]).is_file():
        return cell_dir / result["model"]
    state = read_json(cell_dir / "checkpoint" / "state.json")
    if state and (cell_dir / "checkpoint" / state["directory"] / "model.zip").is_file():
        return cell_dir / "checkpoint" / state["directory"] / "model.zip"
    raise AnalysisError(f"{cell_dir}: no saved model (checkpoints are not committed: run this where the cells ran)")


def real_transitions(
    model: Any, env: Any, episodes: int, seed: int, options: dict | None = None, deterministic: bool = True
) -> tuple[np.ndarray, ...]:
    """``(obs, actions scaled to [-1, 1], next obs)`` of ``episodes`` real episodes of ``model``'s policy.

    :param model: a trained SB3 algorithm.
    :param env: the (unwrapped or Gymnasium-wrapped) env to run.
    :param episodes: the number of episodes; episode ``k`` is reset with seed ``seed + k``.
    :param seed: the seed of the first episode.
    :param options: ``reset`` options of every episode (e.g. ``{"mass": 0.05}``; ``None``: the env's draws).
    :param deterministic: the policy's mean action instead of a sample.
    """
    obs_l, act_l, next_l = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode, options=options)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            next_obs, _, terminated, truncated, _ = env.step(action)
            obs_l.append(obs)
            act_l.append(model.policy.scale_action(action))  # the model sees actions in [-1, 1]
            next_l.append(next_obs)
            obs, done = next_obs, terminated or truncated
    return np.array(obs_l, np.float32), np.array(act_l, np.float32), np.array(next_l, np.float32)


def _one_step_mse(model: Any, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> float:
    """MSE of the elites' mean predicted change of the dynamic entries, in normalised target units."""
    import torch as th

    dynamics = model.dynamics_model
    ensemble = dynamics.ensemble
    n = dynamics.n_dynamic
    with th.no_grad():
        o, a, o2 = (th.as_tensor(x, device=model.device) for x in (obs, actions, next_obs))
        idx = dynamics.dynamic_idx
        target = (o2[:, idx] - o[:, idx] - ensemble.target_mean[:n]) / ensemble.target_std[:n]
        return float(((dynamics.elite_means(o, a).mean(0)[:, :n] - target) ** 2).mean())


def model_error_by_property(out: str | Path, episodes: int = 3, seed: int = MODEL_ERROR_SEED) -> pd.DataFrame:
    """One-step error of every model-based cell's final world model on real transitions, per property value.

    For each CausalDyna / MBPO cell of the folder, the cell's own deterministic policy runs ``episodes``
    real episodes at every value of the env's evaluation sweep; the error is the MSE of the elites' mean
    predicted change of the dynamic entries, in the model's normalised target units (1.0 = the variance
    of its training targets). Writes ``<out>/model_error_by_property.csv`` and ``.md``.

    :param out: the experiment folder.
    :param episodes: real episodes per value and cell.
    :param seed: seed of the first episode (episode ``k`` uses ``seed + k``).
    :return: one row per cell and value: ``algo, seed, value, seen, one_step_mse``.
    :raises AnalysisError: for a folder that is not an experiment folder, has no model-based cell, or a cell without saved model.
    """
    import gymnasium as gym
    import torch as th

    import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)

    out = Path(out)
    experiment = read_json(out / "experiment.json")
    if experiment is None:
        raise AnalysisError(f"--out {out}: no experiment.json (not an experiment folder)")
    if int(episodes) < 1:
        raise AnalysisError(f"--episodes {episodes!r}: must be >= 1")
    cells = [c for c in sorted(out.glob("*/seed_*")) if is_model_based(c.parent.name) and (c / "result.json").is_file()]
    if not cells:
        raise AnalysisError(f"--out {out}: no CausalDyna or MBPO cell")
    env_id = experiment["env_id"]
    env = gym.make(env_id)
    name, values = next(iter(env.unwrapped.evaluation_values.items()))
    low, high = env.unwrapped.property_distributions[name].support
    threads = th.get_num_threads()
    th.set_num_threads(1)
    rows = []
    try:
        for cell_dir in cells:
            algo = cell_dir.parent.name
            model = get_algorithm_class(algo).load(_saved_model(cell_dir), device="cpu")
            for value in values:
                data = real_transitions(model, env, int(episodes), int(seed), options={name: float(value)})
                rows.append(
                    {
                        "algo": algo,
                        "seed": int(cell_dir.name.removeprefix("seed_")),
                        "value": float(value),
                        "seen": bool(low <= value <= high),
                        "one_step_mse": _one_step_mse(model, *data),
                    }
                )
    finally:
        th.set_num_threads(threads)
        env.close()
    table = pd.DataFrame(rows)
    table.to_csv(out / f"{MODEL_ERROR_FILE}.csv", index=False)
    summary = table.groupby(["value", "algo"])["one_step_mse"].agg(["mean", "std"])
    algos = sorted(table["algo"].unique())
    body = [
        f"| {name} | seen | " + " | ".join(f"{a} (mean ± sample SD over seeds)" for a in algos) + " |",
        "|---:|:---:|" + "---:|" * len(algos),
    ]
    for value in values:
        cells_md = [f"{summary.loc[(float(value), a), 'mean']:.3f} ± {summary.loc[(float(value), a), 'std']:.3f}" for a in algos]
        body.append(f"| {value} | {'yes' if low <= value <= high else 'no'} | " + " | ".join(cells_md) + " |")
    lines = [
        f"# World-model one-step error on real transitions, per {name} ({env_id})",
        "",
        f"Command: `causaldyna-experiment model-error --out {out} --episodes {episodes} --seed {seed}`",
        "",
        f"Final model of every cell; the cell's own deterministic policy, {episodes} real episodes per value; "
        "MSE of the elites' mean predicted change of the dynamic entries in normalised target units "
        f"(1.0 = variance of the training targets). Training range of {name}: [{low}, {high}].",
        "",
        *body,
    ]
    (out / f"{MODEL_ERROR_FILE}.md").write_text("\n".join(lines) + "\n")
    return table


# ------------------------------------------------------------------------------------ comparison of two arms
def _arm(folder: Path, method: str | None = None) -> tuple[dict[int, dict[str, float]], str, str]:
    """``seed -> metrics`` of the one method (or of ``method``) of an experiment folder, the command of its
    first finished cell, and its protocol (``"ood"`` or ``"unbalanced"``)."""
    cells = [c for c in load_cells(folder) if c["result"].get("status") == "finished" and (method is None or c["algo"] == method)]
    methods = sorted({c["algo"] for c in cells})
    if len(methods) != 1:
        which = f" ({method!r})" if method else ""
        hint = " (pick one with --method)" if len(methods) > 1 else ""
        raise AnalysisError(f"{folder}: expected finished cells of one method{which}, found {methods or 'none'}{hint}")
    metrics, protocols = {}, set()
    for c in cells:
        summary = c["result"]["sweep_summary"]
        groups = set(summary)
        protocol = "ood" if {"seen", "unseen"} <= groups else "unbalanced" if {"head", "tail"} <= groups else None
        if protocol is None:
            raise AnalysisError(
                f"{c['dir']}: compare needs the out-of-distribution protocol's seen / unseen FSR or the unbalanced one's head / tail FSR"
            )
        protocols.add(protocol)
        metrics[c["seed"]] = {
            **{name: float(c["result"][entry][key]) for name, (entry, key) in COMPARED_MEASURES[protocol].items()},
            "return": float(c["sweep"]["return"].mean()),
            "wall_time_s": float(c["result"]["wall_time_s"]),
        }
    if len(protocols) != 1:
        raise AnalysisError(f"{folder}: its cells are of several protocols ({sorted(protocols)})")
    return metrics, str(cells[0]["result"].get("command", "")), protocols.pop()


def compare_arms(
    arms: Mapping[str, str | Path], out: str | Path, title: str = "Comparison", method: str | None = None
) -> dict[str, Any]:
    """Two experiment folders of one method, differing in one setting, compared seed by seed on the final sweep.

    For every seed both arms finished: FSR on the seen and the unseen property values and the AUCRatio
    of the unseen range (out-of-distribution), or FSR on the head and the tail values and the AUCRatio
    of all values (unbalanced), the mean episode return of the sweep and the wall time; per measure the
    mean ± sample SD of each arm and the seed-paired difference (second arm minus first) with its
    standard error. Verdict rule (fixed before
    the runs it was made for): a measure shows a **loss** when the mean paired difference is below zero by
    more than two standard errors, otherwise **no loss detected**; with 3-5 seeds this detects only
    large losses, and "no loss detected" is not evidence of equality.

    Writes ``out`` (Markdown) and a ``.json`` beside it.

    :param arms: two ``name -> experiment folder``, the reference first.
    :param out: the Markdown file to write.
    :param title: the table's heading.
    :param method: the method whose cells are compared (needed where a folder holds several; default: the
        folders' one method).
    :return: what the ``.json`` holds: ``arms``, ``seeds``, ``protocol`` and per measure both arms' values, means, the
        paired difference, its standard error and the verdict.
    :raises AnalysisError: for other than two arms, an arm with other than one method (or none of
        ``method``) or without finished cells of a protocol it knows, arms of different protocols, or no
        seed both arms finished.
    """
    if len(arms) != 2:
        raise AnalysisError(f"--arm: give exactly two (e.g. float32=DIR bfloat16=DIR), got {list(arms)}")
    names = list(arms)
    loaded = [_arm(Path(arms[n]), method) for n in names]
    values = [metrics for metrics, _, _ in loaded]
    protocols = [protocol for _, _, protocol in loaded]
    if protocols[0] != protocols[1]:
        raise AnalysisError(f"the arms {names} are of different protocols ({protocols[0]} and {protocols[1]})")
    measures = (*COMPARED_MEASURES[protocols[0]], "return")
    seeds = sorted(set(values[0]) & set(values[1]))
    if not seeds:
        raise AnalysisError(f"the arms {names} have no finished seed in common")
    out = Path(out)
    arm_args = " ".join(f"--arm {n}={arms[n]}" for n in names) + (f" --method {method}" if method else "")
    lines = [
        f"# {title}",
        "",
        "Commands:",
        "",
        "```bash",
        *(command for _, command, _ in loaded),
        f"causaldyna-experiment compare {arm_args} --out {out}",
        "```",
        "",
        "| seed | " + " | ".join(f"{n} {m}" for m in measures for n in names) + " |",
        "|---:|" + "---:|" * (len(measures) * 2),
    ]
    for s in seeds:
        lines.append(f"| {s} | " + " | ".join(f"{values[i][s][m]:.3f}" for m in measures for i in range(2)) + " |")
    lines += [
        "",
        f"| metric | {names[0]} mean ± sd | {names[1]} mean ± sd | paired diff ({names[1]} - {names[0]}) ± se | verdict |",
        "|---|---:|---:|---:|---|",
    ]
    summary: dict[str, Any] = {"arms": names, "seeds": seeds, "protocol": protocols[0], "metrics": {}}
    for m in (*measures, "wall_time_s"):
        a, b = ([values[i][s][m] for s in seeds] for i in range(2))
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
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    write_json(out.with_suffix(".json"), json.loads(json.dumps(summary)))
    return summary
