"""Training speed of SB3 SAC, MBPO and CausalDyna side by side, at the paper's settings.

Usage (the current table, ``results/benchmarks/training_speed.md``; ``--append`` adds a run to it)::

    python benchmarks/bench_training.py --learning-starts 20000 --steps 25252 --algos sac,causaldyna --parallel --label float32 --append
    python benchmarks/bench_training.py --learning-starts 20000 --steps 25252 --algos sac,causaldyna --parallel \
        --model-kwargs 'precision="bfloat16"' --label bfloat16 --append

Paper settings for all three: batch 256, 5 gradient steps per env step, actor/critic 2 x 256,
lr 1e-4, buffer 100k; MBPO/CausalDyna refit every 250 env steps, K = 10, 7 members 3 x 200.
``--steps`` is the total number of env steps of ``learn()``, the first ``--learning-starts`` of
which are SB3's random-action warm-up (that is the pre-fill of the real buffer). Every algorithm
runs in its own fresh process (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``), one after
the other, or with ``--parallel`` all at the same time, one core each (at most one process per
core), so that each runs under the same load. The timed window starts right after the first ``train()`` call
(for MBPO/CausalDyna that call holds the first model fit on the pre-filled buffer, reported
separately as ``first_train_s``) and ends with ``learn()``; it therefore holds
``(steps - learning_starts - 1) / model_train_freq`` refits.

Reported per algorithm: env steps/s over the timed window and its split: env stepping
(``env.step``/``reset``, timed by a wrapper), SAC updates, model fit, rollouts (CausalDyna's
``timings``) and the rest (action selection, replay buffer writes, callbacks, logging).

Writes ``--out`` + ``.json`` and ``.md`` (default ``results/benchmarks/training_speed``): every run's
command, commit, machine, load average before and after every process, versions and date, and one
table over the runs. Without ``--append`` the file holds this run only. Ratios are only comparable
within one run (same load): never give torch 2 threads while anything else runs, and do not compare
numbers of parallel runs with those of a quiet machine.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_causaldyna.common.dynamics.settings import MODEL_KWARGS_DEFAULTS
from sb3_causaldyna.experiments.records import source_commit

ROOT = Path(__file__).resolve().parent.parent
ALGOS = ("sac", "mbpo", "causaldyna")
DEFAULT_OUT = ROOT / "results" / "benchmarks" / "training_speed"


def loadavg() -> list[float]:
    try:
        with open("/proc/loadavg") as f:
            return [float(x) for x in f.read().split()[:3]]
    except OSError:
        return []


def run_record(script: str, argv: list[str] | None = None) -> dict:
    """The fields a benchmark's record starts with: the command that ran ``benchmarks/<script>`` (``argv``: its
    arguments, default this process's), the UTC date, the commit and the load average."""
    return {
        "command": f"python benchmarks/{script} " + shlex.join(sys.argv[1:] if argv is None else argv),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "loadavg": loadavg(),
    }


def on_onednn(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` with its float32 matrix products on oneDNN (what ``matmul_backend="onednn"`` does in ``train()``)."""
    from sb3_causaldyna.common.matmul import matmul_backend_context

    def run(*args: Any) -> Any:
        with matmul_backend_context("onednn"):
            return fn(*args)

    return run


def write_record(out: str | Path, result: dict, text: str) -> Path:
    """Write a benchmark's record to ``out`` + ``.json`` and its table ``text`` to ``out`` + ``.md`` (``out``
    relative to the repository root unless absolute), and print the table. Values JSON cannot hold (paths,
    dtypes) are written as their ``str``."""
    path = Path(out) if Path(out).is_absolute() else ROOT / out
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    path.with_suffix(".md").write_text(text)
    print(text)
    return path


def machine() -> dict:
    info = {"cpu": platform.processor() or None, "logical_cpus": os.cpu_count()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = {k.strip(): v.strip() for k, v in (ln.split(":", 1) for ln in out.splitlines() if ":" in ln)}
        info["cpu"] = fields.get("Model name", info["cpu"])
    except (OSError, subprocess.CalledProcessError):
        pass
    return info


# ---------------------------------------------------------------------------------- worker
class EnvClock:
    """Seconds spent in ``env.step`` / ``env.reset`` of the envs :meth:`wrap` returns."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def wrap(self, env):
        import gymnasium as gym

        clock = self

        class TimedEnv(gym.Wrapper):
            def step(self, action):
                t = time.perf_counter()
                try:
                    return self.env.step(action)
                finally:
                    clock.seconds += time.perf_counter() - t

            def reset(self, **kwargs):
                t = time.perf_counter()
                try:
                    return self.env.reset(**kwargs)
                finally:
                    clock.seconds += time.perf_counter() - t

        return TimedEnv(env)


def paper_sac_settings(args: argparse.Namespace) -> dict:
    """SAC at the paper's settings (shared by every algorithm timed here, SBX's in ``bench_vs_sbx.py`` too)."""
    return dict(
        learning_rate=1e-4,
        buffer_size=100_000,
        learning_starts=args.learning_starts,
        batch_size=256,
        gradient_steps=5,
        policy_kwargs={"net_arch": [256, 256]},
        seed=args.seed,
        verbose=0,
    )


def timed_learn(model, args: argparse.Namespace, clock: EnvClock, callbacks: list | None = None) -> dict:
    """``model.learn(args.steps)`` with its timed window (from the first ``train()`` call to the end) and the
    split of that window; ``model.timings`` holds the seconds of ``policy_update`` (and the model side's).
    ``callbacks``: more callbacks of ``learn()``."""
    import numpy as np
    from stable_baselines3.common.callbacks import BaseCallback

    fits: list[dict] = []

    class Probe(BaseCallback):
        snap: dict | None = None

        def _on_step(self) -> bool:
            m = self.model
            if self.snap is None and m.num_timesteps >= args.learning_starts + 2:
                Probe.snap = {
                    "t": time.perf_counter(),
                    "steps": m.num_timesteps,
                    "env_s": clock.seconds,
                    "timings": dict(m.timings),
                }
            if getattr(m, "n_model_fits", 0) > len(fits):
                fits.append({k: v for k, v in m.model_stats.items() if isinstance(v, (int, float))})
            return True

    t_start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=[Probe(), *(callbacks or [])], log_interval=10**9)
    t_end = time.perf_counter()
    snap = Probe.snap
    steps = model.num_timesteps - snap["steps"]
    wall = t_end - snap["t"]
    split = {"env_step_s": clock.seconds - snap["env_s"]}
    for key, name in (("sac_update_s", "policy_update"), ("model_fit_s", "model_fit"), ("rollout_s", "rollout")):
        split[key] = model.timings.get(name, 0.0) - snap["timings"].get(name, 0.0)
    split["other_s"] = wall - sum(split.values())
    out = {
        "algo": args.worker,
        "timed_env_steps": steps,
        "timed_wall_s": wall,
        "env_steps_per_s": steps / wall,
        "gradient_steps_timed": 5 * steps,
        "split_s": split,
        "split_share": {k: v / wall for k, v in split.items()},
        "model_share": (split["model_fit_s"] + split["rollout_s"]) / wall,
        "first_train_s": snap["t"] - t_start,
        "total_wall_s": t_end - t_start,
    }
    timed_fits = fits[1:]
    if fits:
        out["first_fit"] = fits[0]
    if timed_fits:
        keys = ("holdout_mse", "epochs", "updates", "fit_seconds", "transitions", "invalid_share")
        out["timed_fits_mean"] = {
            k: float(np.mean([f[k] for f in timed_fits if k in f])) for k in keys if any(k in f for f in timed_fits)
        }
        out["holdout_mse_last"] = timed_fits[-1].get("holdout_mse")
        out["holdout_mse_per_fit"] = [round(f.get("holdout_mse", float("nan")), 6) for f in timed_fits]
        out["refits_timed"] = len(timed_fits)
    return out


def worker(args: argparse.Namespace) -> dict:
    import gymnasium as gym
    import numpy as np
    import torch as th
    from stable_baselines3 import SAC

    import sb3_causaldyna
    from sb3_causaldyna import MBPO, CausalDyna

    th.set_num_threads(1)

    class TimedSAC(SAC):
        def train(self, gradient_steps: int, batch_size: int = 64) -> None:
            t = time.perf_counter()
            super().train(gradient_steps, batch_size)
            self.timings["policy_update"] += time.perf_counter() - t

    common = dict(paper_sac_settings(args), device=getattr(args, "device", "cpu"))
    model_kw = dict(model_train_freq=250, rollout_length=10, model_kwargs=dict(ensemble_size=7, net_arch=(200, 200, 200)))
    if args.fast_update is not None:
        model_kw["fast_update"] = bool(args.fast_update)
    for item in args.model_kwargs or []:
        key, value = item.split("=", 1)
        # A world-model setting goes into model_kwargs, any other key is a constructor argument.
        target = model_kw["model_kwargs"] if key in MODEL_KWARGS_DEFAULTS else model_kw
        target[key] = json.loads(value)
    # "<algo>-onednn": the float32 matrix products on oneDNN: MBPO/CausalDyna's matmul_backend="onednn"; for
    # SB3's SAC, which has no such option, the same torch switch around the whole learn(); "sac-onednn-callback":
    # SB3's SAC with the package's MatmulBackendCallback (its train() only, as the option does).
    by_callback = args.worker == "sac-onednn-callback"
    worker_name = "sac" if by_callback else args.worker
    algo, onednn = worker_name.removesuffix("-onednn"), worker_name.endswith("-onednn")
    if onednn and algo != "sac":
        model_kw["matmul_backend"] = "onednn"
    clock = EnvClock()
    env = clock.wrap(gym.make(args.env))
    if algo == "sac":
        model = TimedSAC("MlpPolicy", env, **common)
        model.timings = {"policy_update": 0.0}
    elif algo == "mbpo":
        model = MBPO("MlpPolicy", env, **common, **model_kw)
    else:
        model = CausalDyna("MlpPolicy", env, **common, **model_kw)

    from sb3_causaldyna.common.matmul import MatmulBackendCallback, matmul_backend_context

    extra = [MatmulBackendCallback("onednn")] if by_callback else []
    with matmul_backend_context("onednn" if onednn and algo == "sac" else "default"):
        out = timed_learn(model, args, clock, extra)
    out["torch_threads"] = th.get_num_threads()
    # Which library did the float32 products: the model's option, for SB3's SAC the torch switch around learn()
    # or the callback around its train().
    out["matmul_backend"] = "onednn" if onednn or by_callback else "default"
    out["versions"] = {
        "python": platform.python_version(),
        "torch": th.__version__,
        "stable_baselines3": __import__("stable_baselines3").__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "sb3_causaldyna": sb3_causaldyna.__version__,
    }
    if algo != "sac":
        out["refits_total"] = model.n_model_fits
        out.setdefault("refits_timed", 0)
        out["fast_update"] = getattr(model, "fast_update", None)
        out["model_settings"] = {
            k: getattr(model, k)
            for k in ("model_epoch_size", "model_max_epochs", "model_patience", "n_rollouts", "model_batch_size", "real_ratio")
        }
    return out


def run_workers(commands: list[tuple[str, list[str]]], env: dict, tag: str) -> list[dict]:
    """Start every ``(name, command)`` at once (a worker writes its result as JSON to ``--worker-out``), wait for all,
    and return their results with the load average before and after each."""
    procs = []
    for name, cmd in commands:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tmp:
            out_path = tmp.name
        before = loadavg()
        print(f"[{tag}] {name}: load {before}", flush=True)
        procs.append((name, out_path, before, subprocess.Popen([*cmd, "--worker-out", out_path], env=env, cwd=ROOT)))
    runs = []
    for name, out_path, before, proc in procs:
        if proc.wait() != 0:
            raise SystemExit(f"[{tag}] {name} failed with exit code {proc.returncode}")
        run = json.loads(Path(out_path).read_text())
        os.unlink(out_path)
        run["load_before"], run["load_after"] = before, loadavg()
        print(f"[{tag}] {name}: {run['env_steps_per_s']:.2f} env steps/s", flush=True)
        runs.append(run)
    return runs


# ---------------------------------------------------------------------------------- driver
def _pair(res: dict) -> tuple[dict | None, dict | None]:
    """The SB3 SAC run and the CausalDyna (else MBPO) run of one invocation."""
    runs = {r["algo"]: r for r in res["runs"]}
    return runs.get("sac"), runs.get("causaldyna") or runs.get("mbpo")


def render_md(invocations: list[dict]) -> str:
    """The table over all runs of the file, then every run's details."""
    lines = [
        "# Training speed: SB3 SAC and CausalDyna at the paper's settings",
        "",
        "Reproduce a row (add `--model-kwargs 'precision=\"bfloat16\"'` for the bfloat16 one):",
        "",
        "```bash",
        "python benchmarks/bench_training.py --learning-starts 20000 --steps 25252 --algos sac,causaldyna --parallel --label <label> --append",
        "```",
        "",
        "Batch 256, 5 SAC updates per env step, refit every 250 steps, K = 10, 7 members of 3 x 200, N_f = 25,600; "
        "20k random-policy transitions pre-filled, then the timed env steps (21 refits); SB3 SAC and CausalDyna in "
        "two processes at the same time, one core each, so that both see the same load. Compare ratios within a row: "
        "the machine's load moves every absolute number between rows.",
        "",
        "| run (`--label`) | commit | date | SB3 SAC env steps/s | CausalDyna env steps/s | vs SB3 SAC | "
        "CausalDyna SAC updates (s) | model fit (s) | rollouts (s) | model share of wall time |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for res in invocations:
        sac, cd = _pair(res)
        if cd is None:
            continue
        ratio = f"{cd['env_steps_per_s'] / sac['env_steps_per_s']:.3f}" if sac else "-"
        sac_speed = f"{sac['env_steps_per_s']:.2f}" if sac else "-"
        kwargs = " ".join(res["args"].get("model_kwargs") or [])
        label = f"`{res['label']}`" + (f" (`{kwargs}`)" if kwargs else "")
        s = cd["split_s"]
        lines.append(
            f"| {label} | `{res.get('commit')}` | {res['date'][:10]} | {sac_speed} | {cd['env_steps_per_s']:.2f} | {ratio} | "
            f"{s['sac_update_s']:.1f} | {s['model_fit_s']:.1f} | {s['rollout_s']:.1f} | {100 * cd['model_share']:.1f}% |"
        )
    for res in invocations:
        lines += ["", *render_run(res)]
    return "\n".join(lines) + "\n"


def render_run(res: dict) -> list[str]:
    """One run's details: command, commit, machine, and the time split of every algorithm."""
    lines = [
        f"## {res['label']}",
        "",
        f"- command: `{res['command']}`",
        f"- date: {res['date']}",
        f"- commit: {res.get('commit')}" + (f" ({res['commit_note']})" if res.get("commit_note") else ""),
        f"- machine: {res['machine']['cpu']}, {res['machine']['logical_cpus']} logical CPUs; 1 torch thread per process, OMP_NUM_THREADS=1",
        f"- env: {res['args']['env']}, {res['args']['steps']} env steps per algorithm, learning_starts {res['args']['learning_starts']} "
        "(random-policy pre-fill); timed window: after the first train() call to the end of learn()",
        f"- versions: {json.dumps(res['runs'][0]['versions']) if res['runs'] else ''}",
        (
            "- processes run at the same time, one core each (same load for all)"
            if res["args"].get("parallel")
            else "- processes run one after the other"
        )
        + "; load average (1/5/15 min) before / after each is in the table",
        "",
        "| algo | env steps/s | vs SAC | timed steps | wall (s) | env step | SAC updates | model fit | rollouts | other | model share | first train() (s) | load before -> after |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    sac = next((r for r in res["runs"] if r["algo"] == "sac"), None)
    for r in res["runs"]:
        s = r["split_s"]
        ratio = f"{r['env_steps_per_s'] / sac['env_steps_per_s']:.3f}" if sac else "-"
        lines.append(
            f"| {r['algo']} | {r['env_steps_per_s']:.2f} | {ratio} | {r['timed_env_steps']} | {r['timed_wall_s']:.1f} | "
            f"{s['env_step_s']:.1f} | {s['sac_update_s']:.1f} | {s['model_fit_s']:.1f} | {s['rollout_s']:.1f} | {s['other_s']:.1f} | "
            f"{100 * r['model_share']:.1f}% | {r['first_train_s']:.1f} | {r['load_before']} -> {r['load_after']} |"
        )
    lines += ["", "Time split in seconds of the timed window. SAC updates = the `train()` SAC part (sampling included).", ""]
    for r in res["runs"]:
        if r["algo"] == "sac":
            continue
        lines.append(
            f"- {r['algo']}: fast_update={r.get('fast_update')}, refits timed {r.get('refits_timed')} (total {r.get('refits_total')}), "
            f"model settings {json.dumps(r.get('model_settings'))}"
        )
        if "timed_fits_mean" in r:
            lines.append(
                f"  - per timed refit (mean): {json.dumps({k: round(v, 5) for k, v in r['timed_fits_mean'].items()})}; "
                f"holdout MSE of the last refit {r['holdout_mse_last']:.5f}"
            )
        if "first_fit" in r:
            lines.append(f"  - first (cold) fit: {json.dumps({k: round(v, 5) for k, v in r['first_fit'].items()})}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--steps", type=int, default=3000, help="total env steps of learn() per algorithm")
    ap.add_argument("--learning-starts", type=int, default=1000)
    ap.add_argument("--algos", default=",".join(ALGOS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="torch device of every algorithm (benchmarks/gpu_check.py runs it on cuda)")
    ap.add_argument("--label", default="run")
    ap.add_argument(
        "--fast-update", type=int, choices=(0, 1), default=None, help="CausalDyna/MBPO fast_update (default: the class default)"
    )
    ap.add_argument(
        "--model-kwargs",
        nargs="*",
        help="extra MBPO/CausalDyna settings as key=json: model_kwargs keys (e.g. max_epochs=5) or constructor "
        "arguments (e.g. n_rollouts=64)",
    )
    ap.add_argument("--parallel", action="store_true", help="run the algorithms at the same time, one core each")
    ap.add_argument(
        "--out",
        default=str(DEFAULT_OUT.relative_to(ROOT)),
        help="path of the .json and .md, without suffix (default: %(default)s)",
    )
    ap.add_argument("--append", action="store_true", help="add this run to the runs already in --out (default: replace them)")
    ap.add_argument("--worker", choices=ALGOS, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        result = worker(args)
        Path(args.worker_out).write_text(json.dumps(result))
        return

    command = "python benchmarks/bench_training.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    res = {
        "label": args.label,
        "command": command,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "machine": machine(),
        "args": vars(args),
        "runs": [],
    }
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    algos = args.algos.split(",")
    if args.parallel and len(algos) > (os.cpu_count() or 1):
        raise SystemExit(f"--parallel: {len(algos)} algorithms but only {os.cpu_count()} CPUs (one process per core)")
    # One after the other, or (--parallel) all at once, one core each: then every process runs
    # under the same load by construction, and the ratios compare like with like.
    groups = [algos] if args.parallel else [[a] for a in algos]
    for group in groups:
        commands = [(algo, [sys.executable, __file__, *sys.argv[1:], "--worker", algo]) for algo in group]
        for run in run_workers(commands, env, "bench"):
            print(
                f"[bench] {run['algo']}: split {json.dumps({k: round(v, 1) for k, v in run['split_s'].items()})}",
                flush=True,
            )
            res["runs"].append(run)
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_suffix(".json")
    invocations = json.loads(path.read_text())["invocations"] if args.append and path.is_file() else []
    invocations.append(res)
    path.write_text(json.dumps({"invocations": invocations}, indent=1) + "\n")
    out.with_suffix(".md").write_text(render_md(invocations))
    print("\n".join(render_run(res)))


if __name__ == "__main__":
    main()
