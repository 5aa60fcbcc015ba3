"""Time of one warm refit before and after the holdout change of issue 12 (item 4).

Before: the holdout was capped at 5,000 samples (a 95/5 split at 100k) and evaluated whole. After:
the split honours ``holdout_ratio`` (80/20) and the holdout error is evaluated on
``model_holdout_eval_size`` (default 5,000) of the holdout samples; ``None`` evaluates all of it.
Each variant runs the same warm refit (PushingMass-v0's sizes: 53 observation entries, 9 actions,
the layout's 12 constant entries; 7 members of 3 x 200; 6 epochs of 4,000 samples per member, so
that every fit runs all 6 epochs) on the same synthetic data, ``--repeats`` times, the variants
interleaved (so that a change of the machine's load hits all of them); the minimum and the median are
reported. Only the holdout evaluation differs between the variants (7 per refit: before training and
after each epoch), so its time is also measured alone (``ProbabilisticEnsemble.mse`` on 5,000 /
10,000 / 20,000 samples, the minimum of ``--repeats`` x 3 calls). The "before" split is reproduced
with the new code through ``holdout_ratio = 5000 / N`` and the whole holdout evaluated, which is what
the old code did for N > 25,000::

    OMP_NUM_THREADS=1 python benchmarks/holdout_refit_time.py --repeats 5

writes ``results/benchmarks/holdout_refit_time.json`` and ``.md`` (``--out``, ``--label``) with the command,
the commit, the machine and its load.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit, write_json

OBS_DIM, ACT_DIM, N_CONSTANT = 53, 9, 12


def synthetic(n: int, rng: np.random.Generator) -> list[th.Tensor]:
    """Smooth nonlinear dynamics of PushingMass' sizes (the timing depends on the sizes only)."""
    obs = rng.uniform(-1, 1, (n, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
    mix = rng.standard_normal((OBS_DIM + ACT_DIM, OBS_DIM)).astype(np.float32) / 8
    nxt = obs + 0.1 * np.tanh(np.concatenate([obs, act], 1) @ mix)
    nxt[:, OBS_DIM - N_CONSTANT :] = obs[:, OBS_DIM - N_CONSTANT :]
    rew = np.sin(obs[:, 0]).astype(np.float32)
    return [th.as_tensor(a) for a in (obs, act, nxt, rew)]


def render(result: dict) -> str:
    """The Markdown table of a result."""
    rows, evaluation = result["rows"], result["holdout_evaluation_ms_min"]
    load_before, load_after = result["loadavg_before_after"]
    commit = f"commit {result.get('commit')}" + (f" ({result['commit_note']})" if result.get("commit_note") else "")
    lines = [
        f"# Warm refit time, holdout before/after (`{result['command']}`)",
        "",
        f"{commit}. Seed {result['seed']}, {len(rows[0]['all_s'])} repeats (interleaved), one torch thread; wall time "
        f"{result['wall_s']} s; {result['machine']['cpu_model']}, {result['machine']['cpu_count']} cores; load average "
        f"(1, 5, 15 min) {tuple(load_before)} before, {tuple(load_after)} after: the machine was shared, so the minimum is "
        "the figure to read.",
        "",
        "| N | variant | train | holdout | evaluated | epochs | refit s (min) | refit s (median) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['n']} | {r['variant']} | {r['n_train']} | {r['n_holdout']} | {r['n_holdout_eval']} | {r['epochs']} | "
        f"{r['min_s']:.2f} | {r['median_s']:.2f} |"
        for r in rows
    ]
    lines += [
        "",
        "One holdout evaluation (7 members, min): "
        + ", ".join(f"{k} samples {v} ms" for k, v in evaluation.items())
        + "; a warm refit makes 7.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=int, default=[25_000, 50_000, 100_000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--label", default="holdout_refit_time")
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args()
    th.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    th.manual_seed(args.seed)
    mask = np.zeros(OBS_DIM, dtype=bool)
    mask[OBS_DIM - N_CONSTANT :] = True
    base = DynamicsModel(OBS_DIM, ACT_DIM, mask, learn_reward=False, n_members=7, n_elites=7)
    warm = dict(batch_size=256, epoch_size=4000, max_epochs=6, patience=6)
    start_all = time.perf_counter()
    load_before = os.getloadavg()
    rows = []
    for n in args.sizes:
        data = synthetic(n, rng)
        base.fit(*data, th.optim.Adam(base.parameters(), lr=3e-4, fused=True), rng, max_epochs=2)  # a fitted, warm model
        variants = {
            "before (holdout min(20%, 5000), evaluated whole)": dict(holdout_ratio=(5000 + 0.5) / n, holdout_eval_size=None),
            "after (80/20, error on 5000 holdout samples: default)": dict(holdout_ratio=0.2, holdout_eval_size=5000),
            "after (80/20, error on the whole holdout)": dict(holdout_ratio=0.2, holdout_eval_size=None),
        }
        seconds: dict[str, list[float]] = {name: [] for name in variants}
        fits = {}
        for _ in range(args.repeats):
            for name, kwargs in variants.items():
                model = copy.deepcopy(base)
                optimizer = th.optim.Adam(model.parameters(), lr=3e-4, weight_decay=1e-5, fused=True)
                t0 = time.perf_counter()
                fits[name] = model.fit(*data, optimizer, np.random.default_rng(1), **warm, **kwargs)
                seconds[name].append(time.perf_counter() - t0)
        for name, fit in fits.items():
            rows.append(
                {
                    "n": n,
                    "variant": name,
                    "n_train": fit.n_train,
                    "n_holdout": fit.n_holdout,
                    "n_holdout_eval": fit.n_holdout_eval,
                    "epochs": fit.epochs,
                    "min_s": round(min(seconds[name]), 3),
                    "median_s": round(statistics.median(seconds[name]), 3),
                    "all_s": [round(s, 3) for s in seconds[name]],
                }
            )
            print(rows[-1], flush=True)
    ens = base.ensemble
    evaluation = {}
    for size in (5000, 10_000, 20_000):
        x, y = th.randn(size, ens.input_dim), th.randn(size, ens.output_dim)
        times = []
        for _ in range(3 * args.repeats):
            t0 = time.perf_counter()
            ens.mse(x, y)
            times.append(time.perf_counter() - t0)
        evaluation[size] = round(min(times) * 1000, 1)
    print("holdout evaluation ms (min):", evaluation, flush=True)
    result = {
        "command": " ".join(["python", *sys.argv]),
        "commit": source_commit(),
        "seed": args.seed,
        "wall_s": round(time.perf_counter() - start_all, 1),
        "loadavg_before_after": [list(load_before), list(os.getloadavg())],
        "holdout_evaluation_ms_min": evaluation,
        "python": platform.python_version(),
        "versions": software_versions(),
        "machine": machine_description(),
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / f"{args.label}.json", result)
    (out / f"{args.label}.md").write_text(render(result))
    print(render(result))


if __name__ == "__main__":
    main()
