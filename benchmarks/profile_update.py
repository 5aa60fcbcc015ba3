"""Per-gradient-step cost of SB3's ``SAC.train`` vs the fused update (``sb3_causaldyna.common.fused_sac.update``).

Usage::

    python benchmarks/profile_update.py --reps 5 --steps 100 [--profile]

One process, 1 torch thread. SAC at the paper's settings (2 x 256, batch 256, ent_coef auto) on
PushingMass-v0's spaces, replay buffer filled with 20k random-policy transitions. Variants are
interleaved rep by rep so the ratios are measured under the same machine load. ``--profile``
prints a torch.profiler op table for each variant.

Two variants are experiments the package does not use (kept so that the negative results can be
rerun): ``compiled`` (the four loss computations of the fused update through ``torch.compile``,
inductor, ``fallback_random`` so that it draws the same noise) and ``fused_bf16`` (the fused update
under CPU autocast to bfloat16, reduced precision).
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC

import sb3_causaldyna_envs  # noqa: F401
from sb3_causaldyna.common.fused_sac import fused_sac_train, set_optimizer_impl


def make_model(env_id: str, fill: int, seed: int = 0) -> SAC:
    env = gym.make(env_id)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=1e-4,
        batch_size=256,
        buffer_size=100_000,
        policy_kwargs={"net_arch": [256, 256]},
        seed=seed,
        device="cpu",
    )
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(fill):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, r, term, trunc, info = env.step(a)
        model.replay_buffer.add(obs[None], nxt[None], a[None], np.array([r]), np.array([term]), [info])
        obs = env.reset()[0] if term or trunc else nxt
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, [""]))
    return model


def compiled_trainer(m: SAC):
    """The fused update's losses compiled with torch.compile (an experiment: see the module docstring)."""
    import torch._inductor.config as inductor_config
    from torch.nn import functional as F

    from sb3_causaldyna.common.fused_sac import sample_batches

    inductor_config.fallback_random = True
    actor, critic, critic_target = m.actor, m.critic, m.critic_target

    def policy(obs):
        actions, log_prob = actor.action_log_prob(obs)
        return actions, log_prob.reshape(-1, 1)

    def target(next_obs, rewards, dones, ent_coef):
        next_actions, next_log_prob = actor.action_log_prob(next_obs)
        q, _ = th.min(th.cat(critic_target(next_obs, next_actions), 1), 1, keepdim=True)
        return rewards + (1 - dones) * m.gamma * (q - ent_coef * next_log_prob.reshape(-1, 1))

    def critic_loss(obs, actions, target_q):
        return 0.5 * sum(F.mse_loss(q, target_q) for q in critic(obs, actions))

    def actor_loss(obs, actions_pi, log_prob, ent_coef):
        q, _ = th.min(th.cat(critic(obs, actions_pi), 1), 1, keepdim=True)
        return (ent_coef * log_prob - q).mean()

    policy, target, critic_loss, actor_loss = (th.compile(f, dynamic=False) for f in (policy, target, critic_loss, actor_loss))
    critic_params, target_params = list(critic.parameters()), list(critic_target.parameters())

    def train(n):
        for data in sample_batches(m.replay_buffer, n, 256):
            actions_pi, log_prob = policy(data.observations)
            ent_coef = th.exp(m.log_ent_coef.detach())
            ent_loss = -(m.log_ent_coef * (log_prob + m.target_entropy).detach()).mean()
            m.ent_coef_optimizer.zero_grad()
            ent_loss.backward()
            m.ent_coef_optimizer.step()
            with th.no_grad():
                target_q = target(data.next_observations, data.rewards, data.dones, ent_coef)
            loss = critic_loss(data.observations, data.actions, target_q)
            critic.optimizer.zero_grad()
            loss.backward()
            critic.optimizer.step()
            for p in critic_params:
                p.requires_grad_(False)
            loss = actor_loss(data.observations, actions_pi, log_prob, ent_coef)
            actor.optimizer.zero_grad()
            loss.backward()
            for p in critic_params:
                p.requires_grad_(True)
            actor.optimizer.step()
            with th.no_grad():
                th._foreach_mul_(target_params, 1 - m.tau)
                th._foreach_add_(target_params, critic_params, alpha=m.tau)

    return train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="PushingMass-v0")
    ap.add_argument("--fill", type=int, default=20_000)
    ap.add_argument("--steps", type=int, default=100, help="gradient steps per timed rep")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument(
        "--variants",
        default="sb3,fused,fused_foreach,fused_fused",
        help="comma-separated; also: compiled, fused_bf16 (experiments, see above)",
    )
    args = ap.parse_args()
    th.set_num_threads(1)
    base = make_model(args.env, args.fill)

    def runner(name):
        m = copy.deepcopy(base)
        m.set_logger(base.logger)
        if name == "sb3":
            return m, lambda n: SAC.train(m, n, 256)
        opts = [m.actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer]
        impl = {"fused": "default", "fused_foreach": "foreach"}.get(name, "fused")
        set_optimizer_impl(opts, impl)
        if name == "compiled":
            return m, compiled_trainer(m)
        if name == "fused_bf16":

            def bf16_train(n):
                with th.autocast("cpu", dtype=th.bfloat16):
                    fused_sac_train(m, n, 256)

            return m, bf16_train
        return m, lambda n: fused_sac_train(m, n, 256)

    variants = args.variants.split(",")
    runs = {v: runner(v) for v in variants}
    for _, fn in runs.values():
        fn(20)  # warm-up
    times = {v: [] for v in variants}
    for _ in range(args.reps):
        for v in variants:
            t = time.perf_counter()
            runs[v][1](args.steps)
            times[v].append((time.perf_counter() - t) / args.steps * 1e3)
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    out = {
        v: {
            "ms_per_step_median": float(np.median(t)),
            "ms_per_step_min": float(np.min(t)),
            "ms_per_step_all": [round(x, 2) for x in t],
        }
        for v, t in times.items()
    }
    ref = out["sb3"]["ms_per_step_median"] if "sb3" in out else None
    for v in variants:
        if ref:
            out[v]["speedup_vs_sb3"] = round(ref / out[v]["ms_per_step_median"], 3)
    print(json.dumps({"loadavg": load, "results": out}, indent=1))
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for v in variants:
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                runs[v][1](args.steps)
            print(f"=== {v} ({args.steps} steps)")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))


if __name__ == "__main__":
    main()
