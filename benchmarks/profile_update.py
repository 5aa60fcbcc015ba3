"""Cost of one SAC update: SB3's ``SAC.train`` against the fused update CausalDyna runs (``fast_update=True``).

Usage (the current table, ``results/benchmarks/sac_update.md``)::

    python benchmarks/profile_update.py --reps 5 --steps 50 --fill 3000

One process, 1 torch thread. SAC at the paper's settings (2 x 256, batch 256, ent_coef auto) on
PushingMass-v0's spaces, the replay buffer filled with ``--fill`` random-policy transitions. The two
variants start from the same weights and are interleaved rep by rep, so that their ratio is measured
under the same machine load:

- ``sb3``: ``SAC.train``;
- ``fused``: :func:`~sb3_causaldyna.common.fused_sac.fused_sac_train` on fused Adam optimisers, as
  CausalDyna configures them.

``--profile`` also prints a torch.profiler op table per variant. Writes ``--out`` + ``.json`` and
``.md`` (default ``results/benchmarks/sac_update``) with the command, commit, machine and load.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna.common.fused_sac import fused_sac_train, set_optimizer_impl
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("sb3", "fused")


def make_model(env_id: str, fill: int, seed: int = 0) -> SAC:
    """SAC at the paper's settings with ``fill`` random-policy transitions in its buffer."""
    env = gym.make(env_id)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=1e-4,
        batch_size=256,
        buffer_size=100_000,
        policy_kwargs={"net_arch": [256, 256]},
        seed=seed,
        device="cpu",
    )
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(fill):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, r, term, trunc, info = env.step(a)
        model.replay_buffer.add(obs[None], nxt[None], a[None], np.array([r]), np.array([term]), [info])
        obs = env.reset()[0] if term or trunc else nxt
    model.set_logger(configure(None, [""]))
    return model


def trainer(base: SAC, variant: str) -> Callable[[int], None]:
    """``n -> None``: ``n`` updates of a copy of ``base`` by ``variant``."""
    model = copy.deepcopy(base)
    model.set_logger(base.logger)
    if variant == "sb3":
        return lambda n: SAC.train(model, n, 256)
    set_optimizer_impl([model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer], "fused")
    return lambda n: fused_sac_train(model, n, 256)


def loadavg() -> list[float]:
    try:
        with open("/proc/loadavg") as f:
            return [float(x) for x in f.read().split()[:3]]
    except OSError:
        return []


def render_md(result: dict) -> str:
    rows = result["results"]
    lines = [
        "# One SAC update: SB3's `SAC.train` vs the fused update (`fast_update=True`)",
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}",
        f"- commit: {result['commit']}" + (f" ({result['commit_note']})" if result.get("commit_note") else ""),
        f"- machine: {result['machine']}; 1 torch thread",
        f"- load average (1/5/15 min) at the end: {result['loadavg']}",
        "- SAC at the paper's settings (2 x 256, batch 256, ent_coef auto) on PushingMass-v0's spaces; "
        "variants interleaved rep by rep",
        "",
        "| variant | ms per update (median) | min | each rep | vs SB3 |",
        "|---|---:|---:|---|---:|",
    ]
    for name, row in rows.items():
        lines.append(
            f"| {name} | {row['ms_per_step_median']:.2f} | {row['ms_per_step_min']:.2f} | {row['ms_per_step_all']} | "
            f"{row.get('speedup_vs_sb3', float('nan')):.2f}x |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--fill", type=int, default=20_000)
    ap.add_argument("--steps", type=int, default=100, help="gradient steps per timed rep")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", default="results/benchmarks/sac_update", help="path of the .json and .md, without suffix")
    args = ap.parse_args()
    th.set_num_threads(1)
    base = make_model(args.env, args.fill)
    runs = {v: trainer(base, v) for v in VARIANTS}
    for fn in runs.values():
        fn(20)  # warm-up
    times: dict[str, list[float]] = {v: [] for v in VARIANTS}
    for _ in range(args.reps):
        for v, fn in runs.items():
            t = time.perf_counter()
            fn(args.steps)
            times[v].append((time.perf_counter() - t) / args.steps * 1e3)
    results = {
        v: {
            "ms_per_step_median": float(np.median(t)),
            "ms_per_step_min": float(np.min(t)),
            "ms_per_step_all": [round(x, 2) for x in t],
        }
        for v, t in times.items()
    }
    for row in results.values():
        row["speedup_vs_sb3"] = round(results["sb3"]["ms_per_step_median"] / row["ms_per_step_median"], 3)
    machine = machine_description()
    result = {
        "command": "python benchmarks/profile_update.py " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "machine": f"{machine.get('cpu_model')}, {machine.get('cpu_count')} cores",
        "versions": software_versions(),
        "loadavg": loadavg(),
        "args": vars(args),
        "results": results,
    }
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(render_md(result))
    print(render_md(result))
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for v, fn in runs.items():
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                fn(args.steps)
            print(f"=== {v} ({args.steps} steps)")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))


if __name__ == "__main__":
    main()
