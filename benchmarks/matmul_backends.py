"""Float32 matrix products on one core: torch's default library (MKL on x86) against oneDNN, numpy's BLAS and JAX.

Usage (the current table, ``results/benchmarks/matmul_backend.md``)::

    taskset -c 0 python benchmarks/matmul_backends.py --out results/benchmarks/matmul_backend
    taskset -c 0 /path/to/venv-with-jax/bin/python benchmarks/matmul_backends.py ...   # adds the jax column

One process, one thread (torch ``set_num_threads(1)``, ``OMP/MKL/OPENBLAS_NUM_THREADS=1``, JAX's
``XLA_FLAGS``, set before anything is imported). The libraries are interleaved rep by rep. Rows:

- ``mm m x k x n``: one product of the shapes the SAC networks multiply (batch 256, the first layer's
  65 inputs, 256 hidden) and the ensemble's (7 members x 256 rows through 200 hidden);
- ``SAC MLP fwd+bwd``: an ``nn.Sequential`` critic (65 -> 256 -> 256 -> 1, ReLU) on a batch of 256, forward
  and backward;
- ``ensemble baddbmm fwd+bwd``: one ensemble layer (7 members, 256 rows, 200 -> 200) forward and backward.

Columns: ``torch`` (the default: MKL), ``torch onednn`` (``matmul_backend="onednn"``'s switch, see
:mod:`sb3_causaldyna.common.matmul`), ``numpy`` (its BLAS, for the products only), ``jax`` (jitted, only where
this Python has JAX). Also records the probe's relative error of each torch setting (float32 ~1e-7) and
torch's CPU capability. Writes ``--out`` + ``.json`` and ``.md``.
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from bench_training import run_record, write_record  # noqa: E402  (benchmarks/ is on sys.path: scripts run from it)

from sb3_causaldyna.common.matmul import check_onednn_float32, matmul_backend_context, probe_relative_error  # noqa: E402
from sb3_causaldyna.experiments.records import machine_description  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PRODUCTS = ((256, 65, 256), (256, 256, 256), (256, 256, 1), (7 * 256, 200, 200))


def per_call_us(fn: Callable[[], object], calls: int) -> float:
    """Microseconds per call of ``fn`` over ``calls`` calls."""
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def torch_cases() -> dict[str, Callable[[], object]]:
    """Row name -> one call of the row's torch work."""
    gen = th.Generator().manual_seed(0)
    cases: dict[str, Callable[[], object]] = {}
    for m, k, n in PRODUCTS:
        a, b = th.randn(m, k, generator=gen), th.randn(k, n, generator=gen)
        cases[f"mm {m} x {k} x {n}"] = lambda a=a, b=b: a @ b
    x = th.randn(256, 65, generator=gen)
    net = th.nn.Sequential(th.nn.Linear(65, 256), th.nn.ReLU(), th.nn.Linear(256, 256), th.nn.ReLU(), th.nn.Linear(256, 1))
    cases["SAC MLP fwd+bwd"] = lambda: net(x).sum().backward()
    xb, bias = th.randn(7, 256, 200, generator=gen), th.randn(7, 1, 200, generator=gen)
    w = th.randn(7, 200, 200, generator=gen, requires_grad=True)
    cases["ensemble baddbmm fwd+bwd"] = lambda: th.baddbmm(bias, xb, w).sum().backward()
    return cases


def other_cases() -> dict[str, dict[str, Callable[[], object]]]:
    """Library -> row name -> one call (products only): numpy, and JAX where importable."""
    rng = np.random.default_rng(0)
    arrays = {
        (m, k, n): (rng.standard_normal((m, k), np.float32), rng.standard_normal((k, n), np.float32)) for m, k, n in PRODUCTS
    }
    out = {"numpy": {f"mm {m} x {k} x {n}": (lambda a=a, b=b: a @ b) for (m, k, n), (a, b) in arrays.items()}}
    try:
        import jax
        import jax.numpy as jnp
    except ImportError:
        return out
    product = jax.jit(lambda a, b: a @ b)
    out["jax"] = {}
    for (m, k, n), (a, b) in arrays.items():
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        product(ja, jb).block_until_ready()  # compiled outside the timing
        out["jax"][f"mm {m} x {k} x {n}"] = lambda ja=ja, jb=jb: product(ja, jb).block_until_ready()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--calls", type=int, default=100, help="calls per rep and row")
    ap.add_argument("--out", default="results/benchmarks/matmul_backend")
    args = ap.parse_args()
    th.set_num_threads(1)
    unavailable = check_onednn_float32()
    settings: dict[str, Callable[[], contextlib.AbstractContextManager]] = {"torch": contextlib.nullcontext}
    if unavailable is None:
        settings["torch onednn"] = lambda: matmul_backend_context("onednn")
    cases = torch_cases()
    others = other_cases()
    times: dict[str, dict[str, list[float]]] = {row: {} for row in cases}
    for _ in range(args.reps):
        for row, fn in cases.items():
            for name, context in settings.items():
                with context():
                    fn()  # warm (oneDNN builds its kernel on the first call of a shape)
                    times[row].setdefault(name, []).append(per_call_us(fn, args.calls))
            for library, rows in others.items():
                if row in rows:
                    rows[row]()
                    times[row].setdefault(library, []).append(per_call_us(rows[row], args.calls))
    columns = [*settings, *others]
    table = {row: {name: statistics.median(t) for name, t in by.items()} for row, by in times.items()}
    probe = {name: probe_relative_error(context) for name, context in settings.items()}
    machine = machine_description()
    result = {
        **run_record("matmul_backends.py"),
        "machine": f"{machine.get('cpu_model')}; torch {th.__version__}, cpu_capability {machine['cpu_capability']}",
        "affinity": sorted(os.sched_getaffinity(0)),
        "onednn_unavailable": unavailable,
        "probe_relative_error": probe,
        "us_median": table,
        "us_all": {row: {k: [round(x, 1) for x in v] for k, v in by.items()} for row, by in times.items()},
    }
    lines = [
        "# Float32 matrix products on one core: torch's default (MKL) against oneDNN, numpy and JAX",
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}; commit: {result['commit']}",
        f"- machine: {result['machine']}; cores used: {result['affinity']}; load average at the end: {result['loadavg']}",
        f"- probe relative error (float32 ~1e-7, bfloat16 ~1e-3): {', '.join(f'{k} {v:.1e}' for k, v in probe.items())}"
        + (f"; oneDNN not run: {unavailable}" if unavailable else ""),
        f"- microseconds per call, median of {args.reps} reps of {args.calls} calls, the libraries interleaved rep by rep",
        "",
        "| work | " + " | ".join(columns) + " | torch / best other |",
        "|---|" + "---:|" * len(columns) + "---:|",
    ]
    for row, by in table.items():
        others_here = [v for k, v in by.items() if k != "torch"]
        ratio = f"{by['torch'] / min(others_here):.2f}x" if others_here else "-"
        cells = [f"{by[c]:.0f}" if c in by else "-" for c in columns]
        lines.append(f"| {row} | " + " | ".join(cells) + f" | {ratio} |")
    write_record(args.out, result, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
