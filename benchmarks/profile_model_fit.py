"""Cost of the world model's minibatch update and of one rollout prediction step: eager (the package) vs ``torch.compile``.

Usage (the current table, ``results/benchmarks/model_fit_compiled.md``)::

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/profile_model_fit.py --variants eager,compiled,compiled_adam \
        --steps 50 --reps 7 --rollout-steps 20 --profile

(``PYTHONPATH=.``: the checkout's package, not whichever one the Python environment has installed; the
report names the package directory it imported.)

One process, 1 torch thread. The model is the one MBPO and CausalDyna build for ``gym.make("PushingMass-v0")``
with that entry's ``model_kwargs`` in ``hyperparams/mbpo.yml`` (7 members of 3 x 200 SiLU, Gaussian NLL,
fused Adam at lr 1e-3, batch 256, property-linear in 1/m): ``MBPO(env, model_kwargs=...)``'s
``dynamics_model`` and ``model_optimizer``, fit on ``--fill`` random-policy transitions of the env (one short
package fit first, so that the normalisers, the elites and the valid range are set as after a refit). The
variants start from the same weights and optimiser state and are interleaved rep by rep, so that their
ratio is measured under the same machine load:

- ``eager`` (update): the package's ``_train_epoch`` (the loop of a refit: bootstrap indices, minibatch
  gather, ``nll_loss``, the finiteness check, fused Adam step);
- ``compiled`` (update): the same loop with ``ProbabilisticEnsemble.nll_loss`` through ``torch.compile``
  (inductor, ``fullgraph``, static shapes: the forward, the loss and, through AOTAutograd, the backward);
  the index draws and the gather stay eager, and the optimiser step is the eager fused Adam kernel;
- ``compiled_adam`` (update, ``--variants``): as ``compiled``, and the Adam step also through
  ``torch.compile`` (a non-fused ``Adam`` of the same settings and state, whose step inductor fuses itself);
- ``onednn`` (update and rollout, ``--variants`` / ``--rollout-variants``): ``eager`` with the float32 matrix
  products on oneDNN (``matmul_backend="onednn"``, :mod:`sb3_causaldyna.common.matmul`), a path of the package;
- ``eager`` (rollout): ``ElitePredictor.step_with_mean`` (the entry's ``reward_from="mean"``) on a batch of
  ``--rollout-batch`` rows (the package runs its ``N_f`` branches in chunks of ``rollout_chunk_size`` = 4096);
- ``compiled`` (rollout): the same step (``ElitePredictor._predict`` with its standard normals passed in,
  checked equal to ``step_with_mean``) through ``torch.compile`` with the Gaussian noise drawn outside (the same draws as the package's
  ``randn_like``), static shapes (a real rollout's batch shrinks as branches end: each new size would be a
  recompilation, so this is the compiled step's best case);
- ``compiled_dynamic`` (rollout): the same with ``dynamic=True`` (one graph for any batch size, as a real
  rollout would need).

Equivalence: the largest parameter difference after ``--check-updates`` updates from the same weights on the
same minibatches (and the eager update against an eager copy of itself, which must be 0), and the largest
difference of the rollout step's outputs on the same rows and noise. ``--profile`` prints a torch.profiler op
table of the eager update and records the shares of ``bmm``/``baddbmm``, SiLU and the rest.
Writes ``--out`` + ``.json`` and ``.md`` (default ``results/benchmarks/model_fit_compiled``) with the command,
commit, machine and load.

A measurement of whether compilation pays on this CPU, not a path of the package.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from bench_training import loadavg, on_onednn, write_record  # noqa: E402  (benchmarks/ is on sys.path: scripts run from it)

import sb3_causaldyna
import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna.common.dynamics.model import DynamicsModel, ElitePredictor
from sb3_causaldyna.common.dynamics.trainer import _FitData, _FitProgress, _split_data, _train_epoch
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit

ROOT = Path(__file__).resolve().parent.parent
UPDATE_VARIANTS = ("eager", "compiled")
ALL_UPDATE_VARIANTS = ("eager", "compiled", "compiled_adam", "onednn")
ROLLOUT_VARIANTS = ("eager", "compiled", "compiled_dynamic")
ALL_ROLLOUT_VARIANTS = (*ROLLOUT_VARIANTS, "onednn")


# ------------------------------------------------------------------------------------ the model and its data


def chosen_model_kwargs(env_id: str) -> dict[str, Any]:
    """``model_kwargs`` of ``env_id``'s entry in the package's ``mbpo.yml`` (the chosen fit)."""
    from sb3_causaldyna.hyperparams.schema import read_entry

    return dict(read_entry("mbpo", env_id)["model_kwargs"])


def make_model(env: gym.Env, model_kwargs: dict[str, Any], seed: int = 0) -> tuple[DynamicsModel, th.optim.Optimizer, Any]:
    """The dynamics model and its optimiser as ``MBPO(env, model_kwargs=model_kwargs)`` builds them, and the algorithm."""
    from sb3_causaldyna import MBPO

    algo = MBPO(env, model_kwargs=model_kwargs, learning_starts=0, device="cpu", seed=seed)
    return algo.dynamics_model, algo.model_optimizer, algo


def collect(env: gym.Env, n: int, seed: int = 0) -> dict[str, th.Tensor]:
    """``n`` random-policy transitions of ``env`` (resets included)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out: dict[str, list] = {"obs": [], "act": [], "next_obs": [], "rew": []}
    for _ in range(n):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        for k, v in (("obs", obs), ("act", a), ("next_obs", nxt), ("rew", r)):
            out[k].append(v)
        obs = env.reset()[0] if term or trunc else nxt
    return {k: th.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in out.items()}


@dataclass
class Setup:
    """A fitted model, its optimiser (with Adam state), the data of its updates and the model's fit settings."""

    model: DynamicsModel
    optimizer: th.optim.Optimizer
    data: _FitData
    batch_size: int


def prepare(
    model: DynamicsModel, optimizer: th.optim.Optimizer, data: dict[str, th.Tensor], fit_kwargs: dict, seed: int
) -> Setup:
    """One short package fit (``fit_kwargs``), then the split the timed updates draw from (the same split rule)."""
    rng = np.random.default_rng(seed)
    model.fit(data["obs"], data["act"], data["next_obs"], data["rew"], optimizer, rng, **fit_kwargs)
    inputs = model.model_inputs(data["obs"], data["act"])
    targets = model.targets(data["obs"], data["next_obs"], data["rew"])
    split = _split_data(
        model.ensemble, inputs, targets, np.random.default_rng(seed + 1), fit_kwargs.get("holdout_ratio", 0.2), 5000
    )
    return Setup(model, optimizer, split, int(fit_kwargs.get("batch_size", 256)))


def copy_setup(setup: Setup) -> Setup:
    """An independent copy (model and optimiser copied together, so the copy's optimiser steps the copy's parameters)."""
    model, optimizer = copy.deepcopy((setup.model, setup.optimizer))
    return Setup(model, optimizer, setup.data, setup.batch_size)


# ------------------------------------------------------------------------------------ the update variants


def eager_update(setup: Setup, seed: int) -> Callable[[int], None]:
    """``n -> None``: ``n`` minibatch updates by the package's ``_train_epoch``; minibatches from ``seed``'s stream."""
    rng = np.random.default_rng(seed)
    progress = _FitProgress()
    return lambda n: _train_epoch(setup.model.ensemble, setup.optimizer, setup.data, rng, n, setup.batch_size, None, progress)


def compiled_update(setup: Setup, seed: int, mode: str | None = None, compile_adam: bool = False) -> Callable[[int], None]:
    """``n -> None``: ``_train_epoch``'s loop (the same draws and minibatches) with ``nll_loss`` compiled; the
    Adam step eager fused (``compile_adam``: a non-fused Adam of the same state, its step compiled)."""
    ens, data, batch = setup.model.ensemble, setup.data, setup.batch_size
    loss_c = th.compile(ens.nll_loss, fullgraph=True, dynamic=False, mode=mode)
    optimizer = setup.optimizer
    if compile_adam:
        group = optimizer.param_groups[0]
        plain = th.optim.Adam(
            ens.parameters(), lr=group["lr"], weight_decay=group["weight_decay"], betas=group["betas"], eps=group["eps"]
        )
        plain.load_state_dict(optimizer.state_dict())
        for g in plain.param_groups:  # load_state_dict brought the fused flag back: the plain update, for inductor to fuse
            g["fused"], g["foreach"] = None, False
        optimizer = plain
        step_c = th.compile(optimizer.step, fullgraph=False, mode=mode)
    else:
        step_c = optimizer.step
    rng = np.random.default_rng(seed)

    def run(n: int) -> None:
        for _ in range(n):
            pick = th.as_tensor(rng.integers(0, data.n_train, size=(ens.n_members, batch)))
            rows = th.gather(data.bootstrap, 1, pick).flatten()
            xb = data.x_train.index_select(0, rows).view(ens.n_members, batch, -1)
            yb = data.y_train.index_select(0, rows).view(ens.n_members, batch, -1)
            loss = loss_c(xb, yb)
            if not bool(th.isfinite(loss)):
                continue
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            step_c()

    return run


def update_variant(setup: Setup, variant: str, seed: int, mode: str | None = None) -> Callable[[int], None]:
    """``n -> None``: ``n`` updates of ``setup`` (itself: copy it first) by ``variant``."""
    if variant == "eager":
        return eager_update(setup, seed)
    if variant in ("compiled", "compiled_adam"):
        return compiled_update(setup, seed, mode, compile_adam=variant == "compiled_adam")
    if variant == "onednn":
        return on_onednn(eager_update(setup, seed))
    raise ValueError(f"update variant {variant!r}: one of {ALL_UPDATE_VARIANTS}")


@th.no_grad()
def max_parameter_difference(a: th.nn.Module, b: th.nn.Module) -> tuple[float, float]:
    """Largest absolute difference of the two modules' parameters, and the largest absolute parameter value."""
    pa, pb = dict(a.named_parameters()), dict(b.named_parameters())
    diff = max(float((pa[k] - pb[k]).abs().max()) for k in pa)
    return diff, max(float(p.abs().max()) for p in pa.values())


def update_difference(setup: Setup, variant: str, steps: int, seed: int, mode: str | None = None) -> dict[str, float]:
    """``variant`` against the eager update after ``steps`` updates from the same weights and Adam state on the
    same minibatches: the largest parameter difference (and the largest parameter, for scale)."""
    ref, other = copy_setup(setup), copy_setup(setup)
    eager_update(ref, seed)(steps)
    update_variant(other, variant, seed, mode)(steps)
    diff, scale = max_parameter_difference(ref.model, other.model)
    return {"max_abs_diff": diff, "max_abs_param": scale}


# ------------------------------------------------------------------------------------ the rollout step


def predict_with_noise(pred: ElitePredictor) -> Callable[[th.Tensor, th.Tensor, th.Tensor], tuple]:
    """``(obs, actions, noise) -> ElitePredictor.step_with_mean(obs, actions)``'s outputs, the Gaussian draw's
    standard normals given as ``noise`` (``[n_elites, ceil(n / n_elites), out_dim]``): the package's
    ``ElitePredictor._predict(with_mean=True, noise=noise)``, no random op inside, so that it can be compiled."""
    return lambda obs, actions, noise: pred._predict(obs, actions, False, with_mean=True, noise=noise)


def noise_shape(pred: ElitePredictor, n: int) -> tuple[int, int, int]:
    """Shape of the standard normals one step of ``n`` rows draws."""
    m = pred.n_members
    return (m, -(-n // m), pred.out_dim)


def rollout_predict(
    pred: ElitePredictor, variant: str, mode: str | None = None
) -> Callable[[th.Tensor, th.Tensor, th.Tensor], tuple]:
    """``(obs, actions, noise) -> outputs`` of ``variant``: ``eager`` (:func:`predict_with_noise` itself),
    ``compiled`` (static shapes) or ``compiled_dynamic`` (``dynamic=True``: one graph for any batch size)."""
    fn = predict_with_noise(pred)
    if variant == "eager":
        return fn
    if variant == "onednn":
        return on_onednn(fn)
    if variant in ("compiled", "compiled_dynamic"):
        return th.compile(fn, fullgraph=True, dynamic=variant == "compiled_dynamic", mode=mode)
    raise ValueError(f"rollout variant {variant!r}: one of {ALL_ROLLOUT_VARIANTS}")


def rollout_variants(
    pred: ElitePredictor,
    obs: th.Tensor,
    actions: th.Tensor,
    variants: tuple[str, ...] = ROLLOUT_VARIANTS,
    mode: str | None = None,
) -> dict[str, Callable[[int], None]]:
    """``variant -> (n -> None)``: ``n`` prediction steps on the rows ``(obs, actions)``; ``eager`` is the
    package's ``step_with_mean``, the others draw the noise outside (``torch.randn``, as ``randn_like`` draws it)."""
    shape = noise_shape(pred, obs.shape[0])

    def timed(variant: str) -> Callable[[int], None]:
        if variant == "eager":
            step = lambda: pred.step_with_mean(obs, actions)  # noqa: E731
        elif variant == "onednn":
            step = on_onednn(lambda: pred.step_with_mean(obs, actions))
        else:
            fn = rollout_predict(pred, variant, mode)
            step = lambda: fn(obs, actions, th.randn(shape))  # noqa: E731

        @th.no_grad()
        def run(n: int) -> None:
            for _ in range(n):
                step()

        return run

    return {v: timed(v) for v in variants}


@th.no_grad()
def rollout_difference(pred: ElitePredictor, obs: th.Tensor, actions: th.Tensor, fn: Callable, seed: int = 7) -> dict[str, float]:
    """``fn(obs, actions, noise)`` against ``pred.step_with_mean(obs, actions)`` on the same rows and noise:
    the largest absolute difference of each output (``valid``: the rows that disagree)."""
    th.manual_seed(seed)
    ref = pred.step_with_mean(obs, actions)
    th.manual_seed(seed)
    got = fn(obs, actions, th.randn(noise_shape(pred, obs.shape[0])))
    out = {}
    for name, a, b in zip(("next_obs", "reward", "valid", "mean_next_obs", "mean_reward"), ref, got, strict=True):
        if a is None:
            continue
        out[name] = int((a != b).sum()) if a.dtype == th.bool else float((a - b).abs().max())
    return out


# ------------------------------------------------------------------------------------ timing


def interleaved(runs: dict[str, Callable[[int], None]], reps: int, steps: int) -> dict[str, list[float]]:
    """ms per step of each variant, ``reps`` reps of ``steps`` steps, the variants interleaved rep by rep."""
    times: dict[str, list[float]] = {v: [] for v in runs}
    for _ in range(reps):
        for v, fn in runs.items():
            t = time.perf_counter()
            fn(steps)
            times[v].append((time.perf_counter() - t) / steps * 1e3)
    return times


def warm_up(runs: dict[str, Callable[[int], None]], steps: int = 5) -> dict[str, float]:
    """Seconds of the first ``steps`` steps per variant (the compiled variants' compilation included)."""
    out = {}
    for v, fn in runs.items():
        t = time.perf_counter()
        fn(steps)
        out[v] = round(time.perf_counter() - t, 2)
    return out


def summary(times: dict[str, list[float]], reference: str = "eager") -> dict[str, dict[str, Any]]:
    """Median, min and each rep per variant, and the median's speed-up over ``reference`` (> 1: faster)."""
    rows = {
        v: {"ms_median": float(np.median(t)), "ms_min": float(np.min(t)), "ms_all": [round(x, 3) for x in t]}
        for v, t in times.items()
    }
    for row in rows.values():
        row["speedup_vs_eager"] = round(rows[reference]["ms_median"] / row["ms_median"], 3)
    return rows


def op_shares(prof: Any) -> dict[str, float]:
    """Shares of the profiled self CPU time: ``bmm`` + ``baddbmm`` (forward and backward matrix products),
    SiLU (forward and backward), the fused Adam kernel, and the rest."""
    total, groups = 0.0, {"bmm+baddbmm": 0.0, "silu": 0.0, "adam": 0.0}
    for e in prof.key_averages():
        if e.key.startswith("ProfilerStep"):
            continue
        t = float(e.self_cpu_time_total)
        total += t
        name = e.key.lower()
        if name in ("aten::bmm", "aten::baddbmm"):
            groups["bmm+baddbmm"] += t
        elif "silu" in name:
            groups["silu"] += t
        elif "adam" in name:  # the fused kernel, and Optimizer.step / zero_grad's own time
            groups["adam"] += t
    shares = {k: round(v / total, 4) for k, v in groups.items()} if total else {}
    shares["other"] = round(1.0 - sum(shares.values()), 4) if total else float("nan")
    return shares


def measure(
    setup: Setup,
    rollout_obs: th.Tensor,
    rollout_actions: th.Tensor,
    update_variants: tuple[str, ...] = UPDATE_VARIANTS,
    rollout_names: tuple[str, ...] = ROLLOUT_VARIANTS,
    reps: int = 5,
    steps: int = 20,
    rollout_steps: int = 10,
    check_updates: int = 20,
    mode: str | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """The timings and the equivalence checks of one prepared model (the script's core; the test runs it on a tiny model).

    The variants' first calls (their compilation) are timed first (``*_warm_up_s``), then the equivalence
    is checked, then the interleaved reps run.

    :return: ``update`` and ``rollout`` (``summary`` rows), their ``warm_up_s``, ``update_equivalence``
        (per variant against the eager update, ``eager`` being an eager copy) and ``rollout_equivalence``
        (per variant against ``step_with_mean``; ``eager``: the uncompiled copy of the step).
    """
    runs = {v: update_variant(copy_setup(setup), v, seed, mode) for v in update_variants}
    update_warm = warm_up(runs)
    equivalence = {v: update_difference(setup, v, check_updates, seed + 11, mode) for v in update_variants}
    update_times = interleaved(runs, reps, steps)
    pred = setup.model.predictor()
    rollout = rollout_variants(pred, rollout_obs, rollout_actions, rollout_names, mode)
    rollout_warm = warm_up(rollout, 2)
    rollout_eq = {
        v: rollout_difference(pred, rollout_obs, rollout_actions, rollout_predict(pred, v, mode)) for v in rollout_names
    }
    rollout_times = interleaved(rollout, reps, rollout_steps)
    recompile = (
        rollout_recompile_s(setup, pred, rollout_obs, rollout_actions, rollout_names, mode, seed)
        if len(rollout_names) > 1
        else {}
    )
    return {
        "update": summary(update_times),
        "update_warm_up_s": update_warm,
        "update_equivalence": equivalence,
        "rollout": summary(rollout_times),
        "rollout_warm_up_s": rollout_warm,
        "rollout_equivalence": rollout_eq,
        "rollout_first_call_s": recompile,
    }


def rollout_recompile_s(
    setup: Setup,
    pred: ElitePredictor,
    obs: th.Tensor,
    actions: th.Tensor,
    names: tuple[str, ...],
    mode: str | None,
    seed: int,
) -> dict[str, float]:
    """Seconds of a compiled step's first call where a package rollout would meet it, after the timed runs
    compiled it once: a new predictor (the next refit's: other weights, same batch size), and (per compiled
    variant) a batch one row smaller (a branch ended; a static graph recompiles, a dynamic one should not)."""

    def first_call(p: ElitePredictor, variant: str, n: int) -> float:
        fn = rollout_predict(p, variant, mode)
        t = time.perf_counter()
        with th.no_grad():
            fn(obs[:n], actions[:n], th.randn(noise_shape(p, n)))
        return round(time.perf_counter() - t, 3)

    refit = copy_setup(setup)
    eager_update(refit, seed + 5)(2)
    new_pred = refit.model.predictor()
    n = obs.shape[0]
    out = {}
    for v in names:
        if v == "eager":
            continue
        out[f"{v}, next refit's predictor, {n} rows"] = first_call(new_pred, v, n)
        out[f"{v}, {n - 1} rows"] = first_call(pred, v, n - 1)
        out[f"{v}, {n - 1} rows again"] = first_call(pred, v, n - 1)
    return out


def profile_eager(setup: Setup, steps: int, seed: int) -> tuple[str, dict[str, float]]:
    """torch.profiler op table of ``steps`` eager updates (of a copy), and the op shares."""
    from torch.profiler import ProfilerActivity, profile

    fn = eager_update(copy_setup(setup), seed)
    fn(2)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn(steps)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20), op_shares(prof)


# ------------------------------------------------------------------------------------ the report


#: The speed-up of the compiled update that would justify a switch (issue 38: at least 10%).
WORTH_IT = 1.10


def verdict(result: dict) -> str:
    """Whether the compiled update pays (>= :data:`WORTH_IT` and within float tolerance), from the figures."""
    m = result["measure"]
    rows, eq = m["update"], m["update_equivalence"]
    best = max((v for v in rows if v != "eager"), key=lambda v: rows[v]["speedup_vs_eager"], default=None)
    if best is None:
        return "No update variant other than eager was measured."
    gain, diff = rows[best]["speedup_vs_eager"], eq[best]["max_abs_diff"] / max(eq[best]["max_abs_param"], 1e-12)
    pays = gain >= WORTH_IT and diff < 1e-5
    text = (
        f"The best update other than eager (`{best}`) runs at {gain:.2f}x the eager one, its parameters within {diff:.1e} "
        f"(relative to the largest) after {result['args']['check_updates']} updates: "
        + ("it pays (at least 1.10x and within float tolerance)." if pays else "it does not pay (the bar is 1.10x).")
    )
    s = result.get("op_shares")
    if s and not pays:
        text += (
            f" The eager update is {s['bmm+baddbmm']:.0%} `bmm`/`baddbmm`, which inductor leaves to the same "
            f"library GEMMs; only the rest ({1 - s['bmm+baddbmm']:.0%}: SiLU {s['silu']:.0%}, Adam {s['adam']:.0%}, "
            f"the loss's elementwise ops, the gather and autograd's bookkeeping) could be fused."
        )
    roll = m["rollout"]
    if "compiled" in roll:
        text += f" The rollout step compiled runs at {roll['compiled']['speedup_vs_eager']:.2f}x"
        if "compiled_dynamic" in roll:
            text += f" ({roll['compiled_dynamic']['speedup_vs_eager']:.2f}x with dynamic shapes)"
        text += "."
    return text


def render_md(result: dict) -> str:
    m = result["measure"]
    lines = [
        "# The world model's minibatch update and rollout step: eager vs `torch.compile`",
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}",
        f"- commit: {result['commit']} (the package imported from `{result.get('package')}`)",
        f"- machine: {result['machine']}; 1 torch thread; torch {result['versions'].get('torch', '?')}",
        f"- load average (1/5/15 min) before: {result['loadavg_before']}, after: {result['loadavg_after']}",
        f"- {result['load_note']}",
        f"- model: {result['model']}",
        f"- data: {result['args']['fill']} random-policy {result['args']['env']} transitions; "
        f"{result['n_train']} in the training split",
        "",
        f"## Minibatch update (batch {result['batch_size']} per member; {result['args']['steps']} updates per rep, "
        f"{result['args']['reps']} reps, interleaved)",
        "",
        "| variant | ms per update (median) | min | each rep | vs eager | warm-up, 5 updates (s) | max param diff after "
        f"{result['args']['check_updates']} updates |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for name, row in m["update"].items():
        eq = m["update_equivalence"][name]
        lines.append(
            f"| {name} | {row['ms_median']:.2f} | {row['ms_min']:.2f} | {row['ms_all']} | {row['speedup_vs_eager']:.2f}x | "
            f"{m['update_warm_up_s'][name]} | {eq['max_abs_diff']:.2e} (largest param {eq['max_abs_param']:.2f}) |"
        )
    lines += [
        "",
        "`eager` is the package's `_train_epoch`; its difference is against an eager copy (0 shows the check is exact); "
        "`compiled`: `nll_loss` (forward, loss, backward) through inductor, fused Adam eager; `compiled_adam`: the Adam "
        'step compiled too; `onednn`: `eager` with the float32 products on oneDNN (`matmul_backend="onednn"`).',
        "",
        f"## Rollout prediction step ({result['args']['rollout_batch']} rows; {result['args']['rollout_steps']} steps per rep)",
        "",
        "| variant | ms per step (median) | min | each rep | vs eager | warm-up, 2 steps (s) |",
        "|---|---:|---:|---|---:|---:|",
    ]
    for name, row in m["rollout"].items():
        lines.append(
            f"| {name} | {row['ms_median']:.2f} | {row['ms_min']:.2f} | {row['ms_all']} | {row['speedup_vs_eager']:.2f}x | "
            f"{m['rollout_warm_up_s'][name]} |"
        )
    lines += [
        "",
        "`eager` is the package's `ElitePredictor.step_with_mean`; `compiled`: its step through inductor, "
        "static shapes, the noise drawn outside; `compiled_dynamic`: the same with `dynamic=True` (one graph for the "
        "shrinking batches of a real rollout). Largest output difference against `step_with_mean` on the same rows and "
        "noise (`eager`: the step with the noise passed in, uncompiled, which must give 0):",
        "",
    ]
    for name, eq in m["rollout_equivalence"].items():
        lines.append(
            f"- {name}: " + ", ".join(f"{k} {v:.2e}" if isinstance(v, float) else f"{k} {v} rows" for k, v in eq.items())
        )
    if m.get("rollout_first_call_s"):
        lines += ["", "First call of a compiled step after the timed runs (compilation, if any, included), seconds:", ""]
        lines += [f"- {k}: {v}" for k, v in m["rollout_first_call_s"].items()]
    if result.get("op_shares"):
        s = result["op_shares"]
        lines += [
            "",
            "## Where the eager update's time goes (torch.profiler, self CPU time)",
            "",
            f"bmm + baddbmm {s['bmm+baddbmm']:.1%}, SiLU (forward and backward) {s['silu']:.1%}, Adam (the fused kernel and its Python step) {s['adam']:.1%}, "
            f"other {s['other']:.1%}.",
        ]
    lines += ["", "## Verdict", "", verdict(result)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--fill", type=int, default=20_000, help="random-policy transitions")
    ap.add_argument("--steps", type=int, default=20, help="updates per timed rep")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--rollout-batch", type=int, default=4096, help="rows of one prediction step (rollout_chunk_size)")
    ap.add_argument("--rollout-steps", type=int, default=10, help="prediction steps per timed rep")
    ap.add_argument("--check-updates", type=int, default=20)
    ap.add_argument("--variants", default=",".join(UPDATE_VARIANTS), help=f"update variants, of {', '.join(ALL_UPDATE_VARIANTS)}")
    ap.add_argument("--rollout-variants", default=",".join(ROLLOUT_VARIANTS), help=f"of {', '.join(ALL_ROLLOUT_VARIANTS)}")
    ap.add_argument("--compile-mode", default=None, help="torch.compile mode (default: inductor's)")
    ap.add_argument("--profile", action="store_true", help="print a torch.profiler op table of the eager update")
    ap.add_argument(
        "--model-kwargs",
        default=None,
        help="a Python dict literal ({...}) replacing the entry's model_kwargs (e.g. for a tiny model)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/benchmarks/model_fit_compiled", help="path of the .json and .md, without suffix")
    args = ap.parse_args(argv)
    variants = tuple(args.variants.split(","))
    if "eager" not in variants or set(variants) - set(ALL_UPDATE_VARIANTS):
        raise SystemExit(f"--variants={args.variants!r}: eager plus any of {', '.join(ALL_UPDATE_VARIANTS)}")
    rollout_names = tuple(args.rollout_variants.split(","))
    if "eager" not in rollout_names or set(rollout_names) - set(ALL_ROLLOUT_VARIANTS):
        raise SystemExit(f"--rollout-variants={args.rollout_variants!r}: eager plus any of {', '.join(ALL_ROLLOUT_VARIANTS)}")
    th.set_num_threads(1)
    load_before = loadavg()
    env = gym.make(args.env)
    import ast

    model_kwargs = ast.literal_eval(args.model_kwargs) if args.model_kwargs else chosen_model_kwargs(args.env)
    model, optimizer, algo = make_model(env, model_kwargs, args.seed)
    data = collect(env, args.fill, args.seed)
    # The warm refit's settings, cut to 2 epochs (a short fit: the normalisers, elites and valid range set).
    fit_kwargs = dict(algo.model_fit_kwargs(first=False), max_epochs=2)
    setup = prepare(model, optimizer, data, fit_kwargs, args.seed)
    rows = th.as_tensor(np.random.default_rng(args.seed + 2).integers(0, args.fill, args.rollout_batch))
    rollout_obs = data["obs"][rows]
    rollout_actions = th.as_tensor(
        np.random.default_rng(args.seed + 3).uniform(-1, 1, (args.rollout_batch, data["act"].shape[1])), dtype=th.float32
    )
    result_measure = measure(
        setup, rollout_obs, rollout_actions, variants, rollout_names, args.reps, args.steps, args.rollout_steps,
        args.check_updates, args.compile_mode, args.seed,
    )  # fmt: skip
    table, shares = profile_eager(setup, args.steps, args.seed) if args.profile else (None, None)
    if table:
        print(f"=== eager update ({args.steps} updates)")
        print(table)
    machine = machine_description()
    ens = model.ensemble
    result = {
        "command": "python benchmarks/profile_model_fit.py "
        + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "package": str(Path(sb3_causaldyna.__file__).resolve().parent),
        "machine": f"{machine.get('cpu_model')}, {machine.get('cpu_count')} cores",
        "versions": software_versions(),
        "torch_threads": th.get_num_threads(),
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
        "load_note": "the machine was running two training processes (one per core) throughout: the figures are ratios "
        "of interleaved reps under the same load, the absolute times are loaded ones",
        "model": f"{ens.n_members} members of {' x '.join(str(layer.weight.shape[2]) for layer in ens.hidden)} "
        f"{type(ens.activation).__name__}, {ens.net_input_dim} network inputs + {ens.n_linear} linear, {ens.output_dim} outputs; "
        f"model_kwargs {model_kwargs}",
        "model_kwargs": {
            k: (v if isinstance(v, int | float | str | list | type(None)) else repr(v)) for k, v in model_kwargs.items()
        },
        "optimizer": repr(optimizer.defaults),
        "batch_size": setup.batch_size,
        "n_train": setup.data.n_train,
        "args": vars(args),
        "measure": result_measure,
        "op_shares": shares,
    }
    write_record(args.out, result, render_md(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
