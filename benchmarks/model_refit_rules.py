"""Do warm refits keep the world model up to date? The early-stopping rules along a real run's data.

The transitions of a finished (or checkpointed) run are replayed in their order: a model is fitted
to convergence on the first ``--first`` transitions, then refitted every ``--every`` transitions with
the warm-refit caps, once with each early-stopping rule (``model_prefit_baseline`` True: a member
keeps its previous weights unless an epoch beats its error before the refit by 1%; False: MBPO's
rule, the first epoch always counts). Every ``--probe`` transitions both models are scored on the
NEXT ``--fresh`` transitions, which no fit has seen: mean squared error of the elites' mean
prediction and Gaussian NLL, in the model's normalised target units, and the share of refits in
which at least one member changed. A model that never changes is one fitted on the first
(random-action) transitions only.

Usage::

    python benchmarks/model_refit_rules.py /path/to/replay_buffer.pkl --env PushingMass-v0 --out results/benchmarks/model_refit_rules
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.save_util import load_from_pkl

import sb3_causaldyna_envs  # noqa: F401
from sb3_causaldyna import CausalDyna
from sb3_causaldyna.common.real_buffer import real_transitions
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit


def scores(model: CausalDyna, obs, act, nxt, rew) -> tuple[float, float]:
    """MSE of the elites' mean and Gaussian NLL (per entry, normalised targets) on the given transitions."""
    dm = model.dynamics_model
    ens = dm.ensemble
    with th.no_grad():
        x = ens.normalize_inputs(th.cat([obs, act], 1))
        y = (dm.targets(obs, nxt, rew) - ens.target_mean) / ens.target_std
        elites = ens.elites if hasattr(ens, "elites") else th.arange(ens.n_members)
        mean, logvar = ens(x.expand(len(elites), -1, -1), elites)
        mse = float(((mean.mean(0) - y) ** 2).mean())
        nll = float((((mean - y) ** 2) * th.exp(-logvar) + logvar).mean())
    return mse, nll


def write_record(
    args: argparse.Namespace,
    rows: list[dict],
    changed: dict[bool, int] | None,
    n_refits: int | None,
    wall: float,
    complete: bool,
    command: str | None = None,
) -> None:
    """Write ``<out>.json`` and ``<out>.md`` from the rows so far (``complete``: the run reached its end)."""
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "command": command or "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "commit": source_commit(),
        "complete": complete,
        "seed": args.seed,
        "wall_time_s": wall,
        "refits": n_refits,
        "refits_that_changed_the_model": None
        if changed is None
        else {"prefit_baseline": changed[True], "mbpo_rule": changed[False]},
        "rows": rows,
        "machine": machine_description(),
        "versions": software_versions(),
    }
    out.with_suffix(".json").write_text(json.dumps(record, indent=2))
    status = "" if complete else f" Stopped before its end, after {rows[-1]['transitions'] if rows else 0} transitions."
    lines = [
        "# Warm refits along a run's data: do they keep the model up to date?",
        "",
        f"`{record['command']}`; commit {record['commit']}; seed {args.seed}; first fit to convergence on {args.first} "
        f"transitions, then one refit every {args.every}; wall time {wall:.0f} s; {record['machine'].get('cpu_model', '')}.{status}",
        "",
    ]
    if changed is not None:
        lines += [
            f"Refits that changed any weight: prefit baseline {changed[True]} of {n_refits}; MBPO's rule {changed[False]} of {n_refits}.",
            "",
        ]
    lines += [
        "| transitions fitted | fresh MSE, prefit baseline | fresh MSE, MBPO rule | fresh NLL, prefit baseline | fresh NLL, MBPO rule |",
        "|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['transitions']} | {r['prefit_baseline_fresh_mse']:.4f} | {r['mbpo_rule_fresh_mse']:.4f} | "
            f"{r['prefit_baseline_fresh_nll']:.3f} | {r['mbpo_rule_fresh_nll']:.3f} |"
        )
    lines += [
        "",
        f"Fresh: the {args.fresh} transitions after those fitted, seen by no fit; MSE of the elites' mean and Gaussian NLL "
        "per entry, in the model's normalised target units.",
    ]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("replay_buffer", help="replay_buffer.pkl of a run (SB3's save_replay_buffer)")
    parser.add_argument("--env", default="PushingMass-v0")
    parser.add_argument("--first", type=int, default=5000)
    parser.add_argument("--every", type=int, default=250)
    parser.add_argument("--probe", type=int, default=5000)
    parser.add_argument("--fresh", type=int, default=1000)
    parser.add_argument("--until", type=int, default=None, help="last transition used (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/benchmarks/model_refit_rules")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    buffer = load_from_pkl(args.replay_buffer)
    data = [th.as_tensor(a, dtype=th.float32) for a in real_transitions(buffer)]
    n_total = data[0].shape[0] if args.until is None else min(args.until, data[0].shape[0])
    models = {}
    for rule in (True, False):
        model = CausalDyna(args.env, seed=args.seed, model_kwargs=dict(prefit_baseline=rule), learning_starts=0)
        models[rule] = model
    start = time.perf_counter()
    rows = []
    changed = {True: 0, False: 0}
    n_refits = 0
    for end in range(args.first, n_total - args.fresh + 1, args.every):
        for rule, model in models.items():
            before = [p.detach().clone() for p in model.dynamics_model.parameters()]
            model.fit_model(*(d[:end] for d in data))
            after = list(model.dynamics_model.parameters())
            changed[rule] += any(not th.equal(a, b) for a, b in zip(before, after, strict=True))
        n_refits += 1
        if (end - args.first) % args.probe == 0:
            fresh = [d[end : end + args.fresh] for d in data]
            row = {"transitions": end}
            for rule, model in models.items():
                label = "prefit_baseline" if rule else "mbpo_rule"
                row[f"{label}_fresh_mse"], row[f"{label}_fresh_nll"] = scores(model, *fresh)
            row["refits_that_changed_the_model"] = {"prefit_baseline": changed[True], "mbpo_rule": changed[False]}
            row["refits"] = n_refits
            rows.append(row)
            print(json.dumps(row), flush=True)
            # written after every probe, so a run stopped early keeps its table
            write_record(args, rows, changed, n_refits, time.perf_counter() - start, complete=False)
    write_record(args, rows, changed, n_refits, time.perf_counter() - start, complete=True)
    print(f"wrote {args.out}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
