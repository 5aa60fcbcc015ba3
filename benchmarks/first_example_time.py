"""The README's first Python example, timed (issue 36.1): ``CausalDyna("PuckMass-v0").learn(15_000)``.

Usage (on a quiet core)::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/first_example_time.py

Prints one JSON line: the import and construction time, the ``learn`` time, the refits.
"""

import importlib
import json
import platform
import time

import torch


def main() -> None:
    t0 = time.perf_counter()
    causaldyna = importlib.import_module("sb3_causaldyna")  # the import is part of what a user waits for
    torch.set_num_threads(1)
    model = causaldyna.CausalDyna("PuckMass-v0")  # the puck's settings: small networks, 2 updates per step
    t1 = time.perf_counter()
    model.learn(15_000)
    t2 = time.perf_counter()
    result = {
        "import_and_construct_s": round(t1 - t0, 1),
        "learn_15000_s": round(t2 - t1, 1),
        "total_s": round(t2 - t0, 1),
        "n_model_fits": model.n_model_fits,
        "machine": platform.processor() or platform.machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
