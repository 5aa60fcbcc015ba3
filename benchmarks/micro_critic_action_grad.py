"""Negative result: a critic forward whose backward computes only the action part of the input gradient.

Usage::

    python benchmarks/micro_critic_action_grad.py

In the actor loss, SAC needs the critics' gradient with respect to the actions only, but autograd
computes the whole first-layer input gradient (observation columns too: 2 x 256 x 256 x 53 x 2 =
14 MFLOP per update at PushingMass-v0's sizes). The variant splits each critic's first layer into an
observation part (no autograd) and an action part. One process, 1 torch thread, SB3 SAC critics
(2 x 256, batch 256, 53 + 9 inputs); prints the largest differences and ms per forward + backward of
both critics, three rounds. Measured here: 1.86-1.93 ms (SB3's forward) vs 1.91-1.97 ms (split): no gain.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC


class _Spaces(gym.Env):
    observation_space = spaces.Box(-5, 5, (53,), np.float32)
    action_space = spaces.Box(-1, 1, (9,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(53, np.float32), {}

    def step(self, action):
        return np.zeros(53, np.float32), 0.0, False, False, {}


def main() -> None:
    th.set_num_threads(1)
    critic = SAC("MlpPolicy", _Spaces(), policy_kwargs={"net_arch": [256, 256]}, device="cpu", seed=0).critic
    for p in critic.parameters():
        p.requires_grad_(False)
    obs = th.randn(256, 53)

    def sb3(actions):
        return th.cat(critic(obs, actions), dim=1)

    def split(actions):
        features = critic.extract_features(obs, critic.features_extractor)
        k = features.shape[1]
        out = []
        for q_net in critic.q_networks:
            first = q_net[0]
            h = th.addmm(th.addmm(first.bias, features, first.weight[:, :k].t()), actions, first.weight[:, k:].t())
            out.append(q_net[1:](h))
        return th.cat(out, dim=1)

    actions = th.randn(256, 9).tanh().requires_grad_(True)

    def grad(fn):
        return th.autograd.grad(fn(actions).min(1).values.sum(), actions)[0]

    print("max |grad difference|", float((grad(sb3) - grad(split)).abs().max()))

    def ms(fn, n=300):
        for _ in range(20):
            grad(fn)
        start = time.perf_counter()
        for _ in range(n):
            grad(fn)
        return (time.perf_counter() - start) / n * 1e3

    for _ in range(3):
        print(f"SB3 critic forward + action gradient {ms(sb3):.3f} ms, split first layer {ms(split):.3f} ms")


if __name__ == "__main__":
    main()
