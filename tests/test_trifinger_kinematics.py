"""The torch forward kinematics of the TriFinger against PyBullet and against the env's observations."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
import torch as th

import sb3_causaldyna_envs  # noqa: F401  (registers the ids)
from sb3_causaldyna_envs.trifinger.kinematics import fingertip_positions, fingertip_positions_torch
from sb3_causaldyna_envs.trifinger.robot import JOINT_TARGET_HIGH, JOINT_TARGET_LOW, REST_POSE
from sb3_causaldyna_envs.trifinger.tasks import TriFingerTaskEnv

#: The devices the torch FK is checked on (CUDA where there is one).
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device"))]


@pytest.fixture(scope="module")
def env():
    env = gym.make("PushingMass-v0").unwrapped
    env.reset(seed=0)
    yield env
    env.close()


def joint_limits(env: TriFingerTaskEnv) -> tuple[np.ndarray, np.ndarray]:
    """The URDF joint limits as PyBullet loaded them, ``([9], [9])`` in observation order."""
    robot = env.robot
    infos = [p.getJointInfo(robot.body, j, physicsClientId=robot.client) for j in robot.joint_indices]
    return np.array([info[8] for info in infos]), np.array([info[9] for info in infos])


def configurations(env: TriFingerTaskEnv, n_random: int = 256) -> np.ndarray:
    """The rest pose, every per-finger combination of joint limits (one finger's corner tiled to all
    three and also the fingers at different corners), the action bounds, and ``n_random`` uniform
    draws within the limits, ``[n, 9]``."""
    low, high = joint_limits(env)
    corners = [np.where(np.array(bits, dtype=bool), high, low) for bits in itertools.product((0, 1), repeat=9)]
    rng = np.random.default_rng(12345)
    picked = [corners[i] for i in rng.choice(len(corners), size=32, replace=False)]
    tiled = [np.where(np.tile(bits, 3).astype(bool), high, low) for bits in itertools.product((0, 1), repeat=3)]
    special = [REST_POSE, np.zeros(9), JOINT_TARGET_LOW, JOINT_TARGET_HIGH, *tiled, *picked]
    return np.concatenate([np.stack(special), rng.uniform(low, high, size=(n_random, 9))])


def test_matches_pybullet_fingertips(env):
    """Float64 FK equals the robot's PyBullet fingertip frames at >= 200 poses (joint states reset, no stepping)."""
    robot = env.robot
    qs = configurations(env)
    assert len(qs) >= 200
    expected = np.empty_like(qs)
    for i, q in enumerate(qs):
        for j, v in zip(robot.joint_indices, q, strict=True):
            p.resetJointState(robot.body, j, float(v), physicsClientId=robot.client)
        expected[i] = robot.fingertip_positions()
    actual = fingertip_positions(qs)
    assert actual.dtype == np.float64 and actual.shape == qs.shape
    np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-6)
    # One call per pose gives the same as the batch.
    np.testing.assert_allclose(fingertip_positions(qs[0]), actual[0], rtol=0, atol=1e-15)
    robot.reset()


@pytest.mark.parametrize("normalize", [True, False])
def test_observed_fingertips_are_the_fk_of_observed_joints(normalize):
    """After real env steps, the observation's fingertip entries (mapped back to metres) are the FK of
    its joint entries."""
    env = gym.make("PushingMass-v0", normalize_observations=normalize).unwrapped
    try:
        obs, _ = env.reset(seed=1)
        env.action_space.seed(1)
        observations = [obs]
        for _ in range(15):
            obs, *_ = env.step(env.action_space.sample())
            observations.append(obs)
        layout = env.observation_layout
        physical = layout.to_physical(np.stack(observations))
        joints = physical[:, layout.slice("joint_positions")]
        tips = physical[:, layout.slice("fingertip_positions")]
        np.testing.assert_allclose(fingertip_positions(joints), tips, rtol=0, atol=1e-5)
        # The poses moved away from the rest pose, so this compares more than one configuration.
        assert np.abs(joints - REST_POSE).max() > 0.1
    finally:
        env.close()


@pytest.mark.parametrize("device", DEVICES)
def test_float32_batch(env, device):
    """A float32 batch of any leading shape keeps its dtype and device and agrees with float64."""
    qs = configurations(env, n_random=200)[:200].reshape(4, 50, 9)
    reference = fingertip_positions(qs)
    q32 = th.as_tensor(qs, dtype=th.float32, device=device)
    tips = fingertip_positions_torch(q32)
    assert tips.dtype == th.float32 and tips.device == q32.device and tips.shape == (4, 50, 9)
    np.testing.assert_allclose(tips.cpu().numpy(), reference, rtol=0, atol=2e-6)


def test_gradients_are_finite_and_exact(env):
    """Gradients exist and are finite everywhere, also at the limits and straight fingers, and match
    finite differences (float64 gradcheck)."""
    qs = configurations(env, n_random=64)
    q = th.as_tensor(qs, dtype=th.float64).requires_grad_(True)
    tips = fingertip_positions_torch(q)
    (grad,) = th.autograd.grad(tips.square().sum() + tips.sum(), q)
    assert th.isfinite(grad).all() and grad.abs().sum() > 0
    q32 = th.as_tensor(qs, dtype=th.float32).requires_grad_(True)
    fingertip_positions_torch(q32).sum().backward()
    assert q32.grad is not None and th.isfinite(q32.grad).all()
    assert th.autograd.gradcheck(fingertip_positions_torch, (q[:8].detach().clone().requires_grad_(True),))


def test_rejects_bad_input():
    with pytest.raises(ValueError, match="last dimension must be 9"):
        fingertip_positions_torch(th.zeros(3, 8))
    with pytest.raises(TypeError, match="floating dtype"):
        fingertip_positions_torch(th.zeros(9, dtype=th.int64))
