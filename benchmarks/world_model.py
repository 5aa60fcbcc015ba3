"""How good is the world model where the policy needs it, and what does each model option buy?

One command, on data it generates itself (no saved runs needed):

- **Data.** ``PuckMass-v0``: random actions and a noisy push-to-goal controller, over the training
  masses U[0.5, 1.5]. ``PushingMass-v0`` (``skip_frame=10``): random actions and a scripted pusher
  (inverse kinematics on the TriFinger's forward kinematics, ``benchmarks/scripted_pusher.py``) with
  action noise, at training masses U[0.015, 0.045] kg. A fresh test set from other seeds.
- **Refits as a run does them.** The buffer grows by ``model_train_freq`` transitions at a time and
  the ensemble is refit after each growth with the option's rule (first fit to convergence, warm
  refits after), so the refit regimes are compared on what a run gives them, not on one fit.
- **Measured, per option.** On the test set: the one-step error of each field (elite-mean prediction,
  as a fraction of the field's true change variance: 1.0 = no better than predicting the mean
  change), the K = 10 open-loop error (the logged actions replayed through the model), each reward
  term's error and correlation on sampled and on mean next states; out of the training range, the
  response to a property value the model never saw against the truth (puck: the velocity change of a
  full push at m = 2, 3, 4; block: its displacement under the same pushes at 0.1 kg); the wall time
  of the refits (one thread).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/world_model.py --envs puck --out results/benchmarks/world_model
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.common.observation_roles import resolve_observation_roles
from sb3_causaldyna.experiments.records import machine_description, source_commit

#: Open-loop horizon (the paper's K).
HORIZON = 10


# ------------------------------------------------------------------------------------------ options
@dataclass(frozen=True)
class ModelOption:
    """One world-model setting: the fit rule and the model's inputs.

    :param name: short name for the tables.
    :param fit: keyword arguments of every warm refit (:func:`~sb3_causaldyna.common.dynamics.trainer.fit_ensemble`).
    :param first_fit: keyword arguments of the first fit (and of each re-initialised fit).
    :param property_features: ``model_property_features`` (``None`` or ``"env"``).
    :param property_structure: ``model_property_structure`` (``"input"`` or ``"linear"``).
    :param derived: ``model_derived_entries="env"`` (the TriFinger fingertips from the joints).
    :param reinit_freq: refits between fresh re-initialisations (``None``: never).
    :param n_elites: members used for predictions (``None``: the task's; MBPO keeps 5 of 7).
    :param learning_rate: the model's Adam learning rate (``None``: the task's, as its YAML entry has it).
    :param note: what the option is, for the table.
    """

    name: str
    fit: dict[str, Any]
    first_fit: dict[str, Any] = field(default_factory=lambda: dict(epoch_size=4000, max_epochs=300, patience=5))
    property_features: str | None = None
    property_structure: str = "input"
    derived: bool = False
    reinit_freq: int | None = None
    n_elites: int | None = None
    learning_rate: float | None = None
    note: str = ""


#: Today's warm refit (MBPO's constructor defaults): 3 epochs of 4000 samples, patience 2.
TODAY = dict(epoch_size=4000, max_epochs=6, patience=2)
#: MBPO's rule: full passes over the training split, stop after 5 epochs without a 1% gain.
MBPO_RULE = dict(epoch_size=None, max_epochs=1000, patience=5)
#: A fixed budget: 20 "epochs" of 2560 samples (10 minibatches), 200 minibatches per refit, no early stop.
FIXED_200 = dict(epoch_size=2560, max_epochs=20, patience=20)


def options() -> list[ModelOption]:
    """The options compared (see the module docstring)."""
    linear = dict(property_features="env", property_structure="linear")
    return [
        ModelOption("today", TODAY, note="warm refit: <= 6 epochs of 4000 samples, patience 2 (the default)"),
        ModelOption("mbpo_rule", MBPO_RULE, note="full epochs, patience 5 (MBPO's official rule)"),
        ModelOption("fixed_200", FIXED_200, note="200 minibatches per refit, best snapshot kept"),
        ModelOption("today_reinit10", TODAY, reinit_freq=10, note="today's, fresh ensemble every 10 refits"),
        ModelOption("today_inv_m", TODAY, property_features="env", note="today's, 1/m input feature"),
        ModelOption("mbpo_rule_inv_m", MBPO_RULE, property_features="env", note="MBPO's rule, 1/m input feature"),
        ModelOption("fixed_200_inv_m", FIXED_200, property_features="env", note="200 minibatches, 1/m input feature"),
        ModelOption("today_linear", TODAY, **linear, note="today's, affine in 1/m"),
        ModelOption("mbpo_rule_linear", MBPO_RULE, **linear, note="MBPO's rule, affine in 1/m"),
        ModelOption("fixed_200_linear", FIXED_200, **linear, note="200 minibatches, affine in 1/m"),
        # Elites (issue 33, 2e): the puck's tasks keep 3 of 5 members, the TriFinger's all 7 (the
        # constructor's default); MBPO keeps 5 of 7.
        ModelOption("today_all_elites", TODAY, n_elites=5, note="today's, all 5 members as elites (puck)"),
        ModelOption(
            "mbpo_rule_linear_all_elites", MBPO_RULE, **linear, n_elites=5, note="MBPO's rule, affine in 1/m, all 5 (puck)"
        ),
        ModelOption("fixed_200_elites5", FIXED_200, n_elites=5, note="200 minibatches, 5 of 7 elites (TriFinger)"),
        # The model learning rate: the 150k PushingMass cells of issue 33 ran the property-linear model at 3e-4 (the
        # paper's [B]) and at 1e-3; the second is the same cost per minibatch.
        ModelOption("today_lr1e-3", TODAY, learning_rate=1e-3, note="today's, model lr 1e-3 (paper: 3e-4)"),
        ModelOption("today_linear_lr1e-3", TODAY, **linear, learning_rate=1e-3, note="today's, affine in 1/m, lr 1e-3"),
        ModelOption("fixed_200_lr1e-3", FIXED_200, learning_rate=1e-3, note="200 minibatches, model lr 1e-3"),
        ModelOption(
            "fixed_200_linear_lr1e-3", FIXED_200, **linear, learning_rate=1e-3, note="200 minibatches, affine in 1/m, lr 1e-3"
        ),
        # The same 200 minibatches with fewer holdout evaluations (each of 5000 samples costs ~40% of a
        # 10-minibatch epoch, benchmarks/profile_model_fit.py): 10 epochs of 20, or a 2000-sample holdout subset.
        ModelOption(
            "fixed_200_linear_lr1e-3_e10",
            dict(epoch_size=5120, max_epochs=10, patience=10),
            **linear,
            learning_rate=1e-3,
            note="200 minibatches as 10 epochs of 20, affine in 1/m, lr 1e-3",
        ),
        ModelOption(
            "fixed_200_linear_lr1e-3_eval2000",
            dict(FIXED_200, holdout_eval_size=2000),
            **linear,
            learning_rate=1e-3,
            note="200 minibatches, affine in 1/m, lr 1e-3, holdout error on 2000 samples",
        ),
        ModelOption(
            "fixed_200_linear_elites5", FIXED_200, **linear, n_elites=5, note="200 minibatches, affine in 1/m, 5 of 7 elites"
        ),
        ModelOption("today_derived", TODAY, derived=True, note="today's, fingertips from the joints (TriFinger)"),
        ModelOption("fixed_200_derived", FIXED_200, derived=True, note="200 minibatches, fingertips from the joints"),
        ModelOption(
            "fixed_200_derived_linear",
            FIXED_200,
            derived=True,
            **linear,
            note="200 minibatches, fingertips from joints, affine in 1/m",
        ),
    ]


#: The options run per task by default (the puck has no derived entries; the TriFinger model is costly).
DEFAULT_OPTIONS = {
    "puck": [
        "today",
        "mbpo_rule",
        "fixed_200",
        "today_reinit10",
        "today_inv_m",
        "mbpo_rule_inv_m",
        "fixed_200_inv_m",
        "today_linear",
        "mbpo_rule_linear",
        "fixed_200_linear",
    ],
    "pushing": ["today", "today_derived", "fixed_200", "fixed_200_derived", "fixed_200_derived_linear"],
}


# ------------------------------------------------------------------------------------------ tasks
@dataclass
class Task:
    """What the benchmark needs of an env: data, reward terms, model size and the out-of-range probe."""

    name: str
    env_id: str
    env_kwargs: dict[str, Any]
    #: ``collect(env, n_steps, seed) -> dict of obs, actions, next_obs, rewards, episode`` arrays.
    collect: Callable[[gym.Env, int, int], dict[str, np.ndarray]]
    #: ``terms(env, obs, actions, next_obs) -> {name: [n]}``, the weighted reward terms (sum = reward).
    terms: Callable[[gym.Env, np.ndarray, np.ndarray, np.ndarray], dict[str, np.ndarray]]
    #: ``probe(env, model) -> dict``: the model's response to out-of-range property values vs the truth.
    probe: Callable[[gym.Env, DynamicsModel], dict[str, Any]]
    n_members: int
    n_elites: int
    net_arch: Sequence[int]
    learning_rate: float
    train_steps: int
    start_steps: int
    refit_every: int = 250


def _rollout(
    env: gym.Env, policy: Callable[[np.ndarray, np.random.Generator], np.ndarray], n: int, seed: int
) -> dict[str, np.ndarray]:
    """``n`` transitions of ``policy`` (episodes run to their end; the last one is cut at ``n``)."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "actions", "next_obs", "rewards", "episode")}
    obs, _ = env.reset(seed=seed)
    episode = 0
    while len(rows["obs"]) < n:
        action = policy(obs, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, next_obs, reward, episode), strict=True):
            rows[key].append(value)
        obs = next_obs
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset()
    return {k: np.asarray(v, dtype=np.int64 if k == "episode" else np.float32) for k, v in rows.items()}


def _puck_policy(env: gym.Env) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
    """Half the episodes random actions, half a noisy proportional-derivative push toward the goal."""
    sl = env.unwrapped.observation_layout.slices
    state = {"scripted": False, "t": None}

    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if state["t"] is None or obs[0] > state["t"]:  # a new episode (time left jumped up)
            state["scripted"] = bool(rng.random() < 0.5)
        state["t"] = obs[0]
        if not state["scripted"]:
            return rng.uniform(-1, 1, 2).astype(np.float32)
        gain = rng.uniform(1.0, 4.0)
        push = gain * (obs[sl["goal_position"]] - obs[sl["puck_position"]]) - 1.5 * obs[sl["puck_velocity"]]
        return np.clip(push + rng.normal(0, 0.3, 2), -1, 1).astype(np.float32)

    return act


def _puck_collect(env: gym.Env, n: int, seed: int) -> dict[str, np.ndarray]:
    return _rollout(env, _puck_policy(env), n, seed)


def _puck_terms(env: gym.Env, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> dict[str, np.ndarray]:
    u = env.unwrapped
    sl = u.observation_layout.slices
    goal = obs[:, sl["goal_position"]]
    before = np.linalg.norm(obs[:, sl["puck_position"]] - goal, axis=-1)
    after = np.linalg.norm(next_obs[:, sl["puck_position"]] - goal, axis=-1)
    return {"goal_approach": u.distance_weight * (before - after), "fractional_success": u._success(next_obs)}


def _puck_probe(env: gym.Env, model: DynamicsModel) -> dict[str, Any]:
    """Velocity change of a full push (+x) from rest at the centre, at masses inside and beyond training."""
    u = env.unwrapped
    sl = u.observation_layout.slices
    out = {}
    for mass in (1.0, 1.5, 2.0, 3.0, 4.0):
        obs = np.zeros((1, u.observation_layout.size), dtype=np.float32)
        obs[0, 0] = 2.0
        obs[0, sl["goal_position"]] = (0.5, 0.0)
        obs[0, sl["mass"]] = mass
        act = np.array([[1.0, 0.0]], dtype=np.float32)
        means = _elite_next(model, obs, act, env)  # [elites, 1, obs_dim]
        dv = means[:, 0, sl["puck_velocity"].start] - obs[0, sl["puck_velocity"].start]
        truth = u.dt * u.max_force / mass
        out[f"m={mass:g}"] = {
            "truth": truth,
            "pred_mean": float(dv.mean()),
            "pred_elite_sd": float(dv.std()),
            "pred_elite_min": float(dv.min()),
            "pred_elite_max": float(dv.max()),
        }
    return out


def _pushing_collect(env: gym.Env, n: int, seed: int) -> dict[str, np.ndarray]:
    """A third of the episodes random actions, the rest the scripted pusher with action noise U[0, 0.1] (it pushes the block onto the goal at noise 0-0.03, in about half the episodes at 0.1)."""
    from scripted_pusher import ScriptedPusher

    state: dict[str, Any] = {"policy": None, "t": None}

    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        time_left = float(env.unwrapped.observation_layout.to_physical(obs)[0])
        if state["t"] is None or time_left > state["t"]:
            state["policy"] = None if rng.random() < 1 / 3 else ScriptedPusher(env, action_noise=rng.uniform(0.0, 0.1), rng=rng)
        state["t"] = time_left
        if state["policy"] is None:
            return rng.uniform(-1, 1, 9).astype(np.float32)
        return state["policy"](obs)

    return _rollout(env, act, n, seed)


def _pushing_terms(env: gym.Env, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> dict[str, np.ndarray]:
    u = env.unwrapped
    success = u.compute_fractional_success(next_obs) if hasattr(u, "compute_fractional_success") else None
    if success is None:
        from sb3_causaldyna_envs.trifinger import rewards

        success = rewards.fractional_success(u.observation_layout.to_physical(next_obs), type(u).observation_layout)
    terms = u._weighted_terms(obs, next_obs, success)
    names = (*u._term_names, "fractional_success")
    return {name: terms[:, i] for i, name in enumerate(names) if np.any(terms[:, i])}


def _pushing_probe(env: gym.Env, model: DynamicsModel) -> dict[str, Any]:
    """The block's displacement over the pusher's steps in contact, at masses in and beyond training:
    the real env's against the model's one-step prediction from the same states and actions."""
    from scripted_pusher import collect

    u = env.unwrapped
    sl = u.observation_layout.slices
    out = {}
    for mass in (0.03, 0.045, 0.1):
        data = collect(masses=(mass,), episodes_per_mass=2, action_noise=0.0, seed=123)
        obs, act, nxt = data["obs"], data["actions"], data["next_obs"]
        pos = sl["object_position"]
        true_d = u.observation_layout.to_physical(nxt)[:, pos] - u.observation_layout.to_physical(obs)[:, pos]
        moving = np.linalg.norm(true_d[:, :2], axis=1) > 1e-3
        pred = _elite_next(model, obs, act, env).mean(0)
        pred_d = u.observation_layout.to_physical(pred)[:, pos] - u.observation_layout.to_physical(obs)[:, pos]
        out[f"m={mass:g}"] = {
            "steps_moving": int(moving.sum()),
            "true_displacement_mm": float(np.linalg.norm(true_d[moving, :2], axis=1).sum() * 1e3),
            "pred_displacement_mm": float(np.linalg.norm(pred_d[moving, :2], axis=1).sum() * 1e3),
            "pred_error_mm_per_step": float(np.linalg.norm((pred_d - true_d)[moving, :2], axis=1).mean() * 1e3)
            if moving.any()
            else math.nan,
        }
    return out


def tasks() -> dict[str, Task]:
    return {
        "puck": Task("puck", "PuckMass-v0", {}, _puck_collect, _puck_terms, _puck_probe, 5, 3, (64, 64, 64), 3e-4, 10_000, 1000),
        "pushing": Task(
            "pushing",
            "PushingMass-v0",
            {"skip_frame": 10},
            _pushing_collect,
            _pushing_terms,
            _pushing_probe,
            7,
            7,
            (200, 200, 200),
            3e-4,
            20_000,
            5000,
            # Refits every 1000 transitions, not 250: a 7 x 3 x 200 ensemble refit 60 times per option
            # would take this benchmark past an hour on one core; the regimes are compared all the same.
            refit_every=1000,
        ),
    }


# ------------------------------------------------------------------------------------------ model
def _build(env: gym.Env, task: Task, option: ModelOption) -> DynamicsModel:
    u = env.unwrapped
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    roles = resolve_observation_roles(
        obs_dim,
        u.observation_layout,
        property_features=option.property_features,
        derived_entries="env" if option.derived else None,
    )
    return DynamicsModel(
        obs_dim,
        act_dim,
        roles.constant_mask,
        learn_reward=False,
        n_members=task.n_members,
        n_elites=task.n_elites if option.n_elites is None else option.n_elites,
        net_arch=task.net_arch,
        clock_steps={i: step for i, (step, _) in roles.clocks.items()},
        input_features=roles.input_features if option.property_structure == "input" else None,
        linear_features=roles.property_features if option.property_structure == "linear" else None,
        derived_indices=roles.derived,
    )


def _derive(model: DynamicsModel, env: gym.Env | None) -> Callable[[th.Tensor], th.Tensor] | None:
    """The env's ``compute_derived_entries`` in torch, for a model with derived entries."""
    if not model.derived_idx.numel():
        return None
    return lambda obs: th.as_tensor(env.unwrapped.compute_derived_entries(obs.numpy()))


@th.no_grad()
def _elite_next(model: DynamicsModel, obs: np.ndarray, actions: np.ndarray, env: gym.Env | None = None) -> np.ndarray:
    """Each elite's mean next observation, ``[elites, n, obs_dim]``."""
    o, a = th.as_tensor(obs), th.as_tensor(actions)
    ens = model.ensemble
    means = model.elite_means(o, a) * ens.target_std + ens.target_mean
    nxt = o.expand(means.shape[0], -1, -1).clone()
    nxt[..., model.dynamic_idx] = o[:, model.dynamic_idx] + means[..., : model.n_dynamic]
    if model.clock_idx.numel():
        nxt[..., model.clock_idx] = model.step_clocks(o)
    if model.derived_idx.numel():
        flat = nxt.reshape(-1, nxt.shape[-1])
        flat[:, model.derived_idx] = _derive(model, env)(flat)[:, model.derived_idx]
        nxt = flat.reshape(nxt.shape)
    return nxt.numpy()


@th.no_grad()
def _sampled_next(model: DynamicsModel, obs: np.ndarray, actions: np.ndarray, seed: int, env: gym.Env) -> np.ndarray:
    """One rollout-style draw per row: a random elite, its Gaussian sample."""
    th.manual_seed(seed)
    perm = th.randperm(obs.shape[0])
    nxt, _, _ = model.predictor(derive=_derive(model, env)).step(th.as_tensor(obs)[perm], th.as_tensor(actions)[perm])
    out = th.empty_like(nxt)
    out[perm] = nxt
    return out.numpy()


def _fit_sequence(
    task: Task, option: ModelOption, model: DynamicsModel, data: dict[str, np.ndarray], seed: int
) -> dict[str, Any]:
    """Refit as a run does: first fit on ``start_steps`` transitions, then a refit after every ``refit_every`` more."""
    rng = np.random.default_rng(seed)
    lr = task.learning_rate if option.learning_rate is None else option.learning_rate
    opt = th.optim.Adam(model.parameters(), lr=lr, weight_decay=1e-5, fused=True)
    tensors = {k: th.as_tensor(data[k]) for k in ("obs", "actions", "next_obs", "rewards")}
    sizes = list(range(task.start_steps, task.train_steps + 1, task.refit_every))
    record, seconds, updates = [], [], []
    for i, n in enumerate(sizes):
        first = i == 0 or (option.reinit_freq is not None and i % option.reinit_freq == 0)
        if first and i > 0:
            model.ensemble.reset_parameters()
            opt.state.clear()
        kwargs = option.first_fit if first else option.fit
        fit = model.fit(*(tensors[k][:n] for k in ("obs", "actions", "next_obs", "rewards")), opt, rng, **kwargs)
        seconds.append(fit.seconds)
        updates.append(fit.updates)
        record.append(
            {
                "n": n,
                "holdout_mse": fit.holdout_mse,
                "epochs": fit.epochs,
                "updates": fit.updates,
                "seconds": fit.seconds,
                "first": first,
            }
        )
    warm = [r for r in record if not r["first"]]
    return {
        "refits": len(record),
        "warm_refit_seconds_mean": float(np.mean([r["seconds"] for r in warm])) if warm else math.nan,
        "warm_refit_updates_mean": float(np.mean([r["updates"] for r in warm])) if warm else math.nan,
        "total_fit_seconds": float(np.sum(seconds)),
        "holdout_mse_last": record[-1]["holdout_mse"],
        "curve": record,
    }


def _field_errors(env: gym.Env, model: DynamicsModel, test: dict[str, np.ndarray]) -> dict[str, float]:
    """One-step error of the elite-mean prediction per field, over the field's true change variance."""
    layout = env.unwrapped.observation_layout
    pred = _elite_next(model, test["obs"], test["actions"], env).mean(0)
    true_d, pred_d = test["next_obs"] - test["obs"], pred - test["obs"]
    dynamic = set(model.dynamic_idx.tolist()) | set(model.derived_idx.tolist())  # derived: FK of the predicted joints
    out = {}
    for name, sl in layout.slices.items():
        idx = [i for i in range(sl.start, sl.stop) if i in dynamic]
        if not idx:
            continue
        var = true_d[:, idx].var(0).sum()
        out[name] = float(((pred_d[:, idx] - true_d[:, idx]) ** 2).mean(0).sum() / max(var, 1e-12))
    return out


def _open_loop(env: gym.Env, model: DynamicsModel, test: dict[str, np.ndarray], horizon: int) -> dict[str, float]:
    """Replay the logged actions of ``horizon`` test steps through the model (elite-mean each step) from
    real states; the error at the last step per field, over the field's variance of ``horizon``-step change."""
    layout = env.unwrapped.observation_layout
    ep = test["episode"]
    starts = [i for i in range(0, len(ep) - horizon, horizon) if ep[i] == ep[i + horizon - 1]]
    state = test["obs"][starts]
    for k in range(horizon):
        state = _elite_next(model, state, test["actions"][[s + k for s in starts]], env).mean(0)
    truth = test["next_obs"][[s + horizon - 1 for s in starts]]
    change = truth - test["obs"][starts]
    dynamic = set(model.dynamic_idx.tolist()) | set(model.derived_idx.tolist())  # derived: FK of the predicted joints
    out = {}
    for name, sl in layout.slices.items():
        idx = [i for i in range(sl.start, sl.stop) if i in dynamic]
        if idx:
            out[name] = float(((state[:, idx] - truth[:, idx]) ** 2).mean(0).sum() / max(change[:, idx].var(0).sum(), 1e-12))
    return out


def _reward_errors(env: gym.Env, task: Task, model: DynamicsModel, test: dict[str, np.ndarray], seed: int) -> dict[str, Any]:
    """Each reward term on the model's next states (sampled as rollouts do, and the elite mean) against the truth."""
    obs, act = test["obs"], test["actions"]
    true_terms = task.terms(env, obs, act, test["next_obs"])
    out = {}
    for kind, nxt in (("sample", _sampled_next(model, obs, act, seed, env)), ("mean", _elite_next(model, obs, act, env).mean(0))):
        terms = task.terms(env, obs, act, nxt)
        for name, truth in true_terms.items():
            pred = terms[name]
            corr = float(np.corrcoef(truth, pred)[0, 1]) if truth.std() > 0 and pred.std() > 0 else math.nan
            out[f"{name}/{kind}"] = {
                "true_mean_abs": float(np.abs(truth).mean()),
                "mean_abs_error": float(np.abs(pred - truth).mean()),
                "corr": corr,
            }
    return out


# ------------------------------------------------------------------------------------------ main
def run_task(task: Task, opts: Sequence[ModelOption], seed: int) -> dict[str, Any]:
    env = gym.make(task.env_id, **task.env_kwargs)
    t0 = time.perf_counter()
    data = task.collect(env, task.train_steps, seed)
    test = task.collect(env, max(task.train_steps // 5, 2000), seed + 1000)
    collect_s = time.perf_counter() - t0
    results = {}
    for option in opts:
        th.manual_seed(seed)
        model = _build(env, task, option)
        fits = _fit_sequence(task, option, model, data, seed)
        results[option.name] = {
            "note": option.note,
            "fits": fits,
            "one_step": _field_errors(env, model, test),
            "open_loop": _open_loop(env, model, test, HORIZON),
            "reward_terms": _reward_errors(env, task, model, test, seed),
            "out_of_range": task.probe(env, model),
        }
        print(
            f"[{task.name}] {option.name}: holdout {fits['holdout_mse_last']:.4f}, warm refit {fits['warm_refit_seconds_mean']:.3f} s",
            flush=True,
        )
    return {
        "env_id": task.env_id,
        "env_kwargs": task.env_kwargs,
        "train_steps": task.train_steps,
        "refit_every": task.refit_every,
        "test_steps": len(test["obs"]),
        "collect_seconds": collect_s,
        "n_members": task.n_members,
        "n_elites": task.n_elites,
        "net_arch": list(task.net_arch),
        "options": results,
    }


def refit_cost(sizes: Sequence[int], opts: Sequence[ModelOption], seed: int) -> dict[str, Any]:
    """Wall time of one warm refit at the paper's model size (7 x 3 x 200, TriFinger's 53 + 9 inputs) on
    synthetic data of ``sizes`` transitions, after a first fit at the same size (one thread)."""
    from sb3_causaldyna_envs.trifinger.tasks import PushingMassEnv

    layout = PushingMassEnv.observation_layout
    rng = np.random.default_rng(seed)
    out = {}
    for n in sizes:
        obs = rng.normal(size=(n, layout.size)).astype(np.float32)
        act = rng.uniform(-1, 1, (n, 9)).astype(np.float32)
        nxt = obs + 0.1 * np.tanh(
            obs @ rng.normal(size=(layout.size, layout.size)).astype(np.float32) * 0.1 + act.sum(1, keepdims=True) * 0.05
        )
        rew = np.zeros(n, dtype=np.float32)
        t = [th.as_tensor(v) for v in (obs, act, nxt, rew)]
        for option in opts:
            th.manual_seed(seed)
            roles = resolve_observation_roles(layout.size, layout, property_features=option.property_features)
            linear = roles.property_features if option.property_structure == "linear" else None
            model = DynamicsModel(
                layout.size, 9, layout.constant_mask, learn_reward=False, n_members=7, n_elites=7, linear_features=linear
            )
            opt = th.optim.Adam(model.parameters(), lr=3e-4, weight_decay=1e-5, fused=True)
            model.fit(*t, opt, rng, **dict(option.first_fit, max_epochs=3))
            # At most 120 s: MBPO's open-ended rule can run for many epochs at 100k transitions.
            fit = model.fit(*t, opt, rng, **option.fit, max_seconds=120.0)
            out[f"{option.name}@{n}"] = {"seconds": fit.seconds, "updates": fit.updates, "epochs": fit.epochs}
            print(f"[refit cost] {option.name} at {n}: {fit.seconds:.2f} s, {fit.updates} updates", flush=True)
    return out


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A markdown table."""
    return ["| " + " | ".join(header) + " |", "|---" * len(header) + "|", *("| " + " | ".join(r) + " |" for r in rows)]


def _cell(values: dict[str, float], key: str) -> str:
    return f"{values[key]:.4f}" if key in values else "n/a"


def _probe_cell(v: dict[str, float]) -> str:
    if "truth" in v:
        return f"{v['pred_mean']:+.4f} [{v['pred_elite_min']:+.3f}, {v['pred_elite_max']:+.3f}]"
    return f"{v['true_displacement_mm']:.0f} / {v['pred_displacement_mm']:.0f}, {v['pred_error_mm_per_step']:.2f}"


def render(result: dict[str, Any]) -> str:
    """The benchmark's markdown report."""
    lines = [
        "# World model benchmark",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Commit `{result['commit']}`, {result['machine']}, {result['threads']} thread(s), seed {result['seed']}, "
        f"wall time {result['wall_seconds']:.0f} s.",
        "",
    ]
    for task in result["tasks"].values():
        opts = task["options"]
        some = next(iter(opts.values()))
        fields = list(dict.fromkeys(k for r in opts.values() for k in r["one_step"]))
        terms = list(some["reward_terms"])
        probes = list(some["out_of_range"])
        lines += [
            f"## {task['env_id']} ({task['train_steps']} training transitions, refit every {task['refit_every']}; "
            f"{task['test_steps']} test transitions)",
            "",
            f"Model: {task['n_members']} members ({task['n_elites']} elites) of {task['net_arch']}. Derived entries "
            "(fingertips of a model with derived entries) are scored as the forward kinematics of its predicted joints.",
            "",
            "### One-step error (elite mean) / variance of the true change, per field (1.0 = the mean change)",
            "",
            *_table(
                ["option", *fields, "warm refit s", "updates / refit", "holdout MSE"],
                (
                    [
                        o,
                        *(_cell(r["one_step"], k) for k in fields),
                        f"{r['fits']['warm_refit_seconds_mean']:.3f}",
                        f"{r['fits']['warm_refit_updates_mean']:.0f}",
                        f"{r['fits']['holdout_mse_last']:.4f}",
                    ]
                    for o, r in opts.items()
                ),
            ),
            "",
            f"### K = {HORIZON} open-loop error / variance of the true {HORIZON}-step change",
            "",
            *_table(["option", *fields], ([o, *(_cell(r["open_loop"], k) for k in fields)] for o, r in opts.items())),
            "",
            "### Reward terms on predicted next states: mean abs error (correlation with the truth); true mean abs in the header",
            "",
            *_table(
                ["option", *(f"{k} ({some['reward_terms'][k]['true_mean_abs']:.4f})" for k in terms)],
                (
                    [o, *(f"{r['reward_terms'][k]['mean_abs_error']:.4f} ({r['reward_terms'][k]['corr']:.2f})" for k in terms)]
                    for o, r in opts.items()
                ),
            ),
            "",
            "### Out of the training range: the model's response against the truth",
            "",
            "Velocity change of a full push from rest: truth; elite mean [elite min, max]."
            if "truth" in some["out_of_range"][probes[0]]
            else "Block displacement summed over the scripted pusher's moving steps (no noise, 2 episodes): true / "
            "predicted mm; mean error per step.",
            "",
            *_table(
                [
                    "option",
                    *(
                        f"{k} (truth {some['out_of_range'][k]['truth']:.4f})" if "truth" in some["out_of_range"][k] else k
                        for k in probes
                    ),
                ],
                ([o, *(_probe_cell(r["out_of_range"][k]) for k in probes)] for o, r in opts.items()),
            ),
            "",
        ]
    if result.get("refit_cost"):
        lines += [
            "## One warm refit at the paper's model size (7 x 3 x 200, 62 inputs), synthetic data, one thread",
            "",
            *_table(
                ["option @ transitions", "seconds", "minibatch updates", "epochs"],
                ([k, f"{v['seconds']:.2f}", str(v["updates"]), str(v["epochs"])] for k, v in result["refit_cost"].items()),
            ),
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["puck", "pushing"], choices=sorted(tasks()))
    parser.add_argument("--options", nargs="+", default=None, help="option names (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--refit-sizes", nargs="*", type=int, default=[10_000, 50_000, 100_000])
    parser.add_argument("--train-steps", type=int, default=None, help="override each task's training transitions")
    parser.add_argument("--out", type=Path, default=Path("results/benchmarks/world_model"))
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).parent))
    chosen = {name: args.options or DEFAULT_OPTIONS[name] for name in args.envs}
    start = time.perf_counter()
    result: dict[str, Any] = {
        "command": shlex.join(["python", *sys.argv]),
        "commit": source_commit(),
        "machine": machine_description(),
        "threads": th.get_num_threads(),
        "seed": args.seed,
        "tasks": {},
    }
    for name in args.envs:
        task = tasks()[name]
        if args.train_steps:
            task.train_steps = args.train_steps
        result["tasks"][name] = run_task(task, [o for o in options() if o.name in chosen[name]], args.seed)
    cost_opts = [o for o in options() if o.name in ("today", "mbpo_rule", "fixed_200", "fixed_200_linear")]
    result["refit_cost"] = refit_cost(args.refit_sizes, cost_opts, args.seed) if args.refit_sizes else {}
    result["wall_seconds"] = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    suffix = "_".join(args.envs)
    args.out.with_name(f"{args.out.name}_{suffix}.json").write_text(json.dumps(result, indent=1, default=str))
    args.out.with_name(f"{args.out.name}_{suffix}.md").write_text(render(result))
    print(render(result))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
