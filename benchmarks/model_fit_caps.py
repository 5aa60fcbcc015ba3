"""What the warm-refit caps cost: capped vs uncapped model fits along one PushingMass-v0 run (issue 12, item 3).

CausalDyna trains at the paper's settings (``CausalDyna("PushingMass-v0")``: refit every 250 steps,
warm refits capped at ``model_max_epochs`` x ``model_epoch_size`` with ``model_patience``). At the
first fit and at every ``--every``-th warm refit, the same fit is also run on copies of the model,
its optimiser and its random generator (so the same holdout split and bootstrap) with other
settings: the warm caps at the first fit (what the code did before issue 12); at warm refits the
first-fit settings (to convergence: 1% rule, ``model_first_fit_patience``,
``model_first_fit_max_epochs``), and both settings with MBPO's rule (``model_prefit_baseline=False``:
the first epoch always counts as an improvement, so every member trains on the new data). The run
itself always goes on with its own fit, so the comparison does not change it.

For each compared fit it records the holdout MSE (normalised target units, elites' mean, the same
holdout samples for every fit of a refit), epochs and seconds, and the model's MSE on the next
``model_train_freq`` real transitions (data no fit has seen). Writes
``results/benchmarks/<label>.json`` and ``.md`` with the command, commit, seed, wall time and machine::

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
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.common.dynamics.trainer import FitResult
from sb3_causaldyna.common.real_buffer import real_transitions
from sb3_causaldyna.experiments.records import machine_description, read_json, software_versions, source_commit, write_json


def elite_mse(model: DynamicsModel, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> float:
    """MSE of the elites' mean prediction in the model's normalised target units."""
    ens = model.ensemble
    x = ens.normalize_inputs(th.cat([obs, actions], 1))
    y = (model.targets(obs, next_obs, rewards) - ens.target_mean) / ens.target_std
    return float(ens.mse(x, y)[ens.elites].mean())


def summary(fit: FitResult) -> dict[str, Any]:
    return {"holdout_mse": fit.holdout_mse, "epochs": fit.epochs, "seconds": round(fit.seconds, 2)}


#: The fits compared at a warm refit: name -> (first-fit settings?, pre-fit baseline?). "capped" is
#: the run's own fit (the defaults).
WARM_VARIANTS = {
    "capped": (False, True),
    "uncapped": (True, True),
    "capped, MBPO rule": (False, False),
    "uncapped, MBPO rule": (True, False),
}


class CapComparison(CausalDyna):
    """CausalDyna that also fits copies of its model with other settings at chosen refits."""

    def __init__(self, *args: Any, every: int = 4, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.every = every
        self.records: list[dict[str, Any]] = []
        self._pending: tuple[dict[str, Any], dict[str, DynamicsModel], int] | None = None

    def _fresh_error(self) -> None:
        """Every model of the last comparison on the real transitions collected since."""
        record, models, start = self._pending
        data = [th.as_tensor(a, dtype=th.float32, device=self.device) for a in real_transitions(self.replay_buffer)]
        fresh = [t[start:] for t in data]
        if fresh[0].shape[0]:
            for name, model in models.items():
                record["fits"][name]["fresh_mse"] = elite_mse(model, *fresh)
            record["fresh_n"] = int(fresh[0].shape[0])
        self._pending = None

    def _fit_copy(
        self, data: list[th.Tensor], first_fit_settings: bool, prefit_baseline: bool
    ) -> tuple[FitResult, DynamicsModel]:
        """The same fit (same data, split and bootstrap: the generator's state is copied) on a copy."""
        model = copy.deepcopy(self.dynamics_model)
        optimizer = th.optim.Adam(
            model.parameters(), lr=self.model_learning_rate, weight_decay=self.model_weight_decay, fused=True
        )
        optimizer.load_state_dict(copy.deepcopy(self.model_optimizer.state_dict()))
        kwargs = {**self.model_fit_kwargs(first_fit_settings), "prefit_baseline": prefit_baseline}
        return model.fit(*data, optimizer, copy.deepcopy(self._model_rng), **kwargs), model

    def fit_model(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> FitResult:
        if self._pending is not None:
            self._fresh_error()
        first = self._first_fit_pending
        compare = first or (self.n_model_fits % self.every == 0)
        data = [obs, actions, next_obs, rewards]
        copies: dict[str, tuple[FitResult, DynamicsModel]] = {}
        if first:
            # The run's own fit is the converged one; the copy shows what the warm caps gave before.
            copies["capped"] = self._fit_copy(data, False, True)
        elif compare:
            copies = {name: self._fit_copy(data, *how) for name, how in WARM_VARIANTS.items() if name != "capped"}
        fit = super().fit_model(obs, actions, next_obs, rewards)
        if compare:
            own = "uncapped" if first else "capped"
            copies[own] = (fit, copy.deepcopy(self.dynamics_model))
            names = ["capped", "uncapped"] if first else list(WARM_VARIANTS)
            record = {
                "refit": self.n_model_fits,  # 0-based: the first fit is 0
                "timesteps": self.num_timesteps,
                "n_data": int(obs.shape[0]),
                "first_fit": first,
                "fits": {name: summary(copies[name][0]) for name in names},
            }
            self.records.append(record)
            self._pending = (record, {name: copies[name][1] for name in names}, int(obs.shape[0]))
            print(record, flush=True)
        return fit


def render(result: dict[str, Any]) -> str:
    lines = [
        f"# Model fits along a {result['env']} run: warm-refit caps vs to convergence",
        "",
        f"`{result['command']}`; commit {result.get('commit')}"
        + (f" ({result['commit_note']})" if result.get("commit_note") else "")
        + f"; seed {result['seed']}; {result['steps']} env steps; {result['gradient_steps']} SAC updates per "
        f"env step, {result['n_rollouts']} rollouts per refit; wall time {result['wall_s']} s; "
        f"{result['machine']['cpu_model']}, {result['machine']['cpu_count']} cores; torch {result['versions']['torch']}.",
        "",
        f"Capped: {result['settings']['capped']} (the defaults). Uncapped: {result['settings']['uncapped']}. Both stop "
        "against the model's holdout error before the fit (a member that never improves by 1% keeps its previous "
        'weights, `model_prefit_baseline=True`, the default); "MBPO rule": the first epoch always counts as an '
        "improvement (`model_prefit_baseline=False`, MBPO's official code), so every member keeps at least one epoch "
        "of training. MSE in normalised target units (elites' mean); holdout: the fit's own holdout samples (the same "
        "for every fit of a refit); fresh: the next real transitions, seen by no fit. Every fit of a refit starts "
        "from the same model, data, split and bootstrap; the run goes on with the capped one.",
        "",
    ]
    names = list(WARM_VARIANTS)
    header = "| refit | env steps | data | " + " | ".join(f"{n}: holdout / fresh / epochs / s" for n in names) + " |"
    lines += [header, "|---:|---:|---:|" + "---:|" * len(names)]
    for r in result["records"]:
        cells = []
        for name in names:
            f = r["fits"].get(name)
            cells.append(
                ""
                if f is None
                else f"{f['holdout_mse']:.4f} / {f.get('fresh_mse', float('nan')):.4f} / {f['epochs']} / {f['seconds']}"
            )
        lines.append(
            f"| {r['refit'] + 1}{' (first)' if r['first_fit'] else ''} | {r['timesteps']} | {r['n_data']} | "
            + " | ".join(cells)
            + " |"
        )
    warm = [r for r in result["records"] if not r["first_fit"]]
    if warm:
        lines += ["", f"Mean over the {len(warm)} compared warm refits (ratio to capped; seconds per fit):", ""]
        lines += ["| fit | holdout MSE / capped | fresh MSE / capped | epochs | seconds |", "|---|---:|---:|---:|---:|"]
        for name in names:
            hold = np.mean([r["fits"][name]["holdout_mse"] / r["fits"]["capped"]["holdout_mse"] for r in warm])
            fresh = [
                r["fits"][name]["fresh_mse"] / r["fits"]["capped"]["fresh_mse"]
                for r in warm
                if "fresh_mse" in r["fits"]["capped"]
            ]
            epochs = np.mean([r["fits"][name]["epochs"] for r in warm])
            seconds = np.mean([r["fits"][name]["seconds"] for r in warm])
            lines.append(
                f"| {name} | {hold:.3f} | {np.mean(fresh) if fresh else float('nan'):.3f} | {epochs:.1f} | {seconds:.2f} |"
            )
    first = [r for r in result["records"] if r["first_fit"]]
    for r in first:
        c, u = r["fits"]["capped"], r["fits"]["uncapped"]
        lines += [
            "",
            f"First fit ({r['n_data']} random-action transitions): capped {c['holdout_mse']:.3f} holdout / "
            f"{c.get('fresh_mse', float('nan')):.3f} fresh MSE in {c['epochs']} epochs ({c['seconds']} s); to convergence "
            f"{u['holdout_mse']:.3f} / {u.get('fresh_mse', float('nan')):.3f} in {u['epochs']} epochs ({u['seconds']} s).",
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
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--render", default=None, metavar="JSON", help="only rewrite the .md beside a result file")
    args = parser.parse_args()
    if args.render:
        path = Path(args.render)
        path.with_suffix(".md").write_text(render(read_json(path)))
        return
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
        "commit": source_commit(),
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
