"""Train CausalDyna on PuckMass-v0 with the Python API, then sweep its fractional success over the mass.

PuckMass-v0 trains on masses U[0.5, 1.5]; CausalDyna imagines rollouts at the env's unseen masses
U[1.5, 4.0] (its ``test_distributions``, CausalDyna's default ``M``). The learning curve (FractionalSuccessCallback) and the
final sweep report the fractional success rate (FSR) on the seen and the unseen masses, as the
paper's Fig. 3 and 4 do::

    python examples/python_api.py                     # 15k env steps: a few minutes on one core
    python examples/python_api.py --timesteps 800     # a smoke run: seconds
    python examples/python_api.py --out runs/puck     # also saves the model, the curve and the plot

The budget can also come from the environment: ``CAUSALDYNA_EXAMPLE_TIMESTEPS=800``.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence

import gymnasium as gym
import torch as th

from sb3_causaldyna import CausalDyna
from sb3_causaldyna.evaluation import FractionalSuccessCallback, auc_ratio, summarize_sweep, sweep_fractional_success

ENV_ID = "PuckMass-v0"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--timesteps",
        type=int,
        default=int(os.environ.get("CAUSALDYNA_EXAMPLE_TIMESTEPS", 15_000)),
        help="env steps to train (default: $CAUSALDYNA_EXAMPLE_TIMESTEPS or 15000)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=5, help="episodes per mass in the sweep and per curve point")
    parser.add_argument("--out", default=None, help="folder for the model, learning curve and sweep plot (default: none)")
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        parser.error(f"--timesteps={args.timesteps}: must be >= 1")
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes}: must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    th.set_num_threads(1)  # one core per process is the fastest setting for these small networks

    # The package's settings for PuckMass-v0 (sb3_causaldyna/hyperparams/causaldyna.yml), spelled out.
    # learning_starts shrinks with a tiny budget so that a smoke run still fits a model and trains.
    model = CausalDyna(
        "MlpPolicy",
        ENV_ID,
        learning_rate=1e-3,
        buffer_size=50_000,
        learning_starts=min(500, args.timesteps // 2),
        batch_size=256,
        gamma=0.98,
        tau=0.01,
        gradient_steps=2,
        policy_kwargs=dict(net_arch=[64, 64]),
        counterfactual_ratio=0.2,  # the paper's alpha: a fifth of the model rollouts at unseen masses
        rollout_length=5,  # K
        real_ratio=0.2,
        model_train_freq=250,
        model_kwargs=dict(ensemble_size=5, n_elites=3, net_arch=(64, 64, 64)),
        seed=args.seed,
        verbose=0,
    )

    # Learning curve on the training and the test distribution, five points plus the untrained policy.
    curve_csv = None
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        curve_csv = os.path.join(args.out, "learning_curve.csv")
    callback = FractionalSuccessCallback(
        ENV_ID, eval_freq=max(1, args.timesteps // 5), n_episodes=args.episodes, seed=10_000, csv_path=curve_csv
    )
    model.learn(args.timesteps, callback=callback)

    steps = [row["timesteps"] for row in callback.curve]
    summary = {
        "auc_ratio_train": auc_ratio(steps, [row["fsr_train"] for row in callback.curve], n_steps=args.timesteps),
        "auc_ratio_test": auc_ratio(steps, [row["fsr_test"] for row in callback.curve], n_steps=args.timesteps),
    }

    # Final sweep: every mass of env.unwrapped.evaluation_values, the same start states for each.
    eval_env = gym.make(ENV_ID)
    sweep = sweep_fractional_success(model, eval_env, n_episodes=args.episodes, seed=20_000)
    print(sweep.groupby("value")["fsr"].mean().rename("mean FSR").to_string())
    summary.update({f"fsr_{group}": fsr for group, fsr in summarize_sweep(sweep, eval_env, "ood").items()})
    print(", ".join(f"{key} {value:.3f}" for key, value in summary.items()))

    if args.out:
        from sb3_causaldyna.evaluation.plots import plot_fsr_sweep  # loads matplotlib: only when asked

        model.save(os.path.join(args.out, "causaldyna_puckmass"))
        low, high = eval_env.unwrapped.property_distributions["mass"].support
        plot_fsr_sweep(
            sweep.assign(method="CausalDyna", seed=args.seed), os.path.join(args.out, "sweep.png"), seen_range=(low, high)
        )
        print(f"model, learning curve and sweep plot in {args.out}")
    return summary


if __name__ == "__main__":
    main()
