"""Env steps per second of SB3 SAC, SBX SAC, MBPO and CausalDyna at the paper's settings, side by side, pinned.

Usage (the current table, ``results/benchmarks/vs_sbx.md``)::

    python benchmarks/bench_vs_sbx.py --sbx-python /path/to/venv-with-sbx/bin/python --rounds 2

SBX (``pip install sbx-rl``: SB3's API in JAX) is a benchmark dependency, not a package one: it may
live in its own virtual environment, named by ``--sbx-python`` (that environment needs this package
too, for the task ids: ``pip install -e .``). Every variant runs in a fresh process pinned to one
core (``sched_setaffinity``) with one thread (torch: ``set_num_threads(1)``; JAX:
``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1``; unpinned, JAX's runtime
takes more than one core and the comparison is unfair). Two processes run at a time, one per core;
the pairs rotate from round to round (round ``r`` starts the variant list at ``r``), so that every
variant shares the machine with different partners, and a figure is the median over the rounds.

Settings for all four, the paper's: batch 256, 5 gradient steps per env step, actor/critic 2 x 256,
lr 1e-4, buffer 100k, ``--learning-starts`` random-action steps first (the pre-fill); MBPO and
CausalDyna refit every 250 env steps (7 members 3 x 200, K = 10, their constructor's world model, or the
settings of ``--model-kwargs``).
``--variants`` may add ``sac-onednn``, ``sac-onednn-callback``, ``mbpo-onednn``, ``causaldyna-onednn``: the float32 matrix products on
oneDNN instead of MKL (MBPO/CausalDyna: ``matmul_backend="onednn"``; SB3's SAC: torch's switch
``torch.backends.mkldnn.matmul.fp32_precision = "bf16"`` around its ``learn()``, which
:mod:`sb3_causaldyna.common.matmul` checks keeps float32 accuracy on this CPU; ``sac-onednn-callback``: SB3's
SAC with the package's ``MatmulBackendCallback("onednn")``, the same switch around its ``train()`` only).

The timed window starts after the first ``train()`` call (JAX's compilation and the first model
fit fall outside it) and ends with ``learn()``.

What SBX's update does differently from SB3's (read off ``sbx/sac/sac.py`` 0.28; the same work per
gradient step otherwise: two actor forwards, three twin-critic forwards, the critic and actor
backward, one entropy-coefficient step, a Polyak target update):

- the gradient steps of one ``train()`` run in one compiled ``jax.lax.fori_loop`` (one call);
- the critics are one vmapped network (the two Q-functions batched);
- the order in a step: critic, target update, actor, entropy coefficient (SB3: entropy
  coefficient, critic, actor, target); the actor loss draws a fresh sample (SB3 reuses the sample
  its entropy loss used), and the entropy loss uses the actor's entropy after the critic step;
- the entropy coefficient's Adam keeps the initial learning rate (SB3 follows the schedule; constant here).

Writes ``--out`` + ``.json`` and ``.md``: command, commit, machine, versions, the load before and after
every process, every run, and the table of medians.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("sac", "sbx", "mbpo", "causaldyna")
#: ``--variants`` may also name these: the torch variants with the float32 matrix products on oneDNN.
ONEDNN_VARIANTS = ("sac-onednn", "sac-onednn-callback", "mbpo-onednn", "causaldyna-onednn")
ALL_VARIANTS = (*VARIANTS, *ONEDNN_VARIANTS)
DEFAULT_OUT = ROOT / "results" / "benchmarks" / "vs_sbx"
LABELS = {
    "sac": "SB3 SAC",
    "sbx": "SBX SAC",
    "mbpo": "MBPO",
    "causaldyna": "CausalDyna",
    "sac-onednn": "SB3 SAC, torch's oneDNN switch",
    "sac-onednn-callback": 'SB3 SAC, MatmulBackendCallback("onednn")',
    "mbpo-onednn": 'MBPO, matmul_backend="onednn"',
    "causaldyna-onednn": 'CausalDyna, matmul_backend="onednn"',
}
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def sbx_worker(args: argparse.Namespace) -> dict:
    """One SBX SAC run, timed as ``bench_training.worker`` times the torch variants (``bench_training.timed_learn``)."""
    import gymnasium as gym
    import jax
    import numpy as np
    import sbx
    from bench_training import EnvClock, paper_sac_settings, timed_learn

    import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)

    class TimedSBX(sbx.SAC):
        def train(self, gradient_steps: int, batch_size: int) -> None:
            # SBX's train() ends with .item() on its losses: the time includes the device work.
            t = time.perf_counter()
            super().train(gradient_steps, batch_size)
            self.timings["policy_update"] += time.perf_counter() - t

    clock = EnvClock()
    model = TimedSBX("MlpPolicy", clock.wrap(gym.make(args.env)), **paper_sac_settings(args))
    model.timings = {"policy_update": 0.0}
    out = timed_learn(model, args, clock)
    out["versions"] = {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "sbx": sbx.__version__,
        "numpy": np.__version__,
    }
    out["jax_devices"] = [str(d) for d in jax.devices()]
    return out


def run_worker(args: argparse.Namespace) -> dict:
    """The worker of ``args.worker``, pinned to ``args.core``."""
    os.sched_setaffinity(0, {args.core})
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    if args.worker == "sbx":
        result = sbx_worker(args)
    else:
        import bench_training

        result = bench_training.worker(args)
    result["affinity"] = sorted(os.sched_getaffinity(0))
    return result


def rounds_of_pairs(variants: list[str], rounds: int, cores: int) -> list[list[list[str]]]:
    """For each round, the groups of variants that run at the same time (``cores`` per group); round ``r``
    starts the list at ``r``, so that partners change from round to round."""
    plan = []
    for r in range(rounds):
        order = variants[r % len(variants) :] + variants[: r % len(variants)]
        plan.append([order[i : i + cores] for i in range(0, len(order), cores)])
    return plan


def median_table(runs: list[dict], variants: list[str]) -> list[dict]:
    """Per variant: median env steps/s and split over the rounds, ms per SAC update, and the ratio to SB3 SAC."""
    rows = []
    for v in variants:
        mine = [r for r in runs if r["algo"] == v]
        if not mine:
            continue
        sps = statistics.median(r["env_steps_per_s"] for r in mine)
        split = {k: statistics.median(r["split_s"][k] / r["timed_wall_s"] for r in mine) for k in mine[0]["split_s"]}
        update_ms = statistics.median(1e3 * r["split_s"]["sac_update_s"] / r["gradient_steps_timed"] for r in mine)
        rows.append(
            {
                "variant": v,
                "runs": len(mine),
                "env_steps_per_s": sps,
                "each": [round(r["env_steps_per_s"], 2) for r in mine],
                "share": split,
                "update_ms": update_ms,
            }
        )
    base = next((r["env_steps_per_s"] for r in rows if r["variant"] == "sac"), None)
    for r in rows:
        r["vs_sb3_sac"] = r["env_steps_per_s"] / base if base else None
    return rows


def render_md(res: dict) -> str:
    lines = [
        "# Env steps/s at the paper's settings: SB3 SAC, SBX SAC, MBPO, CausalDyna (side by side, pinned, one thread each)",
        "",
        f"- command: `{res['command']}`",
        f"- date: {res['date']}; commit: {res['commit']}",
        f"- machine: {res['machine']}",
        f"- settings: {res['settings']}",
        f"- wall time of the whole benchmark: {res['wall_s'] / 60:.1f} min",
        "",
        "| variant | env steps/s (median) | each round | vs SB3 SAC | ms per SAC update | env | SAC updates | model fit | rollouts | other |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["table"]:
        s = r["share"]
        ratio = f"{r['vs_sb3_sac']:.2f}x" if r["vs_sb3_sac"] else "-"
        lines.append(
            f"| {LABELS[r['variant']]} | {r['env_steps_per_s']:.2f} | {r['each']} | {ratio} | {r['update_ms']:.2f} | "
            + " | ".join(f"{100 * s[k]:.0f}%" for k in ("env_step_s", "sac_update_s", "model_fit_s", "rollout_s", "other_s"))
            + " |"
        )
    lines += ["", "Shares are of the timed window's wall time; ms per SAC update = the SAC-update time / gradient steps.", ""]
    lines += ["Pairs that ran at the same time (one core each):", ""]
    for i, groups in enumerate(res["plan"]):
        lines.append(f"- round {i}: " + "; ".join(" + ".join(LABELS[v] for v in g) for g in groups))
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--steps", type=int, default=6000, help="total env steps of learn() per run")
    ap.add_argument("--learning-starts", type=int, default=5000)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sbx-python", default=sys.executable, help="a Python with sbx-rl (and this package) installed")
    ap.add_argument(
        "--model-kwargs",
        nargs="*",
        default=[],
        help="MBPO/CausalDyna world-model settings as key=json, as bench_training.py takes them (e.g. learning_rate=0.001); "
        "default: the constructor's (the paper's) model",
    )
    ap.add_argument("--out", default=str(DEFAULT_OUT.relative_to(ROOT)))
    ap.add_argument("--worker", choices=ALL_VARIANTS, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", help=argparse.SUPPRESS)
    ap.add_argument("--core", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    # bench_training.worker reads these (the default update path; the world model of --model-kwargs).
    args.device, args.fast_update = "cpu", None
    if args.worker:
        Path(args.worker_out).write_text(json.dumps(run_worker(args)))
        return

    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(ALL_VARIANTS))
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; allowed: {', '.join(ALL_VARIANTS)}")
    if args.steps <= args.learning_starts + 2:
        raise SystemExit(f"--steps={args.steps} must exceed --learning-starts={args.learning_starts} + 2 (the timed window)")
    cores = sorted(os.sched_getaffinity(0))
    plan = rounds_of_pairs(variants, args.rounds, len(cores))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "XLA_FLAGS": XLA_ONE_THREAD, "JAX_PLATFORMS": "cpu"}
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_training import machine, run_workers, write_record

    from sb3_causaldyna.experiments.records import source_commit

    t0 = time.perf_counter()
    runs = []
    for r, groups in enumerate(plan):
        for group in groups:
            commands = []
            for core, variant in zip(cores, group, strict=False):
                python = args.sbx_python if variant == "sbx" else sys.executable
                commands.append(
                    (
                        f"round {r}: {variant} on core {core}",
                        [python, __file__, *sys.argv[1:], "--worker", variant, "--core", str(core)],
                    )
                )
            for run in run_workers(commands, env, "vs-sbx"):
                run.update(round=r, partners=[v for v in group if v != run["algo"]])
                runs.append(run)
    res = {
        "command": "python benchmarks/bench_vs_sbx.py " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "machine": machine(),
        "settings": f"{args.env}, learning_starts={args.learning_starts}, steps={args.steps}, seed={args.seed}, rounds={args.rounds}"
        + (f", MBPO/CausalDyna world model: {' '.join(args.model_kwargs)}" if args.model_kwargs else ", the paper's world model"),
        "plan": plan,
        "runs": runs,
        "table": median_table(runs, variants),
        "wall_s": time.perf_counter() - t0,
    }
    write_record(args.out, res, render_md(res))


if __name__ == "__main__":
    main()
