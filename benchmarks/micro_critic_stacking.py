"""Would stacking SAC's two critics into one batched matmul per layer speed up the update? (A
negative result of issue 4, kept so that it can be rerun.)

Usage::

    python benchmarks/micro_critic_stacking.py --reps 3 --iters 500

Forward + backward of two 2 x 256 ReLU critics on a batch of 256 (62 inputs: PushingMass-v0's
53-dim observation and 9-dim action), as SB3 runs them (two ``nn.Sequential``, one ``addmm`` per
layer each) and stacked (weights stacked per layer, one ``baddbmm`` per layer for both). One thread.
"""

from __future__ import annotations

import argparse
import json
import time

import torch as th
from torch import nn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--iters", type=int, default=500)
    args = ap.parse_args()
    th.set_num_threads(1)
    batch, n_in, hidden = 256, 62, 256
    critics = nn.ModuleList(
        nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        for _ in range(2)
    )
    layers = [[q[0], q[2], q[4]] for q in critics]
    x, y = th.randn(batch, n_in), th.randn(batch, 1)

    def separate() -> None:
        sum(((q(x) - y) ** 2).mean() for q in critics).backward()

    def stacked() -> None:
        h = x.expand(2, batch, n_in)
        for j in range(3):
            weight = th.stack([layers[0][j].weight, layers[1][j].weight]).transpose(1, 2)
            bias = th.stack([layers[0][j].bias, layers[1][j].bias]).unsqueeze(1)
            h = th.baddbmm(bias, h, weight)
            if j < 2:
                h = th.relu(h)
        ((h - y) ** 2).mean(dim=(1, 2)).sum().backward()

    variants = {"separate (SB3)": separate, "stacked (baddbmm)": stacked}
    for fn in variants.values():
        for _ in range(50):
            fn()
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.reps):
        for name, fn in variants.items():
            start = time.perf_counter()
            for _ in range(args.iters):
                fn()
            times[name].append((time.perf_counter() - start) / args.iters * 1e3)
    print(json.dumps({name: {"ms_per_iter": [round(t, 3) for t in ts]} for name, ts in times.items()}, indent=1))


if __name__ == "__main__":
    main()
