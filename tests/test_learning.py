"""Policies must actually improve: a short learn() on the fast property env (PuckMass-v0), where the
mass scales the push, lifts the return and the fractional success far above a random policy's, for
CausalDyna as for SAC and MBPO."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.evaluation import episode_fractional_success

th.set_num_threads(1)

COMMON = dict(learning_starts=500, gradient_steps=1, batch_size=256, learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64]))
MODEL = dict(model_kwargs=dict(ensemble_size=5, n_elites=3, net_arch=(64, 64, 64)), rollout_length=5, model_train_freq=250)
STEPS = 3000


def evaluate(policy, masses=(0.5, 1.0, 1.5), episodes=4):
    """Mean return and mean episode FSR (last 20 steps) over the training mass range."""
    env = gym.make("PuckMass-v0")
    returns, scores = [], []
    for mass in masses:
        for ep in range(episodes):
            obs, _ = env.reset(seed=100 + ep, options={"mass": mass})
            total, successes, done = 0.0, [], False
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy(obs))
                total += reward
                successes.append(info["fractional_success"])
                done = terminated or truncated
            returns.append(total)
            scores.append(episode_fractional_success(successes))
    return float(np.mean(returns)), float(np.mean(scores))


@pytest.fixture(scope="module")
def random_baseline():
    space = gym.make("PuckMass-v0").action_space
    space.seed(0)
    return evaluate(lambda obs: space.sample())


@pytest.mark.parametrize("cls", [CausalDyna, MBPO, SAC])
def test_short_training_improves_return_and_success(cls, random_baseline):
    kwargs = COMMON if cls is SAC else {**COMMON, **MODEL}
    # an env object: the settings below are the test's, not the task's (SAC takes the id either way)
    model = cls("MlpPolicy", gym.make("PuckMass-v0"), seed=0, **kwargs)
    model.learn(STEPS)
    ret, fsr = evaluate(lambda obs: model.predict(obs, deterministic=True)[0])
    random_ret, random_fsr = random_baseline
    assert ret > random_ret + 10.0, (ret, random_ret)
    assert fsr > 0.3 and fsr > random_fsr + 0.25, (fsr, random_fsr)
    if cls is not SAC:
        assert model.n_model_fits >= (STEPS - 500) // 250
        assert model.model_stats["holdout_mse"] < 0.5
