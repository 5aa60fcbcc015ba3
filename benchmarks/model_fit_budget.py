"""How much training does the TriFinger world model need? One member trained from scratch on a run's own
real data, per field error after 200 ... 6000 minibatch updates, against the run's warm-started ensemble.

The world-model issue (33) found the TriFinger model's one-step joint error at ~0.6 of the change variance
for every option of ``benchmarks/world_model.py``. This asks whether that is the data (unpredictable joint
changes) or the training: on the replay buffer of a runner checkpoint (the policy's real transitions), it
fits

- a least-squares linear map of ``[obs; action]`` to each change (the floor any model should beat),
- one member of the package's ensemble (``DynamicsModel``: same inputs, targets, normalisation and Gaussian
  NLL loss, Adam with the package's learning rate and weight decay), for a fixed number of updates,
- the same member at learning rate 1e-3, and one trained on the mean squared error only (no variance head),

and scores them, with the run's own ensemble (warm-started at every refit as the run trained it), on a
random 20% of the buffer held out from the fits (the run's ensemble has trained on those transitions: it is
scored in its favour). Errors are ``1 - R^2`` per field: the mean squared error of the predicted change over
the variance of the true change (0: exact; 1: no better than the mean change).

Usage (a checkpoint of ``causaldyna-experiment``, e.g. of ``experiments/pushing-unbalanced-150k-model``)::

    OMP_NUM_THREADS=1 python benchmarks/model_fit_budget.py \\
        --buffer <cell>/checkpoint/step_<n>/replay_buffer.pkl --model <cell>/checkpoint/step_<n>/model.zip \\
        --out results/benchmarks/model_fit_budget
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

#: Fields scored: those of the TriFinger layout that change within an episode (not the clock).
FIELDS: tuple[str, ...] = ()


def changing_fields(layout: Any) -> tuple[str, ...]:
    """The layout's fields with no constant entry, the clocks left out."""
    clocks = {name for name, _ in layout.clocks}
    return tuple(n for n, sl in layout.slices.items() if n not in clocks and not layout.constant_mask[sl].any())


def field_errors(pred_next: np.ndarray, obs: np.ndarray, next_obs: np.ndarray, slices: dict[str, slice]) -> dict[str, float]:
    """``1 - R^2`` of the predicted change per field (mean over the field's entries)."""
    out = {}
    for name in FIELDS:
        sl = slices[name]
        true = next_obs[:, sl] - obs[:, sl]
        err = ((pred_next[:, sl] - next_obs[:, sl]) ** 2).mean(0) / np.maximum(true.var(0), 1e-12)
        out[name] = float(err.mean())
    return out


def linear_next(obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray, train: np.ndarray, test: np.ndarray) -> np.ndarray:
    """Least-squares affine prediction of every entry's change from ``[obs; action]``, on the test rows."""
    x = np.c_[obs, act, np.ones(len(obs))].astype(np.float64)
    w, *_ = np.linalg.lstsq(x[train], (next_obs - obs)[train].astype(np.float64), rcond=None)
    return obs[test] + x[test] @ w


def _fresh_member(data: dict[str, th.Tensor], roles: Any, seed: int) -> Any:
    """A one-member 3 x 200 ``DynamicsModel`` for the env's roles, its weights drawn from ``seed``."""
    from sb3_causaldyna.common.dynamics.model import DynamicsModel

    th.manual_seed(seed)
    return DynamicsModel(
        data["obs"].shape[1],
        data["act"].shape[1],
        roles.constant_mask,
        learn_reward=False,
        n_members=1,
        n_elites=1,
        net_arch=(200, 200, 200),
        clock_steps={i: step for i, (step, _) in roles.clocks.items()},
    )


def train_member(data: dict[str, th.Tensor], roles: Any, steps: list[int], lr: float, loss: str, seed: int) -> tuple[dict, float]:
    """One fresh 3 x 200 member trained for ``max(steps)`` updates; its test predictions at each of ``steps``.

    :param roles: the env's resolved observation roles (constant entries, clocks).
    """
    model = _fresh_member(data, roles, seed)
    ens = model.ensemble
    x = model.model_inputs(data["obs"], data["act"])
    y = model.targets(data["obs"], data["next_obs"], th.zeros(len(x)))
    train, test = data["train"], data["test"]
    ens.set_normalizers(x[train], y[train])
    xn, yn = ens.normalize_inputs(x), (y - ens.target_mean) / ens.target_std
    optimizer = th.optim.Adam(ens.parameters(), lr=lr, weight_decay=1e-5)
    rng = np.random.default_rng(seed)
    predictions, start = {}, time.perf_counter()
    for step in range(1, max(steps) + 1):
        rows = train[th.as_tensor(rng.integers(0, len(train), 256))]
        xb, yb = xn[rows].unsqueeze(0), yn[rows].unsqueeze(0)
        if loss == "nll":
            value = ens.nll_loss(xb, yb)
        else:
            mean, _ = ens(xb)
            value = ((mean - yb) ** 2).mean()
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()
        if step in steps:
            predictions[step] = _member_next(model, data["obs"][test], data["act"][test])
    return predictions, (time.perf_counter() - start) / max(steps)


def replay_refits(
    data: dict[str, th.Tensor],
    roles: Any,
    slices: dict[str, slice],
    lr: float,
    seed: int,
    every: int = 250,
    start: int = 5000,
    fit: dict | None = None,
) -> tuple[np.ndarray, list[dict[str, float]], float]:
    """One member refit as a run refits its ensemble: on the fit rows seen so far (in the buffer's order),
    first at ``start`` transitions to convergence, then every ``every`` transitions warm-started with the
    package's ``DynamicsModel.fit`` (holdout split, early stopping, best snapshot) and the fit settings
    ``fit`` (default: 200 minibatches per refit, the 150k model cells'); test predictions at the end.

    :return: the test predictions, the joint-position error after every 10th refit, seconds.
    """
    model = _fresh_member(data, roles, seed)
    optimizer = th.optim.Adam(model.ensemble.parameters(), lr=lr, weight_decay=1e-5)
    rng = np.random.default_rng(seed)
    warm = fit or dict(epoch_size=2560, max_epochs=20, patience=20)
    first = dict(epoch_size=warm["epoch_size"], max_epochs=300, patience=5)
    fit_rows, test = data["train"], data["test"]
    n, curve, t0 = len(data["obs"]), [], time.perf_counter()
    for k, upto in enumerate(range(start, n + 1, every)):
        rows = fit_rows[fit_rows < upto]
        model.fit(
            data["obs"][rows],
            data["act"][rows],
            data["next_obs"][rows],
            th.zeros(len(rows)),
            optimizer,
            rng,
            **(first if k == 0 else warm),
        )
        if k % 10 == 0:
            pred = _member_next(model, data["obs"][test], data["act"][test])
            error = field_errors(pred, data["obs"][test].numpy(), data["next_obs"][test].numpy(), slices)["joint_positions"]
            curve.append({"transitions": int(upto), "joint_positions": error})
    return _member_next(model, data["obs"][test], data["act"][test]), curve, time.perf_counter() - t0


def _member_next(model: Any, obs: th.Tensor, act: th.Tensor) -> np.ndarray:
    """A ``DynamicsModel``'s next observations, the elites' mean prediction (clocks stepped exactly)."""
    ens = model.ensemble
    with th.no_grad():
        mean = model.elite_means(obs, act).mean(0) * ens.target_std + ens.target_mean
    nxt = obs.clone()
    nxt[:, model.dynamic_idx] += mean[:, : model.n_dynamic]
    if model.clock_idx.numel():
        nxt[:, model.clock_idx] = model.step_clocks(obs)
    return nxt.numpy()


def run_model_next(model_path: str, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """The run's own ensemble (elite mean) on ``obs, act``."""
    from sb3_causaldyna import MBPO

    return _member_next(MBPO.load(model_path, device="cpu").dynamics_model, th.as_tensor(obs), th.as_tensor(act))


def render(result: dict[str, Any]) -> str:
    rows = result["rows"]
    fields = list(rows[0]["errors"])
    lines = [
        "# How much training does the TriFinger world model need?",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Commit `{result['commit']}`, {result['machine']}, one thread, seed {result['seed']}, wall time "
        f"{result['wall_seconds']:.0f} s. Data: {result['n']} real transitions of `{result['buffer']}` "
        f"(the policy's), 80% to fit, 20% scored. `1 - R^2` of the predicted change per field (0 exact, 1 = the mean change).",
        "",
        "| model | updates | " + " | ".join(fields) + " |",
        "|---|---|" + "---|" * len(fields),
    ]
    for row in rows:
        updates = {0: "(closed form)", -1: "(the run's refits)", -2: "(refits replayed)"}.get(row["updates"], row["updates"])
        lines.append(f"| {row['model']} | {updates} | " + " | ".join(f"{row['errors'][f]:.3f}" for f in fields) + " |")
    for label, curve in result.get("replay_curves", {}).items():
        points = ", ".join(f"{c['transitions']}: {c['joint_positions']:.3f}" for c in curve)
        lines += ["", f"Joint-position error along the replay, {label} (transitions: error): {points}"]
    lines += ["", "Seconds per update of one member (256 samples, one thread): "]
    lines += [
        f"- {k}: {v:.0f} s" if k.endswith("(whole replay, s)") else f"- {k}: {v * 1e3:.1f} ms"
        for k, v in result["seconds_per_update"].items()
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--buffer", required=True, help="a runner checkpoint's replay_buffer.pkl")
    parser.add_argument("--model", default=None, help="the same checkpoint's model.zip (scored too)")
    parser.add_argument("--steps", nargs="*", type=int, default=[200, 1000, 3000, 6000])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--replay", action="store_true", help="also replay the run's refit schedule with one member")
    parser.add_argument("--replay-start", type=int, default=5000, help="transitions at the replay's first fit (learning_starts)")
    parser.add_argument("--replay-every", type=int, default=250, help="transitions between the replay's refits")
    parser.add_argument("--out", type=Path, default=Path("results/benchmarks/model_fit_budget"))
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).parent.parent))
    import sb3_causaldyna_envs  # noqa: F401  (registers PushingMass-v0)
    from sb3_causaldyna.experiments.records import machine_description, source_commit

    start = time.perf_counter()
    with open(args.buffer, "rb") as f:
        buffer = pickle.load(f)
    n = buffer.buffer_size if buffer.full else buffer.size()
    obs, act = buffer.observations[:n, 0].astype(np.float32), buffer.actions[:n, 0].astype(np.float32)
    next_obs = buffer.next_observations[:n, 0].astype(np.float32)
    rng = np.random.default_rng(args.seed)
    perm = rng.permutation(n)
    train, test = np.sort(perm[: int(0.8 * n)]), np.sort(perm[int(0.8 * n) :])
    import gymnasium as gym

    env = gym.make("PushingMass-v0")
    layout = env.unwrapped.observation_layout
    slices = layout.slices
    global FIELDS
    FIELDS = changing_fields(layout)
    rows = [
        {
            "model": "linear least squares",
            "updates": 0,
            "errors": field_errors(linear_next(obs, act, next_obs, train, test), obs[test], next_obs[test], slices),
        }
    ]
    if args.model:
        pred = run_model_next(args.model, obs[test], act[test])
        rows.append(
            {
                "model": "the run's ensemble (elite mean; trained on these rows too)",
                "updates": -1,
                "errors": field_errors(pred, obs[test], next_obs[test], slices),
            }
        )
    from sb3_causaldyna.common.observation_roles import resolve_observation_roles

    roles = resolve_observation_roles(obs.shape[1], layout)
    data = {
        "obs": th.as_tensor(obs),
        "act": th.as_tensor(act),
        "next_obs": th.as_tensor(next_obs),
        "train": th.as_tensor(train),
        "test": th.as_tensor(test),
    }
    seconds = {}
    for label, lr, loss in (
        ()
        if not args.steps
        else (
            ("member, NLL, lr 3e-4 (the package's)", 3e-4, "nll"),
            ("member, NLL, lr 1e-3", 1e-3, "nll"),
            ("member, MSE, lr 1e-3", 1e-3, "mse"),
        )
    ):
        preds, per_update = train_member(data, roles, sorted(args.steps), lr, loss, args.seed)
        seconds[label] = per_update
        for step, pred in preds.items():
            rows.append({"model": label, "updates": step, "errors": field_errors(pred, obs[test], next_obs[test], slices)})
        print(
            label,
            {s: round(field_errors(p, obs[test], next_obs[test], slices)["joint_positions"], 3) for s, p in preds.items()},
            flush=True,
        )
    curves = {}
    if args.replay:
        for lr in (3e-4, 1e-3):
            label = f"member refit as the run (200 minibatches / 250 steps), lr {lr:g}"
            pred, curves[label], secs = replay_refits(data, roles, slices, lr, args.seed, args.replay_every, args.replay_start)
            seconds[label + " (whole replay, s)"] = secs
            rows.append({"model": label, "updates": -2, "errors": field_errors(pred, obs[test], next_obs[test], slices)})
            print(label, curves[label][-3:], flush=True)
    result = {
        "command": shlex.join(["python", *sys.argv]),
        "commit": source_commit(),
        "machine": machine_description(),
        "seed": args.seed,
        "buffer": args.buffer,
        "n": int(n),
        "rows": rows,
        "seconds_per_update": seconds,
        "replay_curves": curves,
        "wall_seconds": time.perf_counter() - start,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    args.out.with_suffix(".md").write_text(render(result))
    print(render(result))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    th.set_num_threads(1)
    raise SystemExit(main())
