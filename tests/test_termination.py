"""Terminal model transitions: the env's compute_termination, a termination_fn callable, the
warning when none is known, and the built-in MuJoCo functions against the simulators."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY as BASE
from conftest import learned
from gymnasium import spaces

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.termination import MUJOCO_TASKS, mujoco_termination_fn

#: Longer branches, so that they leave the track.
TINY = {**BASE, "rollout_length": 8, "n_rollouts": 300, "model_kwargs": {**BASE["model_kwargs"], "first_fit_max_epochs": 10}}


class LeavesTheTrackEnv(gym.Env):
    """A point on a track [-1, 1]: the episode terminates when it leaves the track (or is
    truncated after 30 steps). ``x' = x + 0.25 a + 0.05 v``, ``v' = 0.9 v + a``."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.s = np.array([self.np_random.uniform(-0.8, 0.8), 0.0], dtype=np.float32)
        return self.s.copy(), {}

    def step(self, action):
        self.t += 1
        a = float(np.clip(action[0], -1, 1))
        self.s = np.array([self.s[0] + 0.25 * a + 0.05 * self.s[1], 0.9 * self.s[1] + a], dtype=np.float32)
        terminated = bool(abs(self.s[0]) > 1.0)
        return self.s.copy(), -abs(float(self.s[0])), terminated, self.t >= 30, {}


class DeclaresTermination(LeavesTheTrackEnv):
    """The same env, declaring its termination rule (numpy, like compute_transition_reward)."""

    def compute_termination(self, obs, action, next_obs):
        assert isinstance(next_obs, np.ndarray)
        return np.abs(next_obs[:, 0]) > 1.0


def torch_rule(obs, action, next_obs):
    assert isinstance(next_obs, th.Tensor) and isinstance(action, th.Tensor)
    return next_obs[:, 0].abs() > 1.0


def check_terminal_transitions(model, branches):
    buf = model.model_buffer
    n = buf.size()
    done, nxt, branch = buf.dones[:n, 0], buf.next_observations[:n], branches.latest()
    expected = nxt[:, 0].abs() > 1.0
    assert int(expected.sum()) > 20, "the rollouts must leave the track for the test to mean anything"
    assert th.equal(done.bool(), expected), "done = 1 exactly on the terminal transitions"
    # Rows of a branch are stored in step order: a terminal transition is its branch's last one.
    for b in th.unique(branch[done.bool()]).tolist():
        rows = th.nonzero(branch == b).flatten()
        assert bool(done[rows[-1]]) and int(done[rows].sum()) == 1, f"branch {b} went on after terminating"
    assert model.model_stats["terminated_share"] == pytest.approx(float(done.mean()))


def test_env_declared_termination_marks_done_and_ends_branches(record_branches):
    model = MBPO("MlpPolicy", DeclaresTermination(), seed=0, **TINY)
    branches = record_branches(model)
    check_terminal_transitions(learned(model, 500), branches)


def test_termination_fn_callable_on_torch_tensors(record_branches):
    model = MBPO("MlpPolicy", LeavesTheTrackEnv(), seed=1, termination_fn=torch_rule, **TINY)
    branches = record_branches(model)
    check_terminal_transitions(learned(model, 500), branches)


def test_bad_termination_fn_is_rejected():
    with pytest.raises(ValueError, match="termination_fn=3 must be a callable"):
        MBPO("MlpPolicy", LeavesTheTrackEnv(), termination_fn=3)
    model = MBPO("MlpPolicy", LeavesTheTrackEnv(), termination_fn=lambda o, a, n: n[:2, 0] > 1, **TINY)
    with pytest.raises(ValueError, match="termination_fn returned shape \\(2,\\) for a batch of"):
        learned(model, 400)


def test_terminal_real_data_without_a_termination_function_warns_once():
    model = MBPO("MlpPolicy", LeavesTheTrackEnv(), seed=2, **TINY)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        learned(model, 650)  # 4 refits
    messages = [str(w.message) for w in caught if "terminal transitions" in str(w.message)]
    assert len(messages) == 1, messages
    assert "termination_fn=" in messages[0] and "compute_termination" in messages[0]
    assert model.n_model_fits >= 3
    assert float(model.model_buffer.dones[: model.model_buffer.size()].sum()) == 0.0
    # An env without terminal states (time limits only) does not warn.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        learned(CausalDyna("MlpPolicy", "PuckMass-v0", seed=0, **TINY), 450)
    assert not [w for w in caught if "terminal transitions" in str(w.message)]


# ---------------------------------------------------------------------------------------- MuJoCo
MUJOCO_CASES = [
    ("Hopper-v5", 0.3, {}),
    ("Walker2d-v5", 0.5, {}),
    ("Ant-v5", 0.5, {}),
    ("Humanoid-v5", 0.3, {}),
    ("InvertedPendulum-v5", 0.2, {}),
    ("InvertedDoublePendulum-v5", 0.3, {}),
    ("HalfCheetah-v5", 0.0, {}),
    # Non-default settings are read from the env: positions kept in the observation, other ranges.
    ("Hopper-v5", 0.3, dict(exclude_current_positions_from_observation=False, healthy_z_range=(0.9, 2.0))),
    ("Ant-v5", 0.5, dict(exclude_current_positions_from_observation=False, healthy_z_range=(0.3, 0.8))),
    ("Walker2d-v5", 0.5, dict(terminate_when_unhealthy=False)),
]


@pytest.mark.parametrize(("env_id", "noise", "kwargs"), MUJOCO_CASES)
def test_builtin_mujoco_termination_equals_the_simulator(env_id, noise, kwargs):
    pytest.importorskip("mujoco")
    env = gym.make(env_id, **kwargs)
    sim = env.unwrapped
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    rows, flags = [], []
    for _ in range(1500):
        action = env.action_space.sample()
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs))
        flags.append(terminated)
        obs = next_obs
        if terminated or truncated:
            env.reset()
            # Perturbed starts reach the terminal states that random actions rarely reach.
            qpos = sim.init_qpos + rng.uniform(-noise, noise, sim.model.nq)
            qvel = sim.init_qvel + rng.uniform(-noise, noise, sim.model.nv)
            sim.set_state(qpos, qvel)
            obs = sim._get_obs()
    fn = mujoco_termination_fn(env.spec.id, lambda name: getattr(sim, name, None))
    o, a, n = (th.as_tensor(np.array(x)) for x in zip(*rows, strict=True))
    expected = th.as_tensor(flags)
    if env_id.startswith("HalfCheetah") or kwargs.get("terminate_when_unhealthy") is False:
        assert not expected.any()
    else:
        assert int(expected.sum()) >= 10, "too few terminations to check the rule"
    assert th.equal(fn(o, a, n), expected)


def test_mujoco_warnings_leave_no_log_in_the_working_directory(mujoco_log_in_tmp, tmp_path, monkeypatch):
    """conftest's handler: the tests left MuJoCo's MUJOCO_LOG.TXT in the repo root (issue 36, item 7)."""
    pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)
    gym.make("HalfCheetah-v5").close()  # its model warns that settotalmass is deprecated
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert "settotalmass" in mujoco_log_in_tmp.read_text()


def test_builtin_termination_is_matched_by_id_and_version():
    assert {name for name in MUJOCO_TASKS} >= {"Hopper", "Walker2d", "Ant", "Humanoid", "InvertedPendulum"}
    assert mujoco_termination_fn("Hopper-v5", lambda name: None) is not None
    assert mujoco_termination_fn("Hopper-v3", lambda name: None) is None  # mujoco-py era: not covered
    assert mujoco_termination_fn("PuckMass-v0", lambda name: None) is None
    assert mujoco_termination_fn(None, lambda name: None) is None


def test_mbpo_on_inverted_pendulum_stores_terminal_model_transitions():
    pytest.importorskip("mujoco")
    model = learned(MBPO("MlpPolicy", "InvertedPendulum-v5", seed=0, **TINY), 500)
    buf = model.model_buffer
    n = buf.size()
    nxt, done = buf.next_observations[:n], buf.dones[:n, 0].bool()
    expected = ~th.isfinite(nxt).all(1) | (nxt[:, 1].abs() > 0.2)
    assert th.equal(done, expected)
    assert done.any(), "a random-ish policy topples the pendulum in model rollouts too"
