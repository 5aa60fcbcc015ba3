"""Tests of the PyBullet TriFinger tasks (PushingMass, PickingMass, PushingFriction)."""

from __future__ import annotations

import math
import re
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest

import sb3_causaldyna_envs  # noqa: F401  (registers the ids)
from sb3_causaldyna_envs.trifinger import rewards
from sb3_causaldyna_envs.trifinger.robot import JOINT_TARGET_HIGH, JOINT_TARGET_LOW, REST_POSE, denormalise_action, pd_torque
from sb3_causaldyna_envs.trifinger.tasks import PickingMassEnv, PushingFrictionEnv, PushingMassEnv, TriFingerTaskEnv

IDS = ["PushingMass-v0", "PickingMass-v0", "PushingFriction-v0"]
LAYOUT = TriFingerTaskEnv.observation_layout
S = LAYOUT.slices


def make(env_id: str = "PushingMass-v0", **kwargs) -> TriFingerTaskEnv:
    """An env observed in SI units unless ``normalize_observations`` is given (most tests check physics)."""
    kwargs.setdefault("normalize_observations", False)
    return gym.make(env_id, **kwargs).unwrapped


def normalised(q: np.ndarray) -> np.ndarray:
    """Joint-position targets (rad) to the normalised action."""
    return (2 * (q - JOINT_TARGET_LOW) / (JOINT_TARGET_HIGH - JOINT_TARGET_LOW) - 1).astype(np.float32)


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_env_checkers(env_id):
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # unbounded SI observations, on purpose
        env = make(env_id, render_mode="rgb_array")
        gym_check_env(env)
        env.close()
        env = make(env_id)
        sb3_check_env(env)
        env.close()


def test_layout_and_initial_state():
    env = make("PushingMass-v0")
    assert LAYOUT.names == (
        "time_left",
        "joint_positions",
        "joint_velocities",
        "fingertip_positions",
        "object_position",
        "object_orientation",
        "object_linear_velocity",
        "object_angular_velocity",
        "object_size",
        "mass",
        "friction",
        "goal_position",
        "goal_orientation",
    )
    assert LAYOUT.size == 53 == env.observation_space.shape[0]
    assert LAYOUT.constant == {"object_size", "mass", "friction", "goal_position", "goal_orientation"}
    assert LAYOUT.properties == ("mass", "friction")
    assert env.action_space.shape == (9,) and env.action_space.dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32
    assert obs[S["time_left"]][0] == pytest.approx(10.0)
    np.testing.assert_allclose(obs[S["joint_positions"]], REST_POSE, atol=1e-6)
    np.testing.assert_allclose(obs[S["object_position"]], [0, -0.08, 0.0325], atol=1e-6)
    np.testing.assert_allclose(obs[S["object_size"]], 0.065, atol=1e-7)
    # Fingertips at rest hover 5.6 cm above the floor, as in CausalWorld.
    np.testing.assert_allclose(obs[S["fingertip_positions"]].reshape(3, 3)[:, 2], 0.056, atol=2e-3)
    assert set(info) == {"fractional_success", "mass", "friction"}
    assert env.episode_steps == 250
    assert make("PushingMass-v0", skip_frame=3).episode_steps == 833


@pytest.mark.parametrize("normalize,skip", [(True, 10), (False, 3)])
def test_the_clock_is_declared_in_observed_units(normalize, skip):
    env = make("PushingMass-v0", normalize_observations=normalize, skip_frame=skip, episode_seconds=0.6)
    ((name, (step, end)),) = env.observation_layout.clocks
    i = env.observation_layout.index(name)
    obs, _ = env.reset(seed=0)
    for _ in range(env.episode_steps):
        nxt, _, _, truncated, _ = env.step(env.action_space.sample())
        assert nxt[i] == pytest.approx(obs[i] + step, abs=1e-6)
        assert truncated == bool(abs(nxt[i] - end) < abs(step) / 2)
        obs = nxt


def test_constant_fields_stay_constant_and_time_runs_out():
    env = make("PickingMass-v0", skip_frame=3, episode_seconds=0.12)
    obs, _ = env.reset(seed=1)
    mask = LAYOUT.constant_mask
    first = obs.copy()
    for t in range(1, 11):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[mask], first[mask])
        assert obs[0] == pytest.approx(0.12 - 0.012 * t, abs=1e-6)
        assert terminated is False
        assert truncated is (t == 10)


def test_same_seed_same_trajectory():
    def rollout(env: TriFingerTaskEnv, seed: int) -> np.ndarray:
        obs, _ = env.reset(seed=seed)
        actions = np.random.default_rng(seed).uniform(-1, 1, (30, 9)).astype(np.float32)
        return np.array([obs] + [env.step(a)[0] for a in actions])

    a, b = make(), make()
    first = rollout(a, 7)
    rollout(a, 8)  # history in the same client must not leak into the next episode
    np.testing.assert_array_equal(first, rollout(a, 7))
    np.testing.assert_array_equal(first, rollout(b, 7))
    assert not np.array_equal(first, rollout(b, 9))


@pytest.mark.parametrize("env_id", ["PushingMass-v0", "PickingMass-v0"])
@pytest.mark.parametrize("before", ["two steps", "an untouched block"])
def test_an_episode_does_not_depend_on_the_one_before(env_id, before):
    """Bullet keeps each touching pair's contact impulses to warm-start the next step, and moving a body keeps them:
    a block put back where the last episode left it started warm and settled otherwise (a whole episode differed,
    by up to 1.4 in observed units after 20 steps). Episodes that had moved the block never showed it."""
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 9)).astype(np.float32)

    def rollout(env: TriFingerTaskEnv) -> np.ndarray:
        obs, _ = env.reset(seed=3)
        return np.array([obs] + [env.step(a)[0] for a in actions])

    fresh = rollout(make(env_id))
    env = make(env_id)
    env.reset(seed=5)
    for a in actions[:2] if before == "two steps" else np.zeros((250, 9), np.float32):
        env.step(a)
    np.testing.assert_array_equal(rollout(env), fresh)
    np.testing.assert_array_equal(rollout(env), fresh)


def test_goal_sampling():
    # CausalWorld's default tasks: one fixed goal.
    push, pick = make("PushingMass-v0"), make("PickingMass-v0")
    for seed in range(3):
        obs, _ = push.reset(seed=seed)
        np.testing.assert_allclose(obs[S["object_position"]], [0, -0.08, 0.0325], atol=1e-6)
        np.testing.assert_allclose(obs[S["goal_position"]], [0, 0.08, 0.0325], atol=1e-7)
        obs, _ = pick.reset(seed=seed)
        np.testing.assert_allclose(obs[S["object_position"]], [0, 0, 0.0325], atol=1e-6)
        np.testing.assert_allclose(obs[S["goal_position"]], [0, 0, 0.15], atol=1e-7)
    # Goal spaces A and B: a new goal every episode.
    radii = {"space_a": (0.0, 0.11), "space_b": (0.11, 0.15)}
    heights = {"space_a": (0.08, 0.20), "space_b": (0.20, 0.25)}
    for space in ("space_a", "space_b"):
        push, pick = make("PushingMass-v0", goal_distribution=space), make("PickingMass-v0", goal_distribution=space)
        r, z = [], []
        for seed in range(40):
            obs, _ = push.reset(seed=seed)
            goal = obs[S["goal_position"]]
            r.append(np.hypot(goal[0], goal[1]))
            assert goal[2] == pytest.approx(0.0325)
            np.testing.assert_array_equal(obs[S["goal_orientation"]], [0, 0, 0, 1])
            obs, _ = pick.reset(seed=seed)
            goal = obs[S["goal_position"]]
            assert goal[0] == goal[1] == 0
            z.append(goal[2])
            np.testing.assert_allclose(obs[S["object_position"]], [0, 0, 0.0325], atol=1e-6)
        lo, hi = radii[space]
        assert lo - 1e-6 <= min(r) and max(r) <= hi + 1e-6 and np.std(r) > (hi - lo) / 6
        lo, hi = heights[space]
        assert lo - 1e-6 <= min(z) and max(z) <= hi + 1e-6 and np.std(z) > (hi - lo) / 6
    yawed = make("PushingMass-v0", goal_yaw_range=0.5)
    yaws = [
        2 * math.atan2(yawed.reset(seed=s)[0][S["goal_orientation"]][2], yawed.reset(seed=s)[0][S["goal_orientation"]][3])
        for s in range(20)
    ]
    assert max(np.abs(yaws)) <= 0.5 + 1e-6 and np.std(yaws) > 0.1
    with pytest.raises(ValueError, match=r"goal_distribution='space_c': allowed are \['fixed', 'space_a', 'space_b'\]"):
        make("PushingMass-v0", goal_distribution="space_c")


def test_normalised_observations_follow_the_layouts_map():
    si, normed = make("PushingMass-v0"), make("PushingMass-v0", normalize_observations=True)
    assert normed.normalize_observations and not si.observation_layout.normalized
    layout = normed.observation_layout
    assert layout.names == LAYOUT.names and layout.normalized
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 9)).astype(np.float32)
    a, _ = si.reset(seed=4)
    b, _ = normed.reset(seed=4)
    for action in actions:
        # Same physics: the normalised observation is the SI one through the layout's map, and back.
        np.testing.assert_allclose(layout.to_observation(a), b, atol=2e-6)
        np.testing.assert_allclose(layout.to_physical(b), a, atol=2e-6)
        # fixed bounds put every entry but the velocities (which spike on impacts, unclipped as in CausalWorld) in [-1, 1]
        still = ~np.isin(np.arange(LAYOUT.size), np.r_[S["object_linear_velocity"], S["object_angular_velocity"]])
        assert np.abs(b[still]).max() <= 1.0
        a, ra, *_ = si.step(action)
        b, rb, *_ = normed.step(action)
        # the reward is computed on physical values (float32 rounding of a normalised position: ~1e-8 m, 1e-6 reward)
        assert ra == pytest.approx(rb, rel=1e-4, abs=2e-6)
    # CausalWorld's bounds: time left [0, 10] s -> [-1, 1]; mass [0, 0.1] kg; friction [0.3, 0.8].
    obs, _ = normed.reset(seed=0, options={"mass": 0.025})
    assert obs[S["time_left"]][0] == pytest.approx(1.0)
    assert obs[S["mass"]][0] == pytest.approx(-0.5) and obs[S["friction"]][0] == pytest.approx(-0.2)
    np.testing.assert_allclose(layout.property_from_observation("mass", obs[S["mass"]]), 0.025, rtol=1e-6)
    # Every property write goes through the map: bit for bit what the env observes.
    for mass in (0.002, 0.0371, 0.1):
        obs, _ = normed.reset(options={"mass": mass})
        assert obs[S["mass"]][0] == np.float32(layout.property_to_observation("mass", mass))
        assert si.reset(options={"mass": mass})[0][S["mass"]][0] == np.float32(mass)
    # The training range of the mass is visible: U[0.015, 0.045] kg spans 0.6 of the [-1, 1] scale.
    masses = [normed.reset(seed=s)[0][S["mass"]][0] for s in range(200)]
    assert -0.7 - 1e-6 <= min(masses) < -0.6 and -0.2 < max(masses) <= -0.1 + 1e-6
    with pytest.raises(ValueError, match=r"normalize_observations='yes': must be True or False"):
        make("PushingMass-v0", normalize_observations="yes")
    assert gym.make("PushingMass-v0").unwrapped.normalize_observations  # on by default, as in CausalWorld


def test_episode_end_info_success_and_reward_terms():
    env = make("PushingMass-v0", episode_seconds=1.2, normalize_observations=True)
    for place_on_goal in (False, True):
        obs, _ = env.reset(seed=0)
        if place_on_goal:  # the block sits on the goal: every step is a success
            p.resetBasePositionAndOrientation(env.arena.block, [0, 0.08, 0.0325], [0, 0, 0, 1], physicsClientId=env._client)
        successes, total = [], 0.0
        action = normalised(REST_POSE)
        for t in range(30):
            obs, reward, terminated, truncated, info = env.step(action)
            successes.append(info["fractional_success"])
            total += reward
            assert truncated is (t == 29)
            if not truncated:
                assert "is_success" not in info and "episode_fractional_success" not in info
        assert info["is_success"] is place_on_goal
        assert info["episode_fractional_success"] == pytest.approx(np.mean(successes[-20:]))
        terms = info["episode_reward_terms"]
        # the weighted terms with a non-zero weight (pushing's orientation term has weight 0), summing to the return
        assert set(terms) == {"tip_approach", "goal_approach", "fractional_success"}
        assert sum(terms.values()) == pytest.approx(total, rel=1e-9, abs=1e-12)
        assert terms["fractional_success"] == pytest.approx(sum(successes) * env.dt)
    puck = gym.make("PuckMass-v0", episode_steps=25)
    puck.reset(seed=0)
    for _ in range(25):
        *_, truncated, info = puck.step(np.zeros(2, np.float32))
    assert truncated and isinstance(info["is_success"], bool) and 0.0 <= info["episode_fractional_success"] <= 1.0


# ------------------------------------------------------------------------------------------------
def test_choice_preset_frequencies():
    env = make("PushingMassUnbalanced-v0")
    env.reset(seed=0)
    n = 2000
    masses = np.array([env.reset()[0][S["mass"]][0] for _ in range(n)])
    for value, prob in zip((0.002, 0.01, 0.05), (0.05, 0.9, 0.05), strict=True):
        freq = np.mean(np.isclose(masses, value))
        assert abs(freq - prob) < 4 * math.sqrt(prob * (1 - prob) / n), (value, freq)
    assert env.test_distributions["mass"].values == (0.002, 0.05)
    assert env.evaluation_values["mass"] == (0.002, 0.01, 0.05)

    friction = make("PushingFrictionUnbalanced-v0")
    friction.reset(seed=1)
    values = np.array([friction.reset()[0][S["friction"]][0] for _ in range(1000)])
    assert abs(np.mean(np.isclose(values, 0.55)) - 0.9) < 0.04
    assert friction.properties["mass"] == 0.02  # the other property keeps its default


def test_ood_presets():
    env = make("PickingMass-v0")
    env.reset(seed=0)
    masses = np.array([env.reset()[0][S["mass"]][0] for _ in range(500)])
    assert masses.min() >= 0.015 - 1e-7 and masses.max() <= 0.045 + 1e-7 and abs(masses.mean() - 0.03) < 0.002
    assert env.test_distributions["mass"].support == (0.045, 0.1)
    np.testing.assert_allclose(env.evaluation_values["mass"], np.arange(1, 11) * 0.01)
    fr = make("PushingFriction-v0")
    assert fr.property_distributions["friction"].support == (0.3, 0.6)
    assert fr.test_distributions["friction"].support == (0.6, 0.8)
    np.testing.assert_allclose(fr.evaluation_values["friction"], np.arange(0.3, 0.8001, 0.05))


def test_observed_property_equals_simulated():
    env = make("PushingFriction-v0", mass={"low": 0.01, "high": 0.1})
    c = env._client
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        mass = p.getDynamicsInfo(env.arena.block, -1, physicsClientId=c)[0]
        mu = (
            p.getDynamicsInfo(env.arena.block, -1, physicsClientId=c)[1]
            * p.getDynamicsInfo(env.arena.floor, -1, physicsClientId=c)[1]
        )
        assert obs[S["mass"]][0] == pytest.approx(mass, rel=1e-6) and info["mass"] == mass
        assert obs[S["friction"]][0] == pytest.approx(mu, rel=1e-6) and info["friction"] == pytest.approx(mu)
    # Per-episode override, then back to the distribution.
    obs, info = env.reset(options={"mass": 0.08, "friction": 0.7})
    assert p.getDynamicsInfo(env.arena.block, -1, physicsClientId=c)[0] == 0.08 and info["friction"] == 0.7
    assert obs[S["mass"]][0] == pytest.approx(0.08)
    assert env.reset()[1]["mass"] != 0.08
    fixed = make("PickingMass-v0", mass=0.05)
    assert all(fixed.reset(seed=s)[1]["mass"] == 0.05 for s in range(3))


def _strike(env: TriFingerTaskEnv, **options) -> float:
    """A fixed, fast swing of finger 0 that hits the pushing block from +y; block travel (m)."""
    obs, _ = env.reset(seed=0, options=options)
    start, end = REST_POSE.copy(), REST_POSE.copy()
    start[:3] = [-0.2, 0.3, -0.9]  # tip just behind the block's +y face, 3.8 cm up
    end[:3] = [-0.2, -0.2, -1.2]
    for _ in range(15):
        obs, *_ = env.step(normalised(start))
    before = obs[S["object_position"]].copy()
    for k in range(3):
        obs, *_ = env.step(normalised(start + (end - start) * k / 2))
    for _ in range(15):
        obs, *_ = env.step(normalised(end))
    return float(np.linalg.norm((obs[S["object_position"]] - before)[:2]))


def test_physics_heavier_block_moves_less_and_friction_slows():
    env = make("PushingMass-v0")
    light, heavy = _strike(env, mass=0.01), _strike(env, mass=0.1)
    assert light > 0.05 and light - heavy > 0.01, (light, heavy)
    slippery, rough = _strike(env, friction=0.3), _strike(env, friction=0.8)
    assert slippery - rough > 0.015, (slippery, rough)


def test_pd_control_law():
    q, qd = np.full(9, 0.1), np.linspace(-2, 2, 9)
    target = denormalise_action(np.zeros(9))
    np.testing.assert_allclose(target, (JOINT_TARGET_LOW + JOINT_TARGET_HIGH) / 2)
    np.testing.assert_allclose(denormalise_action(np.full(9, 5.0)), JOINT_TARGET_HIGH)  # clipped
    tau = np.clip(np.tile([10, 10, 10], 3) * (target - q) - np.tile([0.1, 0.3, 0.001], 3) * qd, -0.36, 0.36)
    tau = np.clip(tau - np.tile([0.08, 0.08, 0.04], 3) * qd, -0.36, 0.36)
    np.testing.assert_allclose(pd_torque(target, q, qd), tau)


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "env_id,skip,normalize", [("PushingMass-v0", 10, True), ("PickingMass-v0", 10, False), ("PushingFriction-v0", 3, True)]
)
def test_step_reward_equals_batched_reward(env_id, skip, normalize):
    env = make(env_id, skip_frame=skip, normalize_observations=normalize, goal_distribution="space_a")
    obs, _ = env.reset(seed=3)
    env.action_space.seed(3)
    batch = {"obs": [], "action": [], "next_obs": [], "reward": [], "success": []}
    for _ in range(60):
        action = env.action_space.sample()
        next_obs, reward, _, _, info = env.step(action)
        for key, value in zip(batch, (obs, action, next_obs, reward, info["fractional_success"]), strict=True):
            batch[key].append(value)
        obs = next_obs
    b = {k: np.array(v) for k, v in batch.items()}
    np.testing.assert_array_equal(env.compute_transition_reward(b["obs"], b["action"], b["next_obs"]), b["reward"])
    np.testing.assert_allclose(env.fractional_success(b["next_obs"]), b["success"])
    assert np.std(b["reward"]) > 0


def test_reward_terms_by_hand():
    env = make("PushingMass-v0")
    obs, _ = env.reset(seed=0)
    obs[S["goal_position"]] = [0.2, -0.08, 0.0325]
    nxt = obs.copy()
    nxt[S["object_position"]] = obs[S["object_position"]] + [0.01, 0, 0]  # 1 cm towards the goal
    tips = obs[S["fingertip_positions"]].reshape(3, 3).astype(np.float64)
    d = lambda block: np.linalg.norm(tips - block)  # noqa: E731
    expected_tips = d(obs[S["object_position"]]) - d(nxt[S["object_position"]])
    terms = rewards.pushing_terms(obs[None].astype(np.float64), nxt[None].astype(np.float64), LAYOUT)[0]
    np.testing.assert_allclose(terms, [expected_tips, 0.01, 0], atol=1e-6)
    expected = (750 * expected_tips + 250 * 0.01) * 0.04
    assert env.compute_transition_reward(obs[None], None, nxt[None])[0] == pytest.approx(expected, rel=1e-4)
    weighted = make("PushingMass-v0", dense_reward_weights=(0, 1, 0), fractional_reward_weight=0)
    assert weighted.compute_transition_reward(obs[None], None, nxt[None])[0] == pytest.approx(0.01 * 0.04, rel=1e-4)

    pick = make("PickingMass-v0")
    obs, _ = pick.reset(seed=0)
    nxt = obs.copy()
    nxt[S["object_position"]] = obs[S["object_position"]] + [0, 0, 0.02]  # lifted 2 cm
    nxt[S["joint_velocities"]] = obs[S["joint_velocities"]] + 3.0
    terms = rewards.picking_terms(obs[None].astype(np.float64), nxt[None].astype(np.float64), LAYOUT)[0]
    gap = abs(obs[S["goal_position"]][2] - nxt[S["object_position"]][2])
    assert terms[0] == pytest.approx(0.02, abs=1e-6) and terms[1] == pytest.approx(-gap, abs=1e-6)
    assert terms[2] == pytest.approx(0, abs=1e-6) and terms[7] == pytest.approx(-9.0, rel=1e-6)
    # Rest-pose tips are far outside the block, so term 7 is minus the two smallest mean distances.
    far = np.abs(nxt[S["fingertip_positions"]].reshape(3, 3) - nxt[S["object_position"]])
    far[far < 0.065] = 0
    assert terms[6] == pytest.approx(-np.sort(far.mean(1))[:2].sum(), rel=1e-5)


@pytest.mark.parametrize("task", ["pushing", "picking"])
def test_zero_weight_terms_are_skipped_without_changing_the_reward(task):
    env = make("PushingMass-v0" if task == "pushing" else "PickingMass-v0")
    rng = np.random.default_rng(0)
    obs = np.stack([env.reset(seed=i)[0] for i in range(8)]).astype(np.float64)
    nxt = obs + rng.normal(0, 0.01, obs.shape)
    weights = np.asarray(rewards.DEFAULT_WEIGHTS[task])
    assert (weights == 0).any()
    all_terms = rewards.TERMS[task](obs, nxt, LAYOUT)
    skipped = rewards.TERMS[task](obs, nxt, LAYOUT, needed=tuple(weights != 0))
    # Terms with weight 0 are either skipped (0) or computed anyway (cheap by-products); at least one
    # costly term is skipped; every weighted term is unchanged.
    off = skipped[:, weights == 0]
    assert ((off == 0) | (off == all_terms[:, weights == 0])).all()
    assert ((off == 0) & (all_terms[:, weights == 0] != 0)).any()
    np.testing.assert_array_equal(skipped[:, weights != 0], all_terms[:, weights != 0])
    expected = (all_terms @ weights + 1.0 * rewards.fractional_success(nxt, LAYOUT)) * 0.04
    got = rewards.dense_reward(task, obs, nxt, LAYOUT, weights, 1.0, 0.04)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def _obs_with(object_position, goal_position=(0.0, 0.0, 0.0325), object_yaw=0.0, goal_yaw=0.0) -> np.ndarray:
    obs = np.zeros((1, LAYOUT.size))
    obs[0, S["object_size"]] = 0.065
    obs[0, S["object_position"]] = object_position
    obs[0, S["goal_position"]] = goal_position
    obs[0, S["object_orientation"]] = [0, 0, math.sin(object_yaw / 2), math.cos(object_yaw / 2)]
    obs[0, S["goal_orientation"]] = [0, 0, math.sin(goal_yaw / 2), math.cos(goal_yaw / 2)]
    return obs


def test_fractional_success_pinned():
    fs = lambda *a, **k: rewards.fractional_success(_obs_with(*a, **k), LAYOUT)[0]  # noqa: E731
    assert fs((0, 0, 0.0325)) == pytest.approx(1.0)
    assert fs((0.2, 0, 0.0325)) == 0.0
    assert fs((0.0325, 0, 0.0325)) == pytest.approx(0.5)  # half a block width along x
    assert fs((0.0325, 0.0325, 0.0325)) == pytest.approx(0.25)
    assert fs((0, 0, 0.0325 + 0.065 / 4)) == pytest.approx(0.75)
    # A 45-degree goal: an aligned block covers half of the goal's box; a turned block all of it.
    assert fs((0, 0, 0.0325), goal_yaw=math.pi / 4) == pytest.approx(0.5)
    assert fs((0, 0, 0.0325), object_yaw=math.pi / 4, goal_yaw=math.pi / 4) == pytest.approx(1.0)
    unrotated, size = np.array([0, 0, 0, 1.0]), np.full(3, 0.065)
    half_off = rewards.cuboid_overlap_fraction(np.array([0.0325, 0, 0]), unrotated, size, np.zeros(3), unrotated, size)
    assert half_off == pytest.approx(0.5)
    # And from the env: info holds the same value as the vectorised function.
    env = make("PushingMass-v0")
    obs, info = env.reset(seed=0)
    assert info["fractional_success"] == pytest.approx(env.fractional_success(obs[None])[0])


def test_aabb_matches_pybullet():
    env = make("PickingMass-v0")
    env.reset(seed=0)
    orn = p.getQuaternionFromEuler([0.3, -0.5, 1.1])
    p.resetBasePositionAndOrientation(env.arena.block, [0.01, 0.02, 0.1], orn, physicsClientId=env._client)
    lo, hi = np.array(p.getAABB(env.arena.block, physicsClientId=env._client))
    np.testing.assert_allclose(rewards.aabb_half_extents(np.array(orn), env.block_size), (hi - lo) / 2, atol=1e-6)


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"mass": 0.0}, r"mass=.*0\.0.*> 0"),
        ({"mass": -0.01}, r"mass=.*-0\.01.*> 0"),
        ({"friction": -0.1}, r"friction=.*-0\.1.*>= 0"),
        ({"mass": {"values": [0.01, 0.02], "probs": [0.5, 0.6]}}, r"mass=.*probs.*sum to 1"),
        ({"mass": {"low": 0.0, "high": 0.05}}, r"mass=.*0\.0.*> 0"),
        ({"colour": 1.0}, r"unknown property 'colour'.*allowed are \['friction', 'mass'\]"),
        ({"preset": "nope"}, r"preset='nope' is unknown; allowed are \['ood', 'unbalanced'\]"),
        ({"test_distributions": {"mass": -1.0}}, r"test_distributions\['mass'\]=.*-1\.0.*> 0"),
        ({"test_distributions": {"size": 1.0}}, r"test_distributions: unknown property 'size'"),
        ({"test_distributions": "env"}, r"test_distributions='env': expected a mapping property name -> distribution"),
        ({"skip_frame": 0}, r"skip_frame=0: must be an integer >= 1"),
        ({"episode_seconds": 0.0}, r"episode_seconds=0\.0: must be"),
        ({"dense_reward_weights": (1.0, 2.0)}, r"dense_reward_weights=\(1\.0, 2\.0\): .* needs 3"),
        ({"goal_yaw_range": -1.0}, r"goal_yaw_range=-1\.0: must be in \[0, pi\]"),
        ({"render_mode": "ansi"}, r"render_mode='ansi': allowed are None or 'rgb_array'"),
    ],
)
def test_bad_construction_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("PushingMass-v0", **kwargs)


def test_bad_reset_options_raise():
    env = make("PickingMass-v0")
    with pytest.raises(ValueError, match=r"options\['mass'\]=.*0.*> 0"):
        env.reset(options={"mass": 0})
    with pytest.raises(ValueError, match=r"options\['friction'\]=.*-1.*>= 0"):
        env.reset(options={"friction": -1})
    with pytest.raises(ValueError, match=r"reset\(options=...\): unknown property 'gravity'"):
        env.reset(options={"gravity": 9.81})
    with pytest.raises(ValueError, match=r"probs"):
        PushingMassEnv(mass={"values": [0.01], "probs": [2.0]})


@pytest.mark.parametrize("env_id", ["PushingMass-v0", "PuckMass-v0"])
def test_bad_actions_raise_instead_of_poisoning_the_episode(env_id):
    env = gym.make(env_id).unwrapped
    obs, _ = env.reset(seed=0)
    shape = env.action_space.shape
    bad = np.zeros(shape, np.float32)
    bad[1] = np.nan
    with pytest.raises(ValueError, match=r"action=.*entries \[1\] are not finite"):
        env.step(bad)
    bad[1] = np.inf
    with pytest.raises(ValueError, match=r"entries \[1\] are not finite"):
        env.step(bad)
    with pytest.raises(ValueError, match=rf"action=None: None, expected shape {re.escape(str(shape))}"):
        env.step(None)
    with pytest.raises(ValueError, match=rf"action=.*: shape \(1,\), expected shape {re.escape(str(shape))}"):
        env.step(np.ones(1))  # no silent broadcast
    # the episode is intact: a good action still gives finite values
    obs, reward, *_ = env.step(np.zeros(shape, np.float32))
    assert np.isfinite(obs).all() and np.isfinite(reward)


def test_bad_values_name_their_parameter():
    with pytest.raises(ValueError, match=r"^mass=nan: must be a finite number"):
        gym.make("PushingMass-v0", mass=float("nan"))
    # the env's test distributions and CausalDyna's M have their own names: the old env argument says which is which
    for env_id in ("PushingMass-v0", "PuckMass-v0"):
        for value in ("env", {"mass": {"low": 0.05, "high": 0.1}}):
            with pytest.raises(
                ValueError,
                match=r"counterfactual_space=.* is not an env argument: .*test_distributions=.*CausalDyna\(counterfactual_space=...\)",
            ):
                gym.make(env_id, counterfactual_space=value)
    env = gym.make("PickingMass-v0")
    with pytest.raises(ValueError, match=r"reset\(options=\[1\]\): options must be a dict"):
        env.reset(options=[1])
    with pytest.raises(ValueError, match=r"options\['mass'\]=inf: must be a finite number"):
        env.reset(options={"mass": float("inf")})
    for steps in (float("nan"), 2.5, 0, True):
        with pytest.raises(ValueError, match=rf"episode_steps={steps!r}: must be an integer >= 1"):
            gym.make("PuckMass-v0", episode_steps=steps)


def test_render_and_close():
    env = make("PushingFriction-v0", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8 and img.std() > 10
    assert make("PushingMass-v0").render() is None
    env.close()
    env.close()  # idempotent
    assert env.render() is None
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros(9, np.float32))


def test_classes():
    assert issubclass(PushingMassEnv, TriFingerTaskEnv) and PushingMassEnv.task == "pushing"
    assert PickingMassEnv.task == "picking" and PushingFrictionEnv.presets["ood"].train["friction"].support == (0.3, 0.6)
    assert PushingMassEnv.default_properties == {"mass": 0.02, "friction": 0.5}


def test_fingers_collide_with_the_wall():
    env = make("PushingMass-v0")
    env.reset(seed=0)
    c, body = env._client, env.robot.body
    touching = 0
    actions = np.random.default_rng(1).uniform(-1, 1, (400, 9)).astype(np.float32)
    for action in actions:
        env.step(action)
        touching += any(p.getContactPoints(body, wall, physicsClientId=c) for wall in env.arena.wall)
    # CausalWorld: the lower links touch the wall in ~15% of random-action steps; here a few percent
    # at least (capsules are slimmer than the meshes), and never none.
    assert touching / len(actions) > 0.02, touching
    # A finger pushed outwards stops at the wall instead of passing through it.
    for _ in range(50):
        obs, *_ = env.step(normalised(np.tile([0.0, -1.2, 0.0], 3)))
    tips = obs[S["fingertip_positions"]].reshape(3, 3)
    assert np.hypot(tips[:, 0], tips[:, 1]).max() < 0.242 + 0.01


def test_only_the_lower_links_can_reach_the_wall():
    """Why the other links may skip the wall test: over a grid of the whole joint range they stay clear of it."""
    import itertools

    env = make("PushingMass-v0")
    env.reset(seed=0)
    c, body = env._client, env.robot.body
    p.resetBasePositionAndOrientation(env.arena.block, [0.3, 0.3, 0.5], [0, 0, 0, 1], physicsClientId=c)
    lower = set(env.robot.joint_indices[2::3])
    limit = np.array([math.pi / 2, math.pi / 2, math.pi])  # the URDF's joint limits, wider than the targets'
    closest = {"lower": np.inf, "other": np.inf}
    for q in itertools.product(*(np.linspace(-a, a, 7) for a in limit)):
        env.robot.reset(np.tile(q, 3))
        for wall in env.arena.wall:
            for point in p.getClosestPoints(body, wall, 0.05, physicsClientId=c):
                key = "lower" if point[3] in lower else "other"
                closest[key] = min(closest[key], point[8])
    assert closest["other"] > 0.02 and closest["lower"] < 0, closest


def test_fingers_collide_with_each_other_only():
    env = make("PickingMass-v0")
    env.reset(seed=0)
    c, body = env._client, env.robot.body
    p.resetBasePositionAndOrientation(env.arena.block, [0.3, 0.3, 0.5], [0, 0, 0, 1], physicsClientId=c)  # out of the way
    env.robot.reset(REST_POSE)
    p.performCollisionDetection(physicsClientId=c)
    assert p.getContactPoints(body, body, physicsClientId=c) == ()  # links of one finger never touch
    env.robot.reset(np.tile([-0.2, 0.3, -0.9], 3))  # all three tips at the arena centre
    p.performCollisionDetection(physicsClientId=c)
    pairs = {(cp[3], cp[4]) for cp in p.getContactPoints(body, body, physicsClientId=c)}
    lower = env.robot.joint_indices[2::3]
    assert pairs == {(lower[0], lower[1]), (lower[0], lower[2]), (lower[1], lower[2])}
