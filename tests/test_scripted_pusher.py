"""``benchmarks/scripted_pusher.py``: the scripted pusher gets the block onto the goal, and ``collect`` is consistent."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from benchmark_scripts import load_benchmark

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)


@pytest.fixture(scope="module")
def script():
    return load_benchmark("scripted_pusher")


def _block_goal_distance(env: gym.Env, obs: np.ndarray) -> float:
    """Block-goal distance (m) in the floor plane of one observation."""
    layout = env.unwrapped.observation_layout
    x = layout.to_physical(obs[None])[0]
    return float(np.linalg.norm(x[layout.slice("goal_position")][:2] - x[layout.slice("object_position")][:2]))


def test_one_noise_free_episode_puts_the_block_on_the_goal(script):
    env = gym.make("PushingMass-v0", skip_frame=10)
    try:
        policy = script.ScriptedPusher(env)
        obs, _ = env.reset(seed=0, options={"mass": 0.03})
        start = _block_goal_distance(env, obs)
        done, info, actions = False, {}, []
        while not done:
            action = policy(obs)
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        end = _block_goal_distance(env, obs)
    finally:
        env.close()
    actions = np.asarray(actions)
    assert actions.dtype == np.float32 and actions.shape == (250, 9)
    assert np.all(np.abs(actions) <= 1.0)
    # Measured: the block starts 0.16 m from the goal and ends within ~1 cm of it (episode FSR 0.91-1.0 at
    # masses 0.015-0.1 kg without noise); the margins leave room for small changes of the simulation.
    assert start == pytest.approx(0.16, abs=1e-6)
    assert start - end > 0.12, f"the block moved only {start - end:.3f} m toward the goal"
    assert end < 0.03
    assert info["episode_fractional_success"] > 0.5


def test_the_policy_reads_normalised_and_si_observations_alike(script):
    actions = []
    for normalize in (True, False):
        env = gym.make("PushingMass-v0", normalize_observations=normalize)
        try:
            policy = script.ScriptedPusher(env)
            obs, _ = env.reset(seed=0, options={"mass": 0.05})
            for _ in range(5):
                action = policy(obs)
                obs, *_ = env.step(action)
            actions.append(action)
        finally:
            env.close()
    # Only float32 rounding of the observations differs.
    np.testing.assert_allclose(actions[0], actions[1], atol=1e-3)


def test_collect_returns_consistent_arrays_and_is_deterministic(script):
    kwargs = {
        "masses": (0.02, 0.1),
        "episodes_per_mass": 1,
        "action_noise": 0.1,
        "seed": 3,
        "env_kwargs": {"episode_seconds": 0.6},
    }
    data = script.collect(**kwargs)
    n = 2 * 15  # 2 episodes of 0.6 s at 25 Hz
    assert data["obs"].shape == data["next_obs"].shape == (n, 53)
    assert data["actions"].shape == (n, 9) and data["actions"].dtype == np.float32
    assert np.all(np.abs(data["actions"]) <= 1.0)
    for key in ("rewards", "mass", "episode"):
        assert data[key].shape == (n,)
    assert data["episode"].tolist() == [0] * 15 + [1] * 15
    assert data["mass"].tolist() == [0.02] * 15 + [0.1] * 15
    assert data["episode_mass"].tolist() == [0.02, 0.1]
    assert data["episode_fractional_success"].shape == (2,)
    # Transitions chain within an episode, and the observations are the env's default (normalised) ones.
    same_episode = data["episode"][1:] == data["episode"][:-1]
    np.testing.assert_array_equal(data["obs"][1:][same_episode], data["next_obs"][:-1][same_episode])
    env = gym.make("PushingMass-v0")
    layout = env.unwrapped.observation_layout
    env.close()
    np.testing.assert_allclose(layout.to_physical(data["obs"])[:, layout.index("mass")], data["mass"], atol=1e-6)
    # A function of its arguments: the same data again.
    again = script.collect(**kwargs)
    for key, value in data.items():
        np.testing.assert_array_equal(value, again[key])
