"""Cost of one SAC update: SB3's ``SAC.train`` against the fused update CausalDyna runs (``fast_update=True``).

Usage (the current table, ``results/benchmarks/sac_update.md``)::

    python benchmarks/profile_update.py --reps 5 --steps 50 --fill 3000
    python benchmarks/profile_update.py --variants sb3,fused,compiled,sbx --out results/benchmarks/sac_update_vs_compiled

One process, 1 torch thread. SAC at the paper's settings (2 x 256, batch 256, ent_coef auto) on
PushingMass-v0's spaces, the replay buffer filled with ``--fill`` random-policy transitions. The two
variants start from the same weights and are interleaved rep by rep, so that their ratio is measured
under the same machine load:

- ``sb3``: ``SAC.train``;
- ``fused``: :func:`~sb3_causaldyna.common.fused_sac.fused_sac_train` on fused Adam optimisers, as
  CausalDyna configures them;
- ``compiled`` (``--variants``): the fused update with its three tensor phases (the policy sample, the
  critic target and loss, the actor loss) through ``torch.compile`` (inductor, ``fullgraph``, static
  shapes; backward graphs compiled by AOTAutograd; the noise drawn outside, as SB3 draws it, so the
  result equals the fused update's within float tolerance: the script prints the largest parameter
  difference after 20 updates on the same batches and noise). A measurement of whether compilation pays on this CPU, not a
  path of the package; ``--compile-mode`` picks inductor's mode;
- ``compiled-cudagraphs`` (``--variants``, CUDA only): ``compiled`` in inductor's ``reduce-overhead`` mode (CUDA
  graphs), which ``benchmarks/gpu_check.py`` times on a GPU;
- ``sb3-onednn``, ``fused-onednn``, ``compiled-onednn`` (``--variants``): ``sb3``, ``fused``, ``compiled`` with the float32 matrix
  products on oneDNN (``matmul_backend="onednn"``, :mod:`sb3_causaldyna.common.matmul`);
- ``sbx`` (``--variants``, needs ``sbx-rl`` in this Python): SBX's SAC (SB3's API in JAX) on a copy
  of the same replay buffer, its ``train()`` (all gradient steps of a call in one compiled loop);
  JAX is held to one thread (``XLA_FLAGS``, set before it is imported).

``--profile`` also prints a torch.profiler op table per variant. Writes ``--out`` + ``.json`` and
``.md`` (default ``results/benchmarks/sac_update``) with the command, commit, machine and load.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from collections.abc import Callable
from pathlib import Path

# JAX (the sbx variant) on one thread, like torch: must be set before jax is imported.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import gymnasium as gym
import numpy as np
import torch as th
from bench_training import on_onednn, run_record, write_record  # noqa: E402  (benchmarks/ is on sys.path: scripts run from it)
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.type_aliases import ReplayBufferSamples

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna.common.fused_sac import fused_sac_train, set_optimizer_impl
from sb3_causaldyna.common.samples import split_samples
from sb3_causaldyna.experiments.records import machine_description, software_versions

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("sb3", "fused")
ALL_VARIANTS = ("sb3", "fused", "compiled", "compiled-cudagraphs", "sbx", "sb3-onednn", "fused-onednn", "compiled-onednn")


def make_model(env_id: str, fill: int, seed: int = 0, device: str | th.device = "cpu") -> SAC:
    """SAC at the paper's settings on ``device`` with ``fill`` random-policy transitions in its buffer."""
    env = gym.make(env_id)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=1e-4,
        batch_size=256,
        buffer_size=100_000,
        policy_kwargs={"net_arch": [256, 256]},
        seed=seed,
        device=device,
    )
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(fill):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, r, term, trunc, info = env.step(a)
        model.replay_buffer.add(obs[None], nxt[None], a[None], np.array([r]), np.array([term]), [info])
        obs = env.reset()[0] if term or trunc else nxt
    model.set_logger(configure(None, [""]))
    return model


def trainer(base: SAC, variant: str) -> Callable[[int], None]:
    """``n -> None``: ``n`` updates of a copy of ``base`` by ``variant``."""
    if variant.endswith("-onednn"):
        return on_onednn(trainer(base, variant.removesuffix("-onednn")))
    model = copy.deepcopy(base)
    model.set_logger(base.logger)
    if variant == "sb3":
        return lambda n: SAC.train(model, n, 256)
    if variant == "sbx":
        return sbx_trainer(base)
    set_optimizer_impl([model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer], "fused")
    if variant == "compiled":
        return compiled_trainer(model, COMPILE_MODE[0])
    if variant == "compiled-cudagraphs":
        if model.device.type != "cuda":
            raise SystemExit("--variants compiled-cudagraphs: CUDA graphs need a CUDA device")
        return compiled_trainer(model, "reduce-overhead")
    return lambda n: fused_sac_train(model, n, 256)


COMPILE_MODE: list[str | None] = [None]


def compiled_trainer(model: SAC, mode: str | None) -> Callable[[int], None]:
    """``n -> None``: ``n`` updates of ``model`` by the fused update with its tensor phases compiled."""
    from torch.nn import functional as F

    from sb3_causaldyna.common.fused_sac.adam import AdamKernelStep
    from sb3_causaldyna.common.squashed_gaussian import _LOG_SQRT_2PI, LOG_STD_MAX, LOG_STD_MIN

    actor, critic, target = model.actor, model.critic, model.critic_target
    eps_log = actor.action_dist.epsilon

    def sample(obs: th.Tensor, noise: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        latent = actor.latent_pi(obs)
        mean = actor.mu(latent)
        std = th.clamp(actor.log_std(latent), LOG_STD_MIN, LOG_STD_MAX).exp()
        gaussian = mean + noise * std
        actions = th.tanh(gaussian)
        log_prob = (-((gaussian - mean) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
        return actions, (log_prob - th.log(1 - actions**2 + eps_log).sum(dim=1)).reshape(-1, 1)

    def critic_phase(obs, actions, next_obs, noise, rewards, dones, gamma, ent_coef):
        with th.no_grad():
            next_actions, next_log_prob = sample(next_obs, noise)
            next_q = th.min(th.cat(target(next_obs, next_actions), dim=1), dim=1, keepdim=True)[0]
            target_q = rewards + (1 - dones) * gamma * (next_q - ent_coef * next_log_prob)
        return 0.5 * sum(F.mse_loss(q, target_q) for q in critic(obs, actions))

    def actor_phase(obs, actions_pi, log_prob, ent_coef):
        min_q = th.min(th.cat(critic(obs, actions_pi), dim=1), dim=1, keepdim=True)[0]
        return (ent_coef * log_prob - min_q).mean()

    kw = dict(fullgraph=True, dynamic=False, mode=mode)
    sample_c, critic_c, actor_c = (th.compile(f, **kw) for f in (sample, critic_phase, actor_phase))
    critic_params, target_params = list(critic.parameters()), list(target.parameters())
    act_dim, device = model.action_space.shape[0], model.device

    def train(n: int, batches: ReplayBufferSamples | None = None) -> None:
        steps = [AdamKernelStep(o) for o in (actor.optimizer, critic.optimizer, model.ent_coef_optimizer)]
        batches = model.replay_buffer.sample(256 * n) if batches is None else batches
        for i in range(n):
            obs, act, nxt = (
                t[256 * i : 256 * (i + 1)] for t in (batches.observations, batches.actions, batches.next_observations)
            )
            rew, done = batches.rewards[256 * i : 256 * (i + 1)], batches.dones[256 * i : 256 * (i + 1)]
            if mode == "reduce-overhead":  # a new step: the CUDA graphs may reuse the last step's output memory
                th.compiler.cudagraph_mark_step_begin()
            actions_pi, log_prob = sample_c(obs, th.randn(256, act_dim, device=device))
            ent_coef = th.exp(model.log_ent_coef.detach())
            model.log_ent_coef.grad = -(log_prob.detach() + model.target_entropy).mean().reshape(model.log_ent_coef.shape)
            steps[2].step()
            loss = critic_c(obs, act, nxt, th.randn(256, act_dim, device=device), rew, done, model.gamma, ent_coef)
            steps[1].zero_grad()
            loss.backward()
            steps[1].step()
            for p in critic_params:
                p.requires_grad_(False)
            loss = actor_c(obs, actions_pi, log_prob, ent_coef)
            steps[0].zero_grad()
            loss.backward()
            for p in critic_params:
                p.requires_grad_(True)
            steps[0].step()
            with th.no_grad():
                th._foreach_mul_(target_params, 1 - model.tau)
                th._foreach_add_(target_params, critic_params, alpha=model.tau)
        if device.type == "cuda":  # the other variants end with a host read of their losses: the same here
            th.cuda.synchronize(device)

    return train


def compiled_difference(base: SAC, steps: int = 20, mode: str | None = None) -> float:
    """Largest parameter difference between the compiled (inductor ``mode``) and the fused update after ``steps``
    updates from the same weights, on the same batches and noise (they must agree within float tolerance)."""
    models = [copy.deepcopy(base) for _ in range(2)]
    for m in models:
        m.set_logger(base.logger)
        set_optimizer_impl([m.actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer], "fused")
    batches = base.replay_buffer.sample(256 * steps)
    th.manual_seed(7)
    fused_sac_train(models[0], steps, 256, batches=split_samples(batches, steps))
    th.manual_seed(7)
    compiled_trainer(models[1], COMPILE_MODE[0] if mode is None else mode)(steps, batches)
    a, b = (m.policy.state_dict() for m in models)
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def sbx_trainer(base: SAC) -> Callable[[int], None]:
    """``n -> None``: SBX's SAC ``train(n, 256)`` on a copy of ``base``'s replay buffer."""
    try:
        import sbx
    except ImportError as exc:
        raise SystemExit(f"--variants sbx: this Python has no sbx-rl ({exc}); pip install sbx-rl") from exc
    model = sbx.SAC(
        "MlpPolicy", base.env, learning_rate=1e-4, batch_size=256, buffer_size=base.replay_buffer.buffer_size,
        policy_kwargs={"net_arch": [256, 256]}, seed=0,
    )  # fmt: skip
    model.replay_buffer = copy.deepcopy(base.replay_buffer)
    model.set_logger(base.logger)
    model._setup_learn(1)  # SBX reads its progress for the learning rate
    return lambda n: model.train(n, 256)


def render_md(result: dict) -> str:
    rows = result["results"]
    lines = [
        "# One SAC update: SB3's `SAC.train` vs the fused update (`fast_update=True`)",
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}",
        f"- commit: {result['commit']}" + (f" ({result['commit_note']})" if result.get("commit_note") else ""),
        f"- machine: {result['machine']}; 1 torch thread",
        f"- load average (1/5/15 min) at the end: {result['loadavg']}",
        "- SAC at the paper's settings (2 x 256, batch 256, ent_coef auto) on PushingMass-v0's spaces; "
        "variants interleaved rep by rep",
        "",
        "| variant | ms per update (median) | min | each rep | vs SB3 |",
        "|---|---:|---:|---|---:|",
    ]
    for name, row in rows.items():
        lines.append(
            f"| {name} | {row['ms_per_step_median']:.2f} | {row['ms_per_step_min']:.2f} | {row['ms_per_step_all']} | "
            f"{row.get('speedup_vs_sb3', float('nan')):.2f}x |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--fill", type=int, default=20_000)
    ap.add_argument("--steps", type=int, default=100, help="gradient steps per timed rep")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(ALL_VARIANTS)}")
    ap.add_argument("--compile-mode", default=None, help="torch.compile mode of the compiled variant (default: inductor's)")
    ap.add_argument("--out", default="results/benchmarks/sac_update", help="path of the .json and .md, without suffix")
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(ALL_VARIANTS))
    if unknown or "sb3" not in variants:
        raise SystemExit(f"--variants={args.variants!r}: sb3 plus any of {', '.join(ALL_VARIANTS)} (unknown: {unknown})")
    th.set_num_threads(1)
    COMPILE_MODE[0] = args.compile_mode
    base = make_model(args.env, args.fill)
    runs = {v: trainer(base, v) for v in variants}
    warm_up = {}
    for v, fn in runs.items():
        t = time.perf_counter()
        fn(20)  # warm-up (and the compiled variants' compilation)
        warm_up[v] = round(time.perf_counter() - t, 2)
    difference = compiled_difference(base) if "compiled" in variants else None
    if difference is not None:
        print(f"compiled vs fused after 20 updates on the same batches: largest parameter difference {difference:.2e}")
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(args.reps):
        for v, fn in runs.items():
            t = time.perf_counter()
            fn(args.steps)
            times[v].append((time.perf_counter() - t) / args.steps * 1e3)
    results = {
        v: {
            "ms_per_step_median": float(np.median(t)),
            "ms_per_step_min": float(np.min(t)),
            "ms_per_step_all": [round(x, 2) for x in t],
        }
        for v, t in times.items()
    }
    for row in results.values():
        row["speedup_vs_sb3"] = round(results["sb3"]["ms_per_step_median"] / row["ms_per_step_median"], 3)
    machine = machine_description()
    result = {
        **run_record("profile_update.py"),
        "machine": f"{machine.get('cpu_model')}, {machine.get('cpu_count')} cores",
        "versions": software_versions(),
        "args": vars(args),
        "results": results,
        "warm_up_20_steps_s": warm_up,
        "compiled_vs_fused_max_abs_diff_20_updates": difference,
    }
    write_record(args.out, result, render_md(result))
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for v, fn in runs.items():
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                fn(args.steps)
            print(f"=== {v} ({args.steps} steps)")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))


if __name__ == "__main__":
    main()
