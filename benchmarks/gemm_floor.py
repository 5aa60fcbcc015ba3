"""The matrix-product floor of an env step: the part of CausalDyna's cost no fusion or compiler can remove.

Usage (the current table, ``results/benchmarks/gemm_floor.md``; the training cells paused, one core)::

    OMP_NUM_THREADS=1 PYTHONPATH=. taskset -c 0 python benchmarks/gemm_floor.py --algo causaldyna \
        --matmul-backend onednn --out results/benchmarks/gemm_floor

One process, 1 torch thread. The model is ``CausalDyna(--env)`` (or ``MBPO``) built from the env id, i.e. with
the entry's settings in ``hyperparams/`` (for ``PushingMassUnbalanced-v0``: 5 SAC updates per env step, batch 256,
2 x 256 networks, refits every 250 env steps with 200 minibatches of the 7-member ensemble, ``N_f`` branches of
``K`` steps), ``--matmul-backend`` its ``matmul_backend``. It learns ``--warm-steps`` env steps (the random prefill,
the first fit, some refit cycles), then ``--cycles`` pairs of cycles of ``model_train_freq`` env steps, each
holding one refit, its rollouts and ``model_train_freq`` x ``gradient_steps`` SAC updates:

1. timed: wall time of a cycle, split into phases by wrappers on the model's methods (``fit_model``: model fit;
   ``generate_rollouts``: rollouts; the rest of ``train()``: SAC updates; outside ``train()``: acting, env and
   buffers), exclusive of nested phases;
2. recorded: every ATen op a cycle dispatches is counted per phase (``TorchDispatchMode``), and every matrix
   product (``mm``, ``addmm``, ``bmm``, ``baddbmm``) is kept with its operands' shapes, strides, dtype and the
   oneDNN switch (``torch.backends.mkldnn.matmul.fp32_precision``) in force when it ran.

The products' time of a phase is measured twice: **in place**, each product timed where it ran in the recorded
cycles (``perf_counter`` around the call, inside the dispatch mode; the mode's own work falls outside), and
**replayed alone**: each distinct product (same shapes, strides, dtype and library) run ``--inner`` times on
fresh operands, best of ``--reps``, times its count (hot caches, no other work between; the best-library replay
takes each product on the faster of torch's default library, MKL here, and oneDNN). The in-place time is the
one compared with the measured phase: on a shared machine whose speed drifts over minutes, a replay taken
after the cycles can read slower or faster than the products ran (two quiet runs an hour apart differed by
1.5x). ``--cycles`` timed and recorded cycles alternate, and their medians are reported. Either way the float32
arithmetic is the algorithm's (the same products at the same precision): only faster products, or less of the
algorithm, can go below it. The record also gives the GFLOP per phase and the rate the replay reached.

``--reference`` names a ``benchmarks/bench_vs_sbx.py`` record (run beside this one, on the same machine and load)
whose SBX SAC row and CausalDyna row (``--reference-variant``, ``--own-variant``) are compared with the products:
their in-place share of CausalDyna's measured step here, times CausalDyna's step in that record, is their time in
that record's terms; if it is near or above SBX's whole step, no update fusion or compilation can put CausalDyna at
SBX's speed on this CPU at float32.

The timed and recorded cycles must do the same work for the products' share to mean anything: true of a fixed fit budget (the
PushingMass entries: 20 epochs of 10 minibatches); with an early-stopping fit (e.g. ``PuckMass-v0``'s) their
refits may run different numbers of epochs and the fit's products may exceed its measured time.

Writes ``--out`` + ``.json`` and ``.md`` with the command, commit, machine and load.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch as th
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_training import run_record, write_record  # noqa: E402

from sb3_causaldyna.experiments.records import machine_description, software_versions  # noqa: E402

aten = th.ops.aten
MATRIX_PRODUCTS = {aten.mm.default, aten.addmm.default, aten.bmm.default, aten.baddbmm.default}
PHASES = ("SAC updates", "model fit", "rollouts", "acting, env, buffers")


def _onednn_flag() -> str:
    matmul = getattr(th.backends.mkldnn, "matmul", None)
    return str(getattr(matmul, "fp32_precision", "none"))


@contextmanager
def _onednn_flag_set(value: str) -> Iterator[None]:
    matmul = getattr(th.backends.mkldnn, "matmul", None)
    if matmul is None or not hasattr(matmul, "fp32_precision"):
        yield
        return
    previous = matmul.fp32_precision
    matmul.fp32_precision = value
    try:
        yield
    finally:
        matmul.fp32_precision = previous


class PhaseClock:
    """Which phase the model is in (a stack: ``fit_model`` runs inside ``train()``), and each phase's exclusive time."""

    def __init__(self) -> None:
        self.stack = [PHASES[3]]
        self.seconds: dict[str, float] = defaultdict(float)
        self._since = time.perf_counter()

    @property
    def phase(self) -> str:
        return self.stack[-1]

    def _switch(self) -> None:
        now = time.perf_counter()
        self.seconds[self.stack[-1]] += now - self._since
        self._since = now

    def wrap(self, phase: str, method: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(method)
        def run(*args: Any, **kwargs: Any) -> Any:
            self._switch()
            self.stack.append(phase)
            try:
                return method(*args, **kwargs)
            finally:
                self._switch()
                self.stack.pop()

        return run

    def reset(self) -> None:
        self.seconds.clear()
        self._since = time.perf_counter()

    def stop(self) -> None:
        self._switch()


class MatrixProductLog(TorchDispatchMode):
    """Counts every dispatched ATen op per phase and keeps every matrix product's signature."""

    def __init__(self, clock: PhaseClock) -> None:
        super().__init__()
        self.clock = clock
        self.ops: Counter[str] = Counter()
        self.products: Counter[tuple] = Counter()
        #: seconds spent inside the matrix products, per phase, timed where they ran (in the cycle, not replayed)
        self.product_seconds: dict[str, float] = defaultdict(float)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        phase = self.clock.phase
        self.ops[phase] += 1
        if func not in MATRIX_PRODUCTS:
            return func(*args, **(kwargs or {}))
        tensors = tuple((tuple(a.shape), a.stride(), str(a.dtype)) for a in args if isinstance(a, th.Tensor))
        self.products[(phase, str(func), tensors, _onednn_flag())] += 1
        start = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        self.product_seconds[phase] += time.perf_counter() - start
        return out


def product_flops(func: str, tensors: tuple) -> int:
    """Floating-point operations (multiply + add) of one matrix product from its operands' shapes."""
    shapes = [t[0] for t in tensors]
    if func.startswith("aten.addmm") or func.startswith("aten.baddbmm"):
        shapes = shapes[1:]  # the added term
    a, b = shapes[0], shapes[1]
    batch = a[0] if len(a) == 3 else 1
    return 2 * batch * a[-2] * a[-1] * b[-1]


def _operand(shape: tuple, stride: tuple, dtype: th.dtype) -> th.Tensor:
    """A random tensor of this shape and these strides (0 strides, as of a broadcast bias, allowed)."""
    size = 1 + sum((n - 1) * st for n, st in zip(shape, stride, strict=True) if n > 0)
    return th.randn(size, dtype=dtype).as_strided(shape, stride)


def replay_seconds(func: str, tensors: tuple, flag: str, inner: int, reps: int) -> float:
    """Best-of-``reps`` mean time of one matrix product with these operands, run alone ``inner`` times."""
    op = {str(f): f for f in MATRIX_PRODUCTS}[func]
    operands = [_operand(shape, stride, getattr(th, dtype.removeprefix("torch."))) for shape, stride, dtype in tensors]
    best = float("inf")
    with _onednn_flag_set(flag), th.no_grad():
        for _ in range(3):
            op(*operands)
        for _ in range(reps):
            start = time.perf_counter()
            for _ in range(inner):
                op(*operands)
            best = min(best, (time.perf_counter() - start) / inner)
    return best


def build_model(algo: str, env_id: str, matmul_backend: str, seed: int) -> Any:
    from sb3_causaldyna import MBPO, CausalDyna

    cls = {"causaldyna": CausalDyna, "mbpo": MBPO}[algo]
    return cls(env_id, seed=seed, device="cpu", matmul_backend=matmul_backend)


def install_phases(model: Any, clock: PhaseClock) -> None:
    """Instance-level wrappers: the model's ``train``, ``fit_model`` and ``generate_rollouts`` tell ``clock`` their phase."""
    for name, phase in (("train", PHASES[0]), ("fit_model", PHASES[1]), ("generate_rollouts", PHASES[2])):
        setattr(model, name, clock.wrap(phase, getattr(model, name)))


def measure(args: argparse.Namespace) -> dict[str, Any]:
    th.set_num_threads(1)
    model = build_model(args.algo, args.env, args.matmul_backend, args.seed)
    cycle = int(model.model_train_freq)
    if args.warm_steps % cycle:
        raise SystemExit(
            f"--warm-steps={args.warm_steps}: a multiple of model_train_freq ({cycle}), so that each cycle holds one refit"
        )
    start = time.perf_counter()
    model.learn(args.warm_steps)
    warm_s = time.perf_counter() - start
    clock = PhaseClock()
    install_phases(model, clock)

    # Timed and recorded cycles alternate: the machine's speed drifts over minutes (a shared VM), and the medians
    # of interleaved cycles compare like with like.
    walls, timed_runs, in_situ_runs = [], [], []
    log = MatrixProductLog(clock)
    for _ in range(args.cycles):
        clock.reset()
        start = time.perf_counter()
        model.learn(cycle, reset_num_timesteps=False)
        walls.append(time.perf_counter() - start)
        clock.stop()
        timed_runs.append({p: clock.seconds.get(p, 0.0) for p in PHASES})
        log = MatrixProductLog(clock)
        clock.reset()
        with log:
            model.learn(cycle, reset_num_timesteps=False)
        clock.stop()
        in_situ_runs.append({p: log.product_seconds.get(p, 0.0) for p in PHASES})
    timed = {p: statistics.median(r[p] for r in timed_runs) for p in PHASES}
    in_situ = {p: statistics.median(r[p] for r in in_situ_runs) for p in PHASES}
    wall = statistics.median(walls)

    per_phase: dict[str, dict[str, float]] = {p: {"floor_s": 0.0, "best_s": 0.0, "gflop": 0.0, "products": 0} for p in PHASES}
    distinct = []
    flags = ("none", "bf16")  # torch's default float32 products (MKL here) and oneDNN's
    for (phase, func, tensors, flag), count in log.products.items():
        seconds = replay_seconds(func, tensors, flag, args.inner, args.reps)
        other = replay_seconds(func, tensors, flags[flag == "none"], args.inner, args.reps) if flag in flags else seconds
        flops = product_flops(func, tensors)
        row = per_phase[phase]
        row["floor_s"] += seconds * count
        row["best_s"] += min(seconds, other) * count
        row["gflop"] += flops * count / 1e9
        row["products"] += count
        distinct.append({
            "phase": phase, "op": func, "operands": [list(t[0]) for t in tensors], "strides": [list(t[1]) for t in tensors],
            "onednn_flag": flag, "count": count, "us_each": round(seconds * 1e6, 2),
            "us_each_other_library": round(other * 1e6, 2),
            "gflop_per_s": round(flops / seconds / 1e9, 1),
        })  # fmt: skip
    phases = {}
    for p in PHASES:
        row = per_phase[p]
        phases[p] = {
            "measured_ms_per_env_step": 1e3 * timed[p] / cycle,
            "in_situ_ms_per_env_step": 1e3 * in_situ[p] / cycle,
            "in_situ_share_of_measured": in_situ[p] / timed[p] if timed[p] > 0 else None,
            "floor_ms_per_env_step": 1e3 * row["floor_s"] / cycle,
            "floor_share_of_measured": row["floor_s"] / timed[p] if timed[p] > 0 else None,
            "best_library_floor_ms_per_env_step": 1e3 * row["best_s"] / cycle,
            "gflop_per_env_step": row["gflop"] / cycle,
            "matrix_products_per_env_step": row["products"] / cycle,
            "aten_ops_per_env_step": log.ops[p] / cycle,
        }
    in_situ_ms = 1e3 * statistics.median(sum(r.values()) for r in in_situ_runs) / cycle
    floor_ms = sum(r["floor_ms_per_env_step"] for r in phases.values())
    best_ms = sum(r["best_library_floor_ms_per_env_step"] for r in phases.values())
    machine = machine_description()
    return {
        **run_record("gemm_floor.py"),
        "machine": f"{machine.get('cpu_model')} ({machine.get('cpu_capability')}), {machine.get('cpu_count')} cores",
        "versions": software_versions(),
        "args": vars(args),
        "settings": {
            "model_train_freq": cycle,
            "gradient_steps": model.gradient_steps,
            "batch_size": model.batch_size,
            "rollout_length": getattr(model, "rollout_length", None),
            "n_rollouts": getattr(model, "n_rollouts", None),
        },  # fmt: skip
        "warm_up_s": round(warm_s, 1),
        "measured_ms_per_env_step": 1e3 * wall / cycle,
        "in_situ_ms_per_env_step": in_situ_ms,
        "measured_ms_per_env_step_each_cycle": [1e3 * w / cycle for w in walls],
        "in_situ_ms_per_env_step_each_cycle": [1e3 * sum(r.values()) / cycle for r in in_situ_runs],
        "floor_ms_per_env_step": floor_ms,
        "best_library_floor_ms_per_env_step": best_ms,
        "reference": reference_rows(args),
        "phases": phases,
        "products": sorted(distinct, key=lambda d: -d["us_each"] * d["count"]),
    }


def reference_rows(args: argparse.Namespace) -> dict[str, Any] | None:
    """The reference and own variants' ms per env step in the ``--reference`` record (None without one)."""
    if not args.reference:
        return None
    record = json.loads(Path(args.reference).read_text())
    rows = {row["variant"]: row for row in record["table"]}
    missing = [v for v in (args.reference_variant, args.own_variant) if v not in rows]
    if missing:
        raise SystemExit(f"--reference={args.reference}: no row for {missing} (it has {sorted(rows)})")
    return {
        "file": args.reference, "date": record.get("date"),
        "reference_variant": args.reference_variant, "own_variant": args.own_variant,
        "reference_ms_per_env_step": 1e3 / rows[args.reference_variant]["env_steps_per_s"],
        "own_ms_per_env_step": 1e3 / rows[args.own_variant]["env_steps_per_s"],
    }  # fmt: skip


def render_md(result: dict) -> str:
    ref = result["reference"]
    cycles = result["args"]["cycles"]
    lines = [
        f"# The matrix-product floor of a {result['args']['algo']} env step ({result['args']['env']}, "
        f"matmul_backend={result['args']['matmul_backend']!r})",
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}; commit: {result['commit']}",
        f"- machine: {result['machine']}; 1 torch thread; load average at the end: {result['loadavg']}",
        f"- settings (the entry's): {result['settings']}; warm-up {result['args']['warm_steps']} env steps "
        f"({result['warm_up_s']} s), then {cycles} timed and {cycles} recorded cycles of "
        f"{result['settings']['model_train_freq']} env steps, alternating (medians)",
        "",
        "| phase | measured ms / env step | products in place, ms | share of measured | products replayed alone, ms | "
        "best library, replayed, ms | GFLOP / env step | products / env step | ATen ops / env step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, row in result["phases"].items():
        share = row["in_situ_share_of_measured"]
        lines.append(
            f"| {name} | {row['measured_ms_per_env_step']:.2f} | {row['in_situ_ms_per_env_step']:.2f} | "
            f"{'-' if share is None else f'{share:.0%}'} | {row['floor_ms_per_env_step']:.2f} | "
            f"{row['best_library_floor_ms_per_env_step']:.2f} | {row['gflop_per_env_step']:.3f} | "
            f"{row['matrix_products_per_env_step']:.0f} | {row['aten_ops_per_env_step']:.0f} |"
        )
    measured, in_situ = result["measured_ms_per_env_step"], result["in_situ_ms_per_env_step"]
    floor, best = result["floor_ms_per_env_step"], result["best_library_floor_ms_per_env_step"]
    lines.append(
        f"| **whole env step** | **{measured:.2f}** | **{in_situ:.2f}** | {in_situ / measured:.0%} | {floor:.2f} | {best:.2f} | | | |"
    )
    each = ", ".join(f"{x:.1f}" for x in result["measured_ms_per_env_step_each_cycle"])
    each_in_situ = ", ".join(f"{x:.1f}" for x in result["in_situ_ms_per_env_step_each_cycle"])
    lines += [
        "",
        f"Each cycle, ms per env step: measured {each}; products in place {each_in_situ}. Env steps/s: measured "
        f"{1e3 / measured:.2f}; with nothing but the products (in place) {1e3 / in_situ:.2f}.",
    ]
    if ref:
        share = in_situ / measured
        in_ref = share * ref["own_ms_per_env_step"]
        lines.append(
            f"Against `{ref['file']}` ({ref['date']}): {ref['reference_variant']} {ref['reference_ms_per_env_step']:.2f} ms per "
            f"env step, {ref['own_variant']} {ref['own_ms_per_env_step']:.2f} ms. The products' share of the measured step "
            f"here ({share:.0%}) puts them at {in_ref:.2f} ms in that record's terms: "
            f"**{in_ref / ref['reference_ms_per_env_step']:.2f}x {ref['reference_variant']}'s whole env step**."
        )
    lines += ["", "The ten costliest distinct products (replayed alone):", "",
              "| phase | op | operands | strides | oneDNN switch | count per cycle | us each | GFLOP/s | us each, other library |",
              "|---|---|---|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for d in result["products"][:10]:
        lines.append(
            f"| {d['phase']} | {d['op']} | {d['operands']} | {d['strides']} | {d['onednn_flag']} | {d['count']} | "
            f"{d['us_each']} | {d['gflop_per_s']} | {d['us_each_other_library']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=("causaldyna", "mbpo"), default="causaldyna")
    ap.add_argument("--env", default="PushingMassUnbalanced-v0")
    ap.add_argument("--matmul-backend", choices=("default", "onednn"), default="onednn")
    ap.add_argument(
        "--warm-steps", type=int, default=6000, help="env steps learnt before the cycles (a multiple of model_train_freq)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cycles", type=int, default=3, help="timed and recorded cycles, alternating (medians reported)")
    ap.add_argument("--inner", type=int, default=20, help="calls of each distinct product per timed rep")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--reference", help="a bench_vs_sbx.py .json record to compare the floor with")
    ap.add_argument("--reference-variant", default="sbx", help="the reference method's variant in --reference")
    ap.add_argument("--own-variant", default="causaldyna-onednn", help="this model's variant in --reference")
    ap.add_argument("--out", default="results/benchmarks/gemm_floor", help="path of the .json and .md, without suffix")
    args = ap.parse_args(argv)
    result = measure(args)
    write_record(args.out, result, render_md(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
