"""How well do the trained world models of an experiment predict real transitions, per property value?

CausalDyna's counterfactual rollouts are only as good as the model at the counterfactual values,
which it has never seen in real data. This script loads the final checkpoint of every CausalDyna /
MBPO cell of an experiment folder, runs the cell's own policy in the real env at each value of the
env's evaluation sweep, and measures the model's one-step error on those real transitions: the
elites' mean prediction of the change of the dynamic entries, as MSE in the model's normalised
target units (1.0 = the variance of the training targets).

Usage::

    python benchmarks/model_error_by_property.py results/puck-ood --episodes 3

Writes ``<folder>/model_error_by_property.csv`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th

from sb3_causaldyna import MBPO, CausalDyna

ALGOS = {"causaldyna": CausalDyna, "mbpo": MBPO}


def real_transitions(model, env: gym.Env, name: str, value: float, episodes: int, seed: int) -> tuple[np.ndarray, ...]:
    obs_l, act_l, next_l = [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep, options={name: value})
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            next_obs, _, terminated, truncated, _ = env.step(action)
            obs_l.append(obs)
            act_l.append(model.policy.scale_action(action))
            next_l.append(next_obs)
            obs, done = next_obs, terminated or truncated
    return np.array(obs_l, np.float32), np.array(act_l, np.float32), np.array(next_l, np.float32)


@th.no_grad()
def normalised_error(model, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray) -> float:
    dm = model.dynamics_model
    ens = dm.ensemble
    o, a, n = (th.as_tensor(x) for x in (obs, act, next_obs))
    target = (n[:, dm.dynamic_idx] - o[:, dm.dynamic_idx] - ens.target_mean[: dm.n_dynamic]) / ens.target_std[: dm.n_dynamic]
    x = ens.normalize_inputs(th.cat([o, a], 1)).expand(ens.elites.numel(), -1, -1)
    mean, _ = ens(x, ens.elites)
    return float(((mean.mean(0)[:, : dm.n_dynamic] - target) ** 2).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=20000)
    args = parser.parse_args()
    th.set_num_threads(1)
    experiment = json.loads((args.folder / "experiment.json").read_text())
    env_id = experiment.get("env_id") or experiment["env"]
    env = gym.make(env_id)
    name, values = next(iter(env.unwrapped.evaluation_values.items()))
    low, high = env.unwrapped.property_distributions[name].support
    rows = []
    for algo, cls in ALGOS.items():
        for cell in sorted((args.folder / algo).glob("seed_*")):
            state = json.loads((cell / "checkpoint" / "state.json").read_text())
            model_path = cell / "checkpoint" / state["directory"] / "model.zip"
            model = cls.load(model_path, device="cpu")
            for value in values:
                data = real_transitions(model, env, name, float(value), args.episodes, args.seed)
                rows.append(
                    {
                        "algo": algo,
                        "seed": int(cell.name.split("_")[1]),
                        "value": float(value),
                        "seen": bool(low <= value <= high),
                        "one_step_mse": normalised_error(model, *data),
                    }
                )
    table = pd.DataFrame(rows)
    table.to_csv(args.folder / "model_error_by_property.csv", index=False)
    summary = table.groupby(["value", "algo"])["one_step_mse"].agg(["mean", "std"])
    algos = sorted(table["algo"].unique())
    header = f"| {name} | seen | " + " | ".join(f"{a} (mean ± std over seeds)" for a in algos) + " |"
    body = [header, "|---:|:---:|" + "---:|" * len(algos)]
    for value in values:
        cells = [f"{summary.loc[(float(value), a), 'mean']:.3f} ± {summary.loc[(float(value), a), 'std']:.3f}" for a in algos]
        body.append(f"| {value} | {'yes' if low <= value <= high else 'no'} | " + " | ".join(cells) + " |")
    lines = [
        f"# World-model one-step error on real transitions, per {name} ({env_id})",
        "",
        f"Command: `python benchmarks/model_error_by_property.py {args.folder} --episodes {args.episodes} --seed {args.seed}`",
        "",
        f"Final checkpoint of every cell; the cell's own deterministic policy, {args.episodes} real episodes per value; "
        "MSE of the elites' mean predicted change of the dynamic entries in normalised target units "
        f"(1.0 = variance of the training targets). Training range of {name}: [{low}, {high}].",
        "",
        *body,
    ]
    (args.folder / "model_error_by_property.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
