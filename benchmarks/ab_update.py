"""A/B timing of the fused SAC update against an earlier commit's, plus Adam's step overhead.

Usage::

    python benchmarks/ab_update.py --base bb1fbc8 --reps 16

One process, 1 torch thread, SAC at the paper's settings (2 x 256, batch 256, ent_coef auto) on
PushingMass-v0's spaces with 3,000 random-policy transitions (``profile_update.make_model``). The
``sb3_causaldyna/sac_update.py`` of ``--base`` is loaded from git next to the current one; two
copies of the same model run ``--steps`` updates each, interleaved rep by rep, so both see the same
machine load. Then ``critic.optimizer.step()`` is timed against
:class:`~sb3_causaldyna.common.fused_sac.adam.AdamKernelStep` on the same fused Adam. Prints JSON.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from profile_update import make_model  # noqa: E402

from sb3_causaldyna.common import fused_sac as sac_update  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def load_base(commit: str):
    source = subprocess.run(
        ["git", "show", f"{commit}:sb3_causaldyna/sac_update.py"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout
    path = Path(tempfile.mkdtemp()) / "base_sac_update.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("base_sac_update", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def time_per_call(fn, n: int) -> float:
    for _ in range(20):
        fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default="bb1fbc8", help="commit whose fused update is the baseline")
    ap.add_argument("--reps", type=int, default=16)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--fill", type=int, default=3000)
    args = ap.parse_args()
    th.set_num_threads(1)
    base_module = load_base(args.base)
    model = make_model("PushingMass-v0", args.fill)
    runs = {
        "base": (base_module.fused_sac_train, copy.deepcopy(model)),
        "current": (sac_update.fused_sac_train, copy.deepcopy(model)),
    }
    for train, m in runs.values():
        m.set_logger(model.logger)
        sac_update.set_optimizer_impl([m.actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer], "fused")
        train(m, 20, 256)
    times = {k: [] for k in runs}
    for _ in range(args.reps):
        for name, (train, m) in runs.items():
            start = time.perf_counter()
            train(m, args.steps, 256)
            times[name].append((time.perf_counter() - start) / args.steps * 1e3)
    paired = np.array(times["base"]) / np.array(times["current"])
    opt = runs["current"][1].critic.optimizer
    for p in runs["current"][1].critic.parameters():
        p.grad = th.randn_like(p) * 1e-3
    kernel = sac_update.AdamKernelStep(opt)
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    out = {
        "command": "python benchmarks/ab_update.py " + " ".join(sys.argv[1:]),
        "base": args.base,
        "ms_per_update": {
            k: {"median": float(np.median(v)), "min": float(min(v)), "all": [round(x, 3) for x in v]} for k, v in times.items()
        },
        "speedup_median_paired": float(np.median(paired)),
        "critic_adam_ms": {
            "optimizer.step": time_per_call(opt.step, 500),
            "AdamKernelStep.step": time_per_call(kernel.step, 500),
        },
        "loadavg": load,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
