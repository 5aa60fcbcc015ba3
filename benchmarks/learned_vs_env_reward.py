"""The reward of model transitions: the env's reward function on predicted states, or a learned reward head?

On the TriFinger tasks the model rollouts compute the reward with the env's own function
(``compute_transition_reward``) on the predicted next observation, so its error is the error of the
predicted states pushed through the reward's distance differences. An env without that function gets a
learned reward output instead. This script compares the two on one saved run's replay buffer: it fits two
fresh ensembles on the same real transitions with the same split, bootstrap and first-fit settings as the
run's model (one predicting the state change only, one predicting the reward too), and scores each model's
mean reward prediction on fresh real episodes of the run's policy against the env's true reward (mean
absolute error and correlation per step). The run's own model (trained online) is scored beside them.

Usage::

    python benchmarks/learned_vs_env_reward.py /work/runs/pushing-ood/causaldyna/seed_0/checkpoint/step_100000 \\
        --env PushingMass-v0 --episodes 5 --out results/experiments/pushing-ood-pilot/learned_vs_env_reward_causaldyna_100k
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from block_trajectories import diagnostic_arguments, load_any, parse_diagnostic_arguments
from model_error_by_entry import predicted_next

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna import MBPO
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.common.real_buffer import real_transitions as buffer_transitions
from sb3_causaldyna.experiments.analysis import real_transitions
from sb3_causaldyna.experiments.records import machine_description, source_commit


def fresh_model(run: MBPO, learn_reward: bool) -> DynamicsModel:
    """An untrained ensemble of the run's architecture, with or without a reward output."""
    return DynamicsModel(
        run.observation_space.shape[0],
        run.action_space.shape[0],
        run.constant_mask,
        learn_reward=learn_reward,
        n_members=run.ensemble_size,
        n_elites=run.n_elites,
        net_arch=run.model_net_arch,
        activation_fn=run.model_activation_fn,
        clock_steps={i: step for i, (step, _) in run.clocks.items()},
    )


def score(true: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Mean absolute error and correlation of per-step rewards."""
    return {
        "mean_abs_true": float(np.abs(true).mean()),
        "mean_abs_error": float(np.abs(pred - true).mean()),
        "correlation": float(np.corrcoef(true, pred)[0, 1]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = diagnostic_arguments(
        __doc__, "checkpoint", "a runner checkpoint folder (model.zip and replay_buffer.pkl)", episodes=5
    )
    args = parse_diagnostic_arguments(parser, argv)  # --seed also seeds the two fits
    folder = Path(args.checkpoint)
    run = load_any(str(folder / "model.zip"))
    if not isinstance(run, MBPO):
        raise SystemExit(f"{folder}: a {type(run).__name__} model has no world model")
    run.load_replay_buffer(str(folder / "replay_buffer.pkl"))
    data = [th.as_tensor(a, dtype=th.float32) for a in buffer_transitions(run.replay_buffer)]
    fits, models = {}, {}
    for name, learn_reward in (("env reward on predicted states", False), ("learned reward head", True)):
        model = fresh_model(run, learn_reward)
        optimizer = th.optim.Adam(model.parameters(), lr=run.model_learning_rate, weight_decay=run.model_weight_decay, fused=True)
        start = time.perf_counter()
        fit = model.fit(*data, optimizer, np.random.default_rng(args.seed), **run.model_fit_kwargs(first=True))
        fits[name] = {"epochs": int(fit.epochs), "holdout_mse": float(fit.holdout_mse), "seconds": time.perf_counter() - start}
        models[name] = model
    models["the run's own model (online), env reward"] = run.dynamics_model.cpu()
    env = gym.make(args.env)
    task = env.unwrapped
    results = {}
    for mode, deterministic in (("deterministic", True), ("sampled", False)):
        obs, actions, next_obs = real_transitions(run, env, args.episodes, args.seed, deterministic=deterministic)
        true = task.compute_transition_reward(obs, actions, next_obs)
        results[mode] = {"steps": int(len(obs))}
        for name, model in models.items():
            pred_next, _, reward = predicted_next(model, obs, actions)
            pred = reward if reward is not None else task.compute_transition_reward(obs, actions, pred_next)
            results[mode][name] = score(true, pred)
    env.close()
    command = "python benchmarks/learned_vs_env_reward.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    record = {
        "command": command,
        "commit": source_commit(),
        "machine": machine_description(),
        "num_timesteps": int(run.num_timesteps),
        "real_transitions": int(data[0].shape[0]),
        "fits": fits,
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [
        f"# Model rewards: env function on predicted states vs a learned reward head ({args.env}, {run.num_timesteps:,} steps)",
        "",
        f"`{command}`; commit {record['commit']}. Both fresh ensembles fit on the run's {record['real_transitions']:,} real "
        "transitions with its first-fit settings and the same seed: "
        + "; ".join(
            f"{k}: {v['epochs']} epochs, holdout MSE {v['holdout_mse']:.3f}, {v['seconds']:.0f} s" for k, v in fits.items()
        )
        + ".",
        "",
        "Per-step reward of the elites' mean prediction against the env's true reward, on fresh real episodes of the run's policy:",
        "",
        "| policy | model | mean abs true reward | mean abs error | correlation |",
        "|---|---|---:|---:|---:|",
    ]
    for mode, rows in results.items():
        for name, v in rows.items():
            if name != "steps":
                lines.append(
                    f"| {mode} ({rows['steps']} steps) | {name} | {v['mean_abs_true']:.4f} | {v['mean_abs_error']:.4f} | {v['correlation']:.2f} |"
                )
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
