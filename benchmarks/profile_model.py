"""Cost and accuracy of CausalDyna's model refits and rollouts for several refit budgets.

Usage::

    python benchmarks/profile_model.py --fill 20000 --refits 6 \
        --settings 10000,20,5 2500,8,3 2000,5,2

One process, 1 torch thread, PushingMass-v0, paper model (7 members 3 x 200, batch 256). The
real buffer gets ``--fill`` random-policy transitions and one cold fit with the first setting;
then, for each setting ``epoch_size,max_epochs,patience``, a copy of that model does ``--refits``
warm refits, each after 250 more transitions (the same transitions for every setting). Reported
per setting: mean seconds per refit, epochs, updates, the fit's own holdout MSE, and the MSE of
the elites' mean prediction on an independent test set of 2000 fresh transitions (normalised
target units). Then one ``generate_rollouts`` call is timed and profiled (cProfile, top entries).
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import io
import json
import pstats
import time

import gymnasium as gym
import numpy as np
import torch as th

from sb3_causaldyna import CausalDyna


def collect(env, n, rng):
    obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    rows = []
    for _ in range(n):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, r, term, trunc, info = env.step(a)
        rows.append((obs, nxt, a, r, term, info))
        obs = env.reset()[0] if term or trunc else nxt
    return rows


def add(model, rows):
    for obs, nxt, a, r, term, info in rows:
        model.replay_buffer.add(obs[None], nxt[None], a[None], np.array([r]), np.array([term]), [info])


def test_mse(model, rows):
    obs = th.as_tensor(np.stack([r[0] for r in rows]))
    nxt = th.as_tensor(np.stack([r[1] for r in rows]))
    act = th.as_tensor(np.stack([r[2] for r in rows]))
    rew = th.as_tensor(np.array([r[3] for r in rows], dtype=np.float32))
    dm = model.dynamics_model
    ens = dm.ensemble
    y = (dm.targets(obs, nxt, rew) - ens.target_mean) / ens.target_std
    x = ens.normalize_inputs(th.cat([obs, act], 1))
    return float(ens.mse(x, y)[ens.elites].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fill", type=int, default=20_000)
    ap.add_argument("--refits", type=int, default=6)
    ap.add_argument("--settings", nargs="+", default=["10000,20,5", "2500,8,3", "2000,5,2"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    th.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    env = gym.make("PushingMass-v0")
    settings = [tuple(int(v) for v in s.split(",")) for s in args.settings]
    e0, m0, p0 = settings[0]
    base = CausalDyna(
        "MlpPolicy",
        env,
        learning_starts=0,
        batch_size=256,
        gradient_steps=5,
        seed=args.seed,
        device="cpu",
        model_epoch_size=e0,
        model_max_epochs=m0,
        model_patience=p0,
    )
    from stable_baselines3.common.logger import configure

    base.set_logger(configure(None, [""]))
    add(base, collect(env, args.fill, rng))
    test_rows = collect(env, 2000, rng)
    extra = [collect(env, 250, rng) for _ in range(args.refits)]
    t = time.perf_counter()
    base.refit_and_rollout()
    cold = {
        "seconds": time.perf_counter() - t,
        **{k: base.model_stats[k] for k in ("epochs", "holdout_mse", "fit_seconds")},
        "test_mse": test_mse(base, test_rows),
    }
    print("cold fit", json.dumps(cold), flush=True)
    out = {"cold_fit": cold, "settings": {}}
    for e, m, p in settings:
        model = copy.deepcopy(base)
        model.set_logger(base.logger)
        model.model_epoch_size, model.model_max_epochs, model.model_patience = e, m, p
        model._model_rng = np.random.default_rng(123)
        stats = []
        for rows in extra:
            add(model, rows)
            t = time.perf_counter()
            model.refit_and_rollout()
            dt = time.perf_counter() - t
            s = model.model_stats
            stats.append(
                {
                    "refit_and_rollout_s": dt,
                    "fit_s": s["fit_seconds"],
                    "epochs": s["epochs"],
                    "updates": s["updates"],
                    "holdout_mse": s["holdout_mse"],
                    "test_mse": test_mse(model, test_rows),
                }
            )
        mean = {k: float(np.mean([x[k] for x in stats])) for k in stats[0]}
        mean["test_mse_last"] = stats[-1]["test_mse"]
        out["settings"][f"{e},{m},{p}"] = mean
        print(f"epoch_size={e} max_epochs={m} patience={p}:", json.dumps({k: round(v, 5) for k, v in mean.items()}), flush=True)
    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    base.generate_rollouts(th.as_tensor(base.replay_buffer.observations[: base.replay_buffer.pos, 0]))
    prof.disable()
    out["rollout_s"] = time.perf_counter() - t
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(14)
    print(f"generate_rollouts: {out['rollout_s']:.2f} s, n_rollouts {base.n_rollouts}")
    print(s.getvalue()[-4000:])
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
