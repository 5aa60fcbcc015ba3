"""What the warm-refit caps cost: capped vs uncapped model fits along one PushingMass-v0 run (issue 12, item 3).

CausalDyna trains at the paper's settings (``CausalDyna("PushingMass-v0")``: refit every 250 steps,
warm refits capped at ``model_max_epochs`` x ``model_epoch_size`` with ``model_patience``). At the
first fit and at every ``--every``-th warm refit, the same fit is also run on a copy of the model,
its optimiser and its random generator (so the same holdout split and bootstrap) with the other
settings: the warm caps at the first fit (what the code did before issue 12), the first-fit
settings (to convergence: 1% rule, ``model_first_fit_patience``, ``model_first_fit_max_epochs``) at
warm refits. The run itself always goes on with its own fit, so the comparison does not change it.

For each compared fit it records both fits' holdout MSE (normalised target units, elites' mean,
the same holdout samples), epochs and seconds, and both models' MSE on the next
``model_train_freq`` real transitions (data neither fit has seen). Writes
``results/<label>.json`` and ``.md`` with the command, seed, wall time and machine::

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/model_fit_caps.py --steps 20000 --every 4 --seed 0 --gradient-steps 1

``--gradient-steps 1`` (the paper: 5) keeps a 20k-step run within about an hour on one shared core;
the model's settings and the data's size are the paper's, only the policy improves more slowly.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import configure

from sb3_causaldyna import CausalDyna
from sb3_causaldyna.buffers import real_transitions
from sb3_causaldyna.dynamics.model import DynamicsModel
from sb3_causaldyna.dynamics.trainer import FitResult
from sb3_causaldyna.experiments.records import machine_description, software_versions, write_json


def elite_mse(model: DynamicsModel, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> float:
    """MSE of the elites' mean prediction in the model's normalised target units."""
    ens = model.ensemble
    x = ens.normalize_inputs(th.cat([obs, actions], 1))
    y = (model.targets(obs, next_obs, rewards) - ens.target_mean) / ens.target_std
    return float(ens.mse(x, y)[ens.elites].mean())


def summary(fit: FitResult) -> dict[str, Any]:
    return {"holdout_mse": fit.holdout_mse, "epochs": fit.epochs, "seconds": round(fit.seconds, 2)}


class CapComparison(CausalDyna):
    """CausalDyna that also fits a copy of its model with the other settings at chosen refits."""

    def __init__(self, *args: Any, every: int = 4, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.every = every
        self.records: list[dict[str, Any]] = []
        self._pending: tuple[dict[str, Any], DynamicsModel, DynamicsModel, int] | None = None

    def _fresh_error(self) -> None:
        """Both models of the last comparison on the real transitions collected since."""
        record, capped, other, start = self._pending
        data = [th.as_tensor(a, dtype=th.float32, device=self.device) for a in real_transitions(self.replay_buffer)]
        fresh = [t[start:] for t in data]
        if fresh[0].shape[0]:
            record["capped"]["fresh_mse"] = elite_mse(capped, *fresh)
            record["uncapped"]["fresh_mse"] = elite_mse(other, *fresh)
            record["fresh_n"] = int(fresh[0].shape[0])
        self._pending = None

    def fit_model(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> FitResult:
        if self._pending is not None:
            self._fresh_error()
        first = self._first_fit_pending
        compare = first or (self.n_model_fits % self.every == 0)
        if compare:
            # The other settings on copies: same data, same split and bootstrap (same generator state).
            model = copy.deepcopy(self.dynamics_model)
            optimizer = th.optim.Adam(
                model.parameters(), lr=self.model_learning_rate, weight_decay=self.model_weight_decay, fused=True
            )
            optimizer.load_state_dict(copy.deepcopy(self.model_optimizer.state_dict()))
            other = model.fit(
                obs, actions, next_obs, rewards, optimizer, copy.deepcopy(self._model_rng), **self.model_fit_kwargs(not first)
            )
        fit = super().fit_model(obs, actions, next_obs, rewards)
        if compare:
            # At the first fit the run's own fit is the uncapped one and the copy the capped one.
            capped, uncapped = (other, fit) if first else (fit, other)
            record = {
                "refit": self.n_model_fits + 1,
                "timesteps": self.num_timesteps,
                "n_data": int(obs.shape[0]),
                "first_fit": first,
                "capped": summary(capped),
                "uncapped": summary(uncapped),
            }
            self.records.append(record)
            capped_model, uncapped_model = (model, self.dynamics_model) if first else (self.dynamics_model, model)
            self._pending = (record, copy.deepcopy(capped_model), copy.deepcopy(uncapped_model), int(obs.shape[0]))
            print(record, flush=True)
        return fit


def render(result: dict[str, Any]) -> str:
    lines = [
        f"# Model fits along a {result['env']} run: warm-refit caps vs to convergence",
        "",
        f"`{result['command']}`; seed {result['seed']}; {result['steps']} env steps; {result['gradient_steps']} SAC updates per "
        f"env step, {result['n_rollouts']} rollouts per refit; wall time {result['wall_s']} s; "
        f"{result['machine']['cpu_model']}, {result['machine']['cpu_count']} cores; torch {result['versions']['torch']}.",
        "",
        f"Capped: {result['settings']['capped']}. Uncapped: {result['settings']['uncapped']}. MSE in normalised target "
        "units (elites' mean); holdout: the fit's own holdout samples (both fits the same); fresh: the next "
        "real transitions, seen by neither fit.",
        "",
        "| refit | env steps | data | capped holdout | uncapped holdout | capped fresh | uncapped fresh | capped epochs / s | uncapped epochs / s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["records"]:
        c, u = r["capped"], r["uncapped"]
        lines.append(
            f"| {r['refit']}{' (first)' if r['first_fit'] else ''} | {r['timesteps']} | {r['n_data']} | {c['holdout_mse']:.4f} | "
            f"{u['holdout_mse']:.4f} | {c.get('fresh_mse', float('nan')):.4f} | {u.get('fresh_mse', float('nan')):.4f} | "
            f"{c['epochs']} / {c['seconds']} | {u['epochs']} / {u['seconds']} |"
        )
    warm = [r for r in result["records"] if not r["first_fit"]]
    if warm:
        ratio = np.mean([r["capped"]["holdout_mse"] / r["uncapped"]["holdout_mse"] for r in warm])
        fresh = [r["capped"]["fresh_mse"] / r["uncapped"]["fresh_mse"] for r in warm if "fresh_mse" in r["capped"]]
        extra = np.mean([r["uncapped"]["seconds"] - r["capped"]["seconds"] for r in warm])
        lines += [
            "",
            f"Warm refits compared: {len(warm)}. Mean ratio capped / uncapped: holdout MSE {ratio:.3f}, "
            f"fresh MSE {np.mean(fresh) if fresh else float('nan'):.3f}; the uncapped fit takes {extra:.1f} s more per refit on average.",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="PushingMass-v0")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--every", type=int, default=4, help="compare at every k-th warm refit")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learning-starts", type=int, default=None, help="default: the algorithm's (5000)")
    parser.add_argument(
        "--gradient-steps",
        type=int,
        default=None,
        help="SAC updates per env step (default: the paper's 5); the model settings do not change",
    )
    parser.add_argument("--label", default="model_fit_caps")
    parser.add_argument("--out", default="results")
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.perf_counter()
    extra = {} if args.learning_starts is None else {"learning_starts": args.learning_starts}
    if args.gradient_steps is not None:
        extra["gradient_steps"] = args.gradient_steps
    model = CapComparison(args.env, seed=args.seed, every=args.every, **extra)
    model.set_logger(configure(None, []))
    model.learn(args.steps)
    if model._pending is not None:
        model._fresh_error()
    keys = ("model_max_epochs", "model_epoch_size", "model_patience", "model_first_fit_max_epochs", "model_first_fit_patience")
    settings = {k: getattr(model, k) for k in keys}
    result = {
        "command": " ".join(["python", *sys.argv]),
        "seed": args.seed,
        "env": args.env,
        "steps": args.steps,
        "every": args.every,
        "gradient_steps": model.gradient_steps,
        "n_rollouts": model.n_rollouts,
        "wall_s": round(time.perf_counter() - start, 1),
        "settings": {
            "capped": f"{settings['model_max_epochs']} epochs x {settings['model_epoch_size']} samples, patience {settings['model_patience']}",
            "uncapped": f"1% rule, patience {settings['model_first_fit_patience']}, at most {settings['model_first_fit_max_epochs']} epochs",
            **settings,
        },
        "timings_s": model.timings,
        "versions": software_versions(),
        "machine": machine_description(),
        "records": model.records,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / f"{args.label}.json", result)
    text = render(result)
    (out / f"{args.label}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
