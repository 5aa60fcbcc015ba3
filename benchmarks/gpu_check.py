"""The CUDA check: one prepared run of everything that must hold on a GPU.

Usage::

    python benchmarks/gpu_check.py                    # on a CUDA machine (a few minutes on one GPU)
    python benchmarks/gpu_check.py --device cpu --tiny --out /tmp/gpu_check   # the same checks, tiny, on the CPU

It runs its checks (1, 2, 2b, 3, 4 below) on ``--device`` and writes ``--out`` + ``.json`` and ``.md`` (default
``results/benchmarks/gpu_check``) with the command, commit, machine (GPU included), versions and date:

1. **fused update**: :func:`~sb3_causaldyna.testing.fused_sac_equivalence.compare_with_sb3` on the device
   (the comparison ``tests/test_fast_update.py`` runs on the CPU): for every case of its ``CASES``, 100
   (``--equivalence-calls`` x 5) fused updates against SB3's ``SAC.train`` from identical weights, batches and noise, within
   ``rtol=1e-4, atol=1e-5``; one case first steps SB3's default Adam (whose step counters torch keeps on
   the CPU), then the fused kernel;
2. **CausalDyna run**: ``--steps`` env steps (default 5,000, the first ``--learning-starts`` random) of
   CausalDyna on ``--env`` (default ``PushingMass-v0``) at the package's defaults (``--tiny``: small
   networks and batches); every tensor it holds and every model-based path's output (mixed batch,
   counterfactual start states, rollout actions, a model step with rewards and terminations) must be
   on the device (:func:`~sb3_causaldyna.testing.devices.device_mismatches`), counterfactual branches
   must have been stored, and the model's statistics must be finite. Then the save/load round trip:
   saved on the device, loaded with ``device="cpu"`` (parameters and optimiser states equal, the same
   deterministic actions), trained on for ``--resume-steps`` (a refit included) on the CPU, saved,
   loaded back onto the device, trained on again; after each load no tensor may be elsewhere;
2b. **bfloat16**: a shorter CausalDyna run (``--bf16-train-steps`` after ``--learning-starts``) with
   ``precision="bfloat16"``, audited as in 2;
3. **speed**: SB3 SAC and CausalDyna env steps/s side by side on the device, with
   ``benchmarks/bench_training.py``'s worker (the paper's settings, ``--bench-steps`` env steps of which
   ``--bench-learning-starts`` random; ``--tiny``: a small model side), one after the other in this
   process. Reported, not judged;
4. **update variants**: one SAC update (the paper's networks and batch) on the device: SB3's ``SAC.train``, the
   fused update and the fused update through ``torch.compile`` (``benchmarks/profile_update.py``'s ``compiled``;
   on CUDA also ``compiled-cudagraphs``, inductor's CUDA-graph mode), ``--update-reps`` interleaved reps of
   ``--update-steps`` updates after a 20-update warm-up that holds the compilation (its time reported); the
   compiled variants must equal the fused update within ``COMPILED_TOLERANCE`` after 20 updates on the same
   batches and noise. The timings are reported, not judged: on this project's CPU compiling does not pay
   (``results/benchmarks/sac_update_avx512.md``), and whether it does on a GPU is what this measures.

Exit status: 0 when checks 1, 2, 2b and 4 pass, 1 when one fails (an exception counts as a failure; the
others still run), 2 for bad arguments (e.g. ``--device cuda`` without CUDA).
"""

from __future__ import annotations

import argparse
import datetime
import math
import shlex
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import get_device

from sb3_causaldyna import CausalDyna
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit, write_json
from sb3_causaldyna.hyperparams.schema import TINY_MODEL_BASED
from sb3_causaldyna.testing.devices import device_mismatches
from sb3_causaldyna.testing.fused_sac_equivalence import CASES, compare_with_sb3

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "results" / "benchmarks" / "gpu_check"

#: ``--tiny`` model side of the speed comparison (check 3), as ``bench_training.py --model-kwargs``.
TINY_BENCH_MODEL = [
    "ensemble_size=2",
    "net_arch=[32]",
    "n_rollouts=64",
    "first_fit_max_epochs=2",
    "epoch_size=256",
    "max_epochs=1",
]


def gpu_description(device: th.device) -> dict[str, Any] | None:
    """Name, compute capability, memory and CUDA version of the CUDA device (``None`` off CUDA)."""
    if device.type != "cuda":
        return None
    index = device.index if device.index is not None else th.cuda.current_device()
    props = th.cuda.get_device_properties(index)
    return {
        "name": props.name,
        "capability": f"{props.major}.{props.minor}",
        "memory_gib": round(props.total_memory / 2**30, 1),
        "cuda": th.version.cuda,
        "count": th.cuda.device_count(),
    }


# ---------------------------------------------------------------------------------- checks
def check_fused_update(args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    """Check 1: the fused update against SB3's ``SAC.train`` on the device, every case of ``CASES``."""
    cases, ok = [], True
    for ent_coef, interval, nstep, impl, sb3_first in CASES:
        # (fewer calls: the SB3 calls first stay half of them at most, so the fused update still runs)
        sb3_first = min(sb3_first, args.equivalence_calls // 2)
        result = compare_with_sb3(
            ent_coef, interval, nstep, impl, device=device, n_calls=args.equivalence_calls, sb3_calls_first=sb3_first
        )
        on_device = all(th.device(d).type == device.type for d in result.devices)
        case_ok = result.ok and on_device
        ok &= case_ok
        cases.append(
            {
                "ent_coef": ent_coef,
                "target_update_interval": interval,
                "nstep": nstep,
                "optimizer_impl": impl,
                "sb3_calls_first": sb3_first,
                "ok": case_ok,
                "max_abs_diff": result.max_abs_diff,
                "moved": result.moved,
                "n_updates": list(result.n_updates),
                "devices": sorted(result.devices),
                "mismatches": result.mismatches,
            }
        )
    return {"ok": ok, "cases": cases}


def _state_tensors(model: CausalDyna) -> dict[str, th.Tensor]:
    """Parameters, buffers and optimiser states of a model, on the CPU, by name."""
    out = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    out.update({f"dynamics_model.{k}": v for k, v in model.dynamics_model.state_dict().items()})
    optimizers = {
        "actor.optimizer": model.actor.optimizer,
        "critic.optimizer": model.critic.optimizer,
        "ent_coef_optimizer": model.ent_coef_optimizer,
        "model_optimizer": model.model_optimizer,
    }
    for name, opt in optimizers.items():
        if opt is None:
            continue
        for i, st in opt.state_dict()["state"].items():
            out.update({f"{name}.state[{i}].{k}": v for k, v in st.items() if isinstance(v, th.Tensor)})
    if model.log_ent_coef is not None:
        out["log_ent_coef"] = model.log_ent_coef
    return {k: v.detach().cpu() for k, v in out.items()}


def _differences(a: CausalDyna, b: CausalDyna) -> list[str]:
    """Names of the state tensors that differ between two models (or that only one has)."""
    sa, sb = _state_tensors(a), _state_tensors(b)
    return sorted(k for k in sa.keys() | sb.keys() if k not in sa or k not in sb or not th.equal(sa[k], sb[k].to(sa[k].dtype)))


def _train_and_audit(
    args: argparse.Namespace, device: th.device, settings: dict[str, Any], steps: int
) -> tuple[CausalDyna, dict[str, Any], list[str]]:
    """A CausalDyna run of ``steps`` env steps on the device, its record, and what failed in it: a
    tensor or path output off the device, no fit, no counterfactual transition, a non-finite value."""
    model = CausalDyna("MlpPolicy", args.env, device=device, seed=args.seed, verbose=0, **settings)
    model.set_logger(configure(None, []))
    start = time.perf_counter()
    model.learn(steps)
    wall = time.perf_counter() - start
    failures: list[str] = []
    out: dict[str, Any] = {
        "settings": dict(settings),
        "model_device": str(model.device),
        "env_steps": model.num_timesteps,
        "wall_s": wall,
        "env_steps_per_s": model.num_timesteps / wall,
        "n_model_fits": model.n_model_fits,
        "model_buffer_size": model.model_buffer.size(),
        "model_stats": dict(model.model_stats),
        "timings_s": dict(model.timings),
    }
    if model.device.type != device.type:
        failures.append(f"the model runs on {model.device}, not on {device}")
    out["mismatches"] = device_mismatches(model)
    if out["mismatches"]:
        failures.append(f"tensors not on {device}: {sorted(out['mismatches'])}")
    if model.n_model_fits < 1 or model.model_buffer.size() == 0:
        failures.append("no model fit or an empty model buffer")
    if not model.model_stats.get("counterfactual_share", 0.0) > 0:
        failures.append("no counterfactual transition was stored")
    bad = [k for k, v in model.model_stats.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        failures.append(f"non-finite model statistics: {bad}")
    if any(not th.isfinite(p).all() for p in model.policy.parameters()):
        failures.append("non-finite policy parameters")
    return model, out, failures


def check_causaldyna_run(args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    """Check 2: a CausalDyna run on the device, then the save/load round trip device -> CPU -> device."""
    settings = {**(TINY_MODEL_BASED if args.tiny else {}), "learning_starts": args.learning_starts}
    model, out, failures = _train_and_audit(args, device, settings, args.steps)

    # The round trip: saved on the device, loaded on the CPU, trained, saved, loaded back.
    resume = {"model_kwargs": {"first_fit_max_epochs": args.resume_first_fit_epochs}}
    trip: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        current, probe_obs = model, model.replay_buffer.observations[:32, 0].copy()
        for hop, target in enumerate(("cpu", str(device))):
            path, buffer = Path(tmp) / f"hop{hop}.zip", Path(tmp) / f"hop{hop}_buffer.pkl"
            current.save(path)
            current.save_replay_buffer(buffer)
            loaded = CausalDyna.load(path, env=gym.make(args.env), device=target, **resume)
            loaded.set_logger(configure(None, []))
            row: dict[str, Any] = {"from": str(current.device), "to": str(loaded.device)}
            row["differences"] = _differences(current, loaded)
            ref_actions, _ = current.predict(probe_obs, deterministic=True)
            actions, _ = loaded.predict(probe_obs, deterministic=True)
            row["max_action_diff"] = float(abs(ref_actions - actions).max())
            row["mismatches_after_load"] = device_mismatches(loaded, run_paths=False)
            loaded.load_replay_buffer(buffer)
            fits = loaded.n_model_fits
            loaded.learn(args.resume_steps, reset_num_timesteps=False)
            row["refits_after_load"] = loaded.n_model_fits - fits
            row["mismatches_after_training"] = device_mismatches(loaded)
            if loaded.device.type != th.device(target).type:
                failures.append(f"load(device={target!r}) gave a model on {loaded.device}")
            if row["differences"]:
                failures.append(f"load(device={target!r}) changed {row['differences'][:5]}")
            if row["max_action_diff"] > 1e-4:
                failures.append(f"load(device={target!r}): deterministic actions differ by {row['max_action_diff']:.2e}")
            for key in ("mismatches_after_load", "mismatches_after_training"):
                if row[key]:
                    failures.append(f"load(device={target!r}), {key}: {sorted(row[key])}")
            if row["refits_after_load"] < 1:
                failures.append(f"load(device={target!r}): no refit in {args.resume_steps} steps after loading")
            trip.append(row)
            current = loaded
    out["round_trip"] = trip
    out["failures"] = failures
    out["ok"] = not failures
    return out


def check_bfloat16(args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    """Check 2b: a shorter CausalDyna run with ``precision="bfloat16"`` (autocast on the device), audited
    like check 2: ``--bf16-train-steps`` env steps after ``--learning-starts``."""
    if device.type == "cuda" and not th.cuda.is_bf16_supported():
        return {"ok": True, "skipped": f"{th.cuda.get_device_name(device)} has no bfloat16 support"}
    settings = {**(TINY_MODEL_BASED if args.tiny else {}), "learning_starts": args.learning_starts, "precision": "bfloat16"}
    model, out, failures = _train_and_audit(args, device, settings, args.learning_starts + args.bf16_train_steps)
    if model.compute_dtype is not th.bfloat16:
        failures.append(f"compute_dtype is {model.compute_dtype}, not bfloat16")
    out["failures"] = failures
    out["ok"] = not failures
    return out


def check_speed(args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    """Check 3: SB3 SAC and CausalDyna env steps/s on the device (``bench_training.py``'s worker)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_training

    runs = {}
    for algo in ("sac", "causaldyna"):
        worker_args = argparse.Namespace(
            env=args.env,
            steps=args.bench_steps,
            learning_starts=args.bench_learning_starts,
            seed=args.seed,
            fast_update=None,
            model_kwargs=TINY_BENCH_MODEL if args.tiny else None,
            worker=algo,
            device=str(device),
        )
        runs[algo] = bench_training.worker(worker_args)
    ratio = runs["causaldyna"]["env_steps_per_s"] / runs["sac"]["env_steps_per_s"]
    return {"ok": True, "runs": runs, "causaldyna_vs_sac": ratio}


#: Largest parameter difference allowed between the compiled and the fused update after 20 updates (check 4).
COMPILED_TOLERANCE = 1e-4


def check_update_variants(args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    """Check 4: one SAC update's cost on the device, SB3's ``SAC.train``, the fused update and the fused update
    through ``torch.compile`` (``benchmarks/profile_update.py``'s variants; on CUDA also inductor's CUDA-graph mode),
    interleaved; the compiled updates must equal the fused one within :data:`COMPILED_TOLERANCE`. Timings are
    reported, not judged: whether a compiled path pays on a GPU is what this measures."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import profile_update

    variants = ["sb3", "fused", "compiled"] + (["compiled-cudagraphs"] if device.type == "cuda" else [])
    base = profile_update.make_model(args.env, args.update_fill, args.seed, device)
    runs, warm_up, errors = {}, {}, {}
    for variant in variants:
        try:
            runs[variant] = profile_update.trainer(base, variant)
            start = time.perf_counter()
            runs[variant](20)  # warm-up, and the compiled variants' compilation
            warm_up[variant] = time.perf_counter() - start
        except Exception:  # a variant that cannot run here is reported; the others are still timed
            errors[variant] = traceback.format_exc()
            runs.pop(variant, None)
    times: dict[str, list[float]] = {v: [] for v in runs}
    for _ in range(args.update_reps):
        for variant, fn in runs.items():
            start = time.perf_counter()
            fn(args.update_steps)
            times[variant].append(1e3 * (time.perf_counter() - start) / args.update_steps)
    medians = {v: float(np.median(t)) for v, t in times.items()}
    differences = {}
    for variant, mode in (("compiled", None), ("compiled-cudagraphs", "reduce-overhead")):
        if variant in runs:
            differences[variant] = profile_update.compiled_difference(base, 20, mode)
    ok = "compiled" in runs and all(d <= COMPILED_TOLERANCE for d in differences.values())
    return {
        "ok": ok,
        "ms_per_update_median": medians,
        "ms_per_update_all": {v: [round(x, 3) for x in t] for v, t in times.items()},
        "vs_sb3": {v: medians["sb3"] / m for v, m in medians.items()} if "sb3" in medians else {},
        "warm_up_20_updates_s": warm_up,
        "max_parameter_difference_vs_fused_20_updates": differences,
        "errors": errors,
    }


CHECKS: dict[str, Callable[[argparse.Namespace, th.device], dict[str, Any]]] = {
    "fused_update": check_fused_update,
    "causaldyna_run": check_causaldyna_run,
    "bfloat16_run": check_bfloat16,
    "speed": check_speed,
    "update_variants": check_update_variants,
}


# ---------------------------------------------------------------------------------- report
def _opened(lines: list[str], title: str, check: dict[str, Any]) -> bool:
    """Open a check's section in ``lines``: its title, and its traceback if it raised; whether to go on with its body."""
    lines += ["", title, ""]
    if "error" in check:
        lines += ["```", check["error"], "```"]
        return False
    return True


def render_md(res: dict[str, Any]) -> str:
    """The report: where it ran, then one section per check."""
    machine = res["machine"]
    gpu = machine.get("gpu")
    where = f"{gpu['name']} (CUDA {gpu['cuda']}, {gpu['memory_gib']} GiB)" if gpu else f"{machine['cpu_model']} (no GPU)"
    lines = [
        "# GPU check: the fused update, a CausalDyna run and the save/load round trip on one device, the speed, and the compiled update",
        "",
        f"- result: **{'all checks passed' if res['ok'] else 'FAILED: ' + ', '.join(k for k, c in res['checks'].items() if not c['ok'])}**",
        f"- device: `{res['device']}` on {where}",
        f"- command: `{res['command']}`",
        f"- commit: `{res['commit']}`; date: {res['date']}",
        f"- machine: {machine['cpu_model']}, {machine['cpu_count']} cores, {machine['platform']}",
        f"- versions: {', '.join(f'{k} {v}' for k, v in res['versions'].items())}",
    ]
    checks = res["checks"]
    if "fused_update" in checks:
        c = checks["fused_update"]
        title = f"## 1. Fused update vs SB3's `SAC.train` ({5 * res['args']['equivalence_calls']} updates, rtol 1e-4, atol 1e-5)"
        if _opened(lines, title, c):
            lines += [
                "| ent_coef | target_update_interval | n-step | Adam | SB3 calls first | max abs diff | max change | devices | ok |",
                "|---|---:|---|---|---:|---:|---:|---|---|",
            ]
            for r in c["cases"]:
                lines.append(
                    f"| {r['ent_coef']} | {r['target_update_interval']} | {r['nstep']} | {r['optimizer_impl']} | {r['sb3_calls_first']} | "
                    f"{r['max_abs_diff']:.2e} | {r['moved']:.3f} | {', '.join(r['devices'])} | {r['ok']} |"
                )
    if "causaldyna_run" in checks:
        c = checks["causaldyna_run"]
        if _opened(lines, f"## 2. CausalDyna on `{res['args']['env']}` on `{res['device']}`, then save/load across devices", c):
            s = c["model_stats"]
            lines += [
                f"- {c['env_steps']} env steps ({res['args']['learning_starts']} random) in {c['wall_s']:.1f} s "
                f"({c['env_steps_per_s']:.1f} env steps/s), {c['n_model_fits']} refits; time in model fit "
                f"{c['timings_s']['model_fit']:.1f} s, rollouts {c['timings_s']['rollout']:.1f} s, SAC updates "
                f"{c['timings_s']['policy_update']:.1f} s",
                f"- last refit: holdout MSE {s.get('holdout_mse', float('nan')):.4f}, {int(s.get('transitions', 0))} model "
                f"transitions, counterfactual share {s.get('counterfactual_share', float('nan')):.3f}",
                f"- tensors or path outputs off the device: {len(c['mismatches'])}",
                "",
                "| save on | load on | state differences | max action diff | off-device after load | refits after load | off-device after training |",
                "|---|---|---:|---:|---:|---:|---:|",
            ]
            for r in c["round_trip"]:
                lines.append(
                    f"| {r['from']} | {r['to']} | {len(r['differences'])} | {r['max_action_diff']:.1e} | "
                    f"{len(r['mismatches_after_load'])} | {r['refits_after_load']} | {len(r['mismatches_after_training'])} |"
                )
            lines += [""] + [f"- failure: {f}" for f in c["failures"]]
    if "bfloat16_run" in checks:
        c = checks["bfloat16_run"]
        lines += ["", f'## 2b. CausalDyna with `precision="bfloat16"` on `{res["device"]}`', ""]
        if "error" in c:
            lines += ["```", c["error"], "```"]
        elif "skipped" in c:
            lines += [f"- skipped: {c['skipped']}"]
        else:
            lines += [
                f"- {c['env_steps']} env steps in {c['wall_s']:.1f} s ({c['env_steps_per_s']:.1f} env steps/s), "
                f"{c['n_model_fits']} refits; last holdout MSE {c['model_stats'].get('holdout_mse', float('nan')):.4f}",
                f"- tensors or path outputs off the device: {len(c['mismatches'])}",
            ]
            lines += [f"- failure: {f}" for f in c["failures"]]
    if "speed" in checks:
        c = checks["speed"]
        if _opened(lines, f"## 3. SB3 SAC vs CausalDyna env steps/s on `{res['device']}`", c):
            lines += [
                f"`benchmarks/bench_training.py`'s worker: {res['args']['bench_steps']} env steps, the first "
                f"{res['args']['bench_learning_starts']} random; timed from the first `train()` to the end of `learn()`.",
                "",
                "| algo | env steps/s | timed steps | wall (s) | env step (s) | SAC updates (s) | model fit (s) | rollouts (s) | other (s) |",
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
            ]
            for algo, r in c["runs"].items():
                sp = r["split_s"]
                lines.append(
                    f"| {algo} | {r['env_steps_per_s']:.2f} | {r['timed_env_steps']} | {r['timed_wall_s']:.1f} | {sp['env_step_s']:.1f} | "
                    f"{sp['sac_update_s']:.1f} | {sp['model_fit_s']:.1f} | {sp['rollout_s']:.1f} | {sp['other_s']:.1f} |"
                )
            lines += ["", f"CausalDyna / SB3 SAC: **{c['causaldyna_vs_sac']:.3f}**"]
    if "update_variants" in checks:
        c = checks["update_variants"]
        if _opened(lines, f"## 4. One SAC update on `{res['device']}`: SB3, fused, compiled", c):
            a = res["args"]
            lines += [
                f"`benchmarks/profile_update.py`'s variants, {a['update_reps']} interleaved reps of {a['update_steps']} updates "
                f"on {a['update_fill']} transitions, after a 20-update warm-up (the compilation's time). "
                f"**{'ok' if c['ok'] else 'FAILED'}** (compiled within {COMPILED_TOLERANCE:g} of the fused update after 20 updates).",
                "",
                "| variant | ms per update (median) | vs SB3 | warm-up of 20 updates (s) | max parameter difference vs fused |",
                "|---|---:|---:|---:|---:|",
            ]
            for v, ms in c["ms_per_update_median"].items():
                diff = c["max_parameter_difference_vs_fused_20_updates"].get(v)
                lines.append(
                    f"| {v} | {ms:.3f} | {c['vs_sb3'].get(v, float('nan')):.2f}x | {c['warm_up_20_updates_s'][v]:.1f} | "
                    f"{'-' if diff is None else f'{diff:.2e}'} |"
                )
            for v, err in c["errors"].items():
                lines += ["", f"{v} could not run:", "```", err, "```"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="torch device (default: %(default)s); cpu for the CPU check")
    ap.add_argument("--tiny", action="store_true", help="small networks, batches and model side (the CPU check)")
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=5000, help="env steps of the CausalDyna run (check 2)")
    ap.add_argument("--learning-starts", type=int, default=1000, help="random-action steps of the CausalDyna run")
    ap.add_argument("--resume-steps", type=int, default=200, help="env steps trained after each load (a refit included)")
    ap.add_argument(
        "--resume-first-fit-epochs", type=int, default=20, help="model_first_fit_max_epochs of the refit after each load"
    )
    ap.add_argument(
        "--bf16-train-steps", type=int, default=1000, help="env steps after --learning-starts of the bfloat16 run (check 2b)"
    )
    ap.add_argument("--bench-steps", type=int, default=3000, help="env steps per algorithm of the speed comparison (check 3)")
    ap.add_argument("--bench-learning-starts", type=int, default=1000, help="random-action steps of the speed comparison")
    ap.add_argument(
        "--equivalence-calls", type=int, default=20, help="train() calls of 5 updates per case of check 1 (default: %(default)s)"
    )
    ap.add_argument("--update-fill", type=int, default=3000, help="replay-buffer transitions of the update timing (check 4)")
    ap.add_argument("--update-steps", type=int, default=50, help="updates per timed rep of each variant (check 4)")
    ap.add_argument("--update-reps", type=int, default=5, help="interleaved reps of the update timing (check 4)")
    ap.add_argument("--checks", nargs="+", choices=list(CHECKS), default=list(CHECKS), help="the checks to run (default: all)")
    ap.add_argument(
        "--out",
        default=str(DEFAULT_OUT.relative_to(ROOT)),
        help="path of the .json and .md, without suffix, relative to the repository (default: %(default)s)",
    )
    args = ap.parse_args(argv)
    if args.steps <= args.learning_starts:
        ap.error(f"--steps {args.steps} must be > --learning-starts {args.learning_starts}: nothing would train")
    if args.equivalence_calls < 2:
        ap.error(f"--equivalence-calls {args.equivalence_calls} must be >= 2")
    if args.bench_steps < args.bench_learning_starts + 5:
        ap.error(
            f"--bench-steps {args.bench_steps} must be >= --bench-learning-starts + 5 = {args.bench_learning_starts + 5} (the timed window starts 2 steps after them)"
        )
    try:
        device = th.device(args.device)
    except RuntimeError as exc:
        ap.error(f"--device {args.device!r}: {exc}")
    if device.type == "cuda" and not th.cuda.is_available():
        ap.error(f"--device {args.device}: CUDA is not available here (torch {th.__version__}); --device cpu runs the CPU check")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the checks and write the report; the exit status (0: passed, 1: a check failed)."""
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    device = get_device(args.device)
    machine = machine_description()
    machine["gpu"] = gpu_description(device)
    res: dict[str, Any] = {
        "command": "python benchmarks/gpu_check.py " + shlex.join(argv),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "device": str(device),
        "machine": machine,
        "versions": software_versions(),
        "args": vars(args),
        "checks": {},
    }
    for name in args.checks:
        print(f"[gpu_check] {name} on {device} ...", flush=True)
        start = time.perf_counter()
        try:
            result = CHECKS[name](args, device)
        except Exception:  # a prepared run reports every check: record the failure, go on
            result = {"ok": False, "error": traceback.format_exc()}
        result["seconds"] = time.perf_counter() - start
        res["checks"][name] = result
        print(f"[gpu_check] {name}: {'ok' if result['ok'] else 'FAILED'} ({result['seconds']:.1f} s)", flush=True)
    res["ok"] = all(c["ok"] for c in res["checks"].values())
    out = Path(args.out) if Path(args.out).is_absolute() else ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out.with_suffix(".json"), res)
    out.with_suffix(".md").write_text(render_md(res))
    print(f"[gpu_check] {'all checks passed' if res['ok'] else 'FAILED'}; wrote {out.with_suffix('.json')} and .md", flush=True)
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
