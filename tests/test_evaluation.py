"""Tests of sb3_causaldyna.evaluation: episode FSR, sweeps, learning-curve plans and callback, AUCRatio, plots."""

from __future__ import annotations

import io

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.logger import HumanOutputFormat, KVWriter, Logger

import sb3_causaldyna_envs  # noqa: F401  (registers the ids)
from sb3_causaldyna.evaluation import (
    FractionalSuccessCallback,
    auc_ratio,
    episode_fractional_success,
    learning_curve_plan,
    run_episode,
    summarize_sweep,
    sweep_fractional_success,
    sweep_value_groups,
)
from sb3_causaldyna_envs import Uniform

torch.set_num_threads(1)


class StepSuccessEnv(gym.Env):
    """Per-step fractional success is 1.0 for the first steps, then ``mass / 10`` for the last 20:
    the FSR of an episode is ``mass / 10`` only if exactly the last 20 steps are averaged."""

    def __init__(self, length: int = 30, ignore_options: bool = False):
        self.length, self.ignore_options = length, ignore_options
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1, 1, (1,), np.float32)
        self.property_distributions = {"mass": Uniform(1.0, 3.0)}
        self.test_distributions = {"mass": Uniform(3.0, 6.0)}
        self.evaluation_values = {"mass": (1.0, 2.0, 4.0, 6.0)}
        self.properties = {"mass": 1.0}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        mass = 1.0 if self.ignore_options else float((options or {}).get("mass", 1.0))
        self.properties = {"mass": mass}
        self.t = 0
        return np.array([0.0, mass], dtype=np.float32), {"fractional_success": 1.0}

    def step(self, action):
        self.t += 1
        success = 1.0 if self.t <= self.length - 20 else self.properties["mass"] / 10
        obs = np.array([self.t, self.properties["mass"]], dtype=np.float32)
        return obs, 0.0, False, self.t >= self.length, {"fractional_success": success}


class RecordingPolicy:
    """A scripted controller that records the observations it is given."""

    def __init__(self):
        self.observations = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.observations.append(np.array(observation))
        return np.zeros(2 if observation.shape[-1] > 2 else 1, dtype=np.float32), None


def test_episode_fsr_is_mean_of_last_20_steps():
    assert episode_fractional_success([0.0] * 30 + [1.0] * 20) == 1.0
    assert episode_fractional_success([1.0] * 10 + [0.0] + [0.5] * 19) == pytest.approx(19 * 0.5 / 20)
    assert episode_fractional_success([0.2, 0.4]) == pytest.approx(0.3)  # shorter than 20: all steps
    with pytest.raises(ValueError):
        episode_fractional_success([])


def test_run_episode_on_known_env():
    env = StepSuccessEnv()
    row = run_episode(RecordingPolicy(), env, "mass", 4.0, seed=0)
    assert row["fsr"] == pytest.approx(0.4) and row["length"] == 30 and row["applied_value"] == 4.0
    with pytest.raises(RuntimeError, match="ignored reset"):
        run_episode(RecordingPolicy(), StepSuccessEnv(ignore_options=True), "mass", 4.0)


def test_sweep_visits_every_value_and_env_applies_it():
    env = gym.make("PuckMass-v0")
    policy = RecordingPolicy()
    values = env.unwrapped.evaluation_values["mass"]
    sweep = sweep_fractional_success(policy, env, n_episodes=2, seed=3)
    assert sorted(sweep["value"].unique()) == sorted(values)
    assert (sweep.groupby("value").size() == 2).all()
    assert np.allclose(sweep["applied_value"], sweep["value"])
    # the mass the policy observed, episode after episode, is the swept one (40 steps per episode)
    mass_index = env.unwrapped.observation_layout.index("mass")
    seen = np.array([o[mass_index] for o in policy.observations]).reshape(len(values), 2, 40)
    assert np.allclose(seen, np.asarray(values, dtype=np.float32)[:, None, None])
    assert list(sweep["seed"][:2]) == [3, 4]


def test_sweep_fsr_and_summary_on_known_env():
    env = StepSuccessEnv()
    sweep = sweep_fractional_success(RecordingPolicy(), env, n_episodes=1)
    assert np.allclose(sweep.set_index("value")["fsr"].loc[[1.0, 2.0, 4.0, 6.0]], [0.1, 0.2, 0.4, 0.6])
    summary = summarize_sweep(sweep, env, "ood")  # training support [1, 3]: seen 1, 2; unseen 4, 6
    assert summary == pytest.approx({"seen": 0.15, "unseen": 0.5})


def test_value_groups_and_plans():
    env = gym.make("PuckMassUnbalanced-v0")
    masks = sweep_value_groups(env, "mass", np.array([0.25, 1.0, 3.0]), "unbalanced")
    assert masks["head"].tolist() == [False, True, False] and masks["tail"].tolist() == [True, False, True]
    plan = learning_curve_plan(env, "unbalanced", n_episodes=3)
    weights = {g: dict(zip(plan.values, w, strict=True)) for g, w in plan.groups.items()}
    assert weights["train"] == pytest.approx({0.25: 0.05, 1.0: 0.9, 3.0: 0.05})
    assert weights["head"] == pytest.approx({0.25: 0, 1.0: 1, 3.0: 0})
    assert weights["tail"] == pytest.approx({0.25: 0.5, 1.0: 0, 3.0: 0.5})
    assert plan.n_episodes == 9  # shared between the groups

    ood = learning_curve_plan(gym.make("PuckMass-v0"), "ood", n_episodes=4, seed=1)
    values = np.array(ood.values)
    train, test = np.array(ood.groups["train"]) > 0, np.array(ood.groups["test"]) > 0
    assert train.sum() == 4 and test.sum() == 4
    assert np.all((values[train] >= 0.5) & (values[train] <= 1.5)) and np.all(values[test] >= 1.5)


def test_auc_ratio_hand_computed():
    steps, fsr = [0, 10, 20], [0.0, 0.5, 1.0]
    # previous: n=1..9 -> 0, n=10..19 -> 0.5, n=20 -> 1  =>  (10 * 0.5 + 1) / 20
    assert auc_ratio(steps, fsr) == pytest.approx(0.3)
    # linear: f(n) = n / 20  =>  sum_{n=1..20} n / 20 / 20 = 210 / 400
    assert auc_ratio(steps, fsr, method="linear") == pytest.approx(0.525)
    # beyond the last point the curve holds: n=20..30 -> 1  =>  (5 + 11) / 30
    assert auc_ratio(steps, fsr, n_steps=30) == pytest.approx(16 / 30)
    assert auc_ratio([0], [1.0], n_steps=5) == 1.0
    with pytest.raises(ValueError, match="strictly increasing"):
        auc_ratio([0, 0], [0.1, 0.2])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(steps=[0, float("nan")], fsr=[0.1, 0.2]), r"steps has non-finite entries steps\[1\]=nan"),
        (dict(steps=[0, 10], fsr=[0.1, float("nan")]), r"fsr has non-finite entries fsr\[1\]=nan"),
        (dict(steps=[0, 10], fsr=[0.1, float("inf")]), r"fsr has non-finite entries fsr\[1\]=inf"),
        (dict(steps=[0, 10], fsr=[0.1, 0.2], n_steps=2.5), r"n_steps=2.5 must be a whole number"),
        (dict(steps=[0, 10], fsr=[0.1, 0.2], n_steps=True), r"n_steps=True must be a whole number"),
        (dict(steps=[0, 10], fsr=[0.1, 0.2], n_steps=0), r"n_steps=0 must be a whole number"),
        (dict(steps=[0, 10.5], fsr=[0.1, 0.2]), r"steps\[-1\]=.*give n_steps"),
        (dict(steps=[0], fsr=[0.1]), r"steps\[-1\]=.*give n_steps"),
        (dict(steps=[0, 10], fsr=[0.1, 0.2], method="trapezoid"), r"method='trapezoid' is unknown"),
    ],
)
def test_auc_ratio_refuses_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        auc_ratio(**kwargs)


def test_auc_ratio_takes_integral_float_budgets():
    # YAML and numpy give budgets as floats (6e5) or numpy integers: whole numbers are budgets as ints are.
    assert auc_ratio([0, 10], [0.0, 1.0], n_steps=20.0) == auc_ratio([0, 10], [0.0, 1.0], n_steps=np.int64(20)) == 0.55


class MemoryWriter(KVWriter):
    def __init__(self):
        self.records = []

    def write(self, key_values, key_excluded, step=0):
        self.records.append((step, dict(key_values)))


def test_callback_records_at_the_right_steps(tmp_path):
    env = gym.make("PuckMass-v0")
    # no gradient step (learning_starts > budget): the test is about when the callback evaluates
    model = SAC("MlpPolicy", env, learning_starts=10_000, policy_kwargs={"net_arch": [16]}, seed=0)
    writer = MemoryWriter()
    model.set_logger(Logger(None, [writer]))
    csv = tmp_path / "curve.csv"
    callback = FractionalSuccessCallback("PuckMass-v0", eval_freq=50, n_episodes=1, csv_path=csv)
    model.learn(170, callback=callback)
    assert [row["timesteps"] for row in callback.curve] == [0, 50, 100, 150]
    evals = [(step, kv) for step, kv in writer.records if "eval/fsr_train" in kv]
    assert [step for step, _ in evals] == [0, 50, 100, 150]
    assert all("eval/fsr_test" in kv and 0.0 <= kv["eval/fsr_test"] <= 1.0 for _, kv in evals)
    frame = pd.read_csv(csv)
    assert list(frame.columns[:3]) == ["timesteps", "fsr_train", "fsr_test"] and len(frame) == 4

    # continuing a curve: no evaluation at start, the next point is the next multiple
    resumed = FractionalSuccessCallback(env, eval_freq=50, n_episodes=1, curve=callback.curve)
    assert resumed.next_eval_step == 200
    model.learn(100, callback=resumed, reset_num_timesteps=False)
    assert [row["timesteps"] for row in resumed.curve] == [0, 50, 100, 150, 200, 250]


def test_callback_records_return_and_reward_terms_of_trifinger_episodes(tmp_path):
    env = gym.make("PushingMass-v0", episode_seconds=0.8)
    model = SAC("MlpPolicy", env, learning_starts=10_000, policy_kwargs={"net_arch": [16]}, seed=0)
    writer = MemoryWriter()
    # and SB3's console format, which refuses keys that collide once truncated to 36 characters
    model.set_logger(Logger(None, [writer, HumanOutputFormat(io.StringIO())]))
    callback = FractionalSuccessCallback(gym.make("PushingMass-v0", episode_seconds=0.8), eval_freq=20, n_episodes=2)
    model.learn(25, callback=callback)
    frame = callback.curve_frame()
    terms = ["reward_tip_approach_train", "reward_goal_approach_train"]
    assert set(["return_train", *terms, "reward_fractional_success_train"]) <= set(frame.columns)
    # the terms of the train group add up to its mean return
    sums = frame[[*terms, "reward_fractional_success_train"]].sum(axis=1)
    np.testing.assert_allclose(sums, frame["return_train"], rtol=1e-9, atol=1e-12)
    logged = [kv for _, kv in writer.records if "eval/fsr_train" in kv]
    assert all("eval/return_test" in kv and "eval/reward_goal_approach_test" in kv for kv in logged)


def test_callback_unbalanced_columns():
    callback = FractionalSuccessCallback("PuckMassUnbalanced-v0", eval_freq=10, n_episodes=1)
    assert callback.protocol == "unbalanced"
    assert callback.columns == ["fsr_train", "fsr_head", "fsr_tail", "fsr_all"]


def test_plots_write_png(tmp_path):
    from sb3_causaldyna.evaluation.plots import plot_fsr_sweep, plot_head_tail, plot_learning_curves

    rng = np.random.default_rng(0)
    sweep = pd.DataFrame(
        [
            {"method": m, "seed": s, "value": v, "fsr": rng.uniform()}
            for m in ("causaldyna", "sac")
            for s in (0, 1)
            for v in (0.5, 1.0, 2.0)
        ]
    )
    curves = pd.DataFrame(
        [
            {"method": m, "seed": s, "timesteps": t, "fsr_train": t / 200}
            for m in ("causaldyna", "sac")
            for s in (0, 1)
            for t in (0, 100, 200)
        ]
    )
    summary = pd.DataFrame([{"method": m, "seed": s, "head": 0.8, "tail": 0.4} for m in ("causaldyna", "sac") for s in (0, 1)])
    for path in (
        plot_fsr_sweep(sweep, tmp_path / "a.png", seen_range=(0.5, 1.5), legend_values={"sac": 0.1}),
        plot_learning_curves(curves, tmp_path / "b.png", ["fsr_train"], spread="minmax"),
        plot_head_tail(summary, tmp_path / "c.png"),
    ):
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


class _ZeroPolicy:
    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.zeros(2, dtype=np.float32), None


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: episode_fractional_success([0.1, 0.2], last_n=2.5), r"last_n=2.5 must be an integer >= 1"),
        (lambda: episode_fractional_success([0.1, 0.2], last_n=True), r"last_n=True must be an integer >= 1"),
        (
            lambda: episode_fractional_success([0.1, float("nan")]),
            r"step_successes has non-finite entries step_successes\[1\]=nan",
        ),
        (
            lambda: sweep_fractional_success(_ZeroPolicy(), gym.make("PuckMass-v0"), n_episodes=1.5),
            r"n_episodes=1.5 must be an integer >= 1",
        ),
        (
            lambda: sweep_fractional_success(_ZeroPolicy(), gym.make("PuckMass-v0"), values=[], n_episodes=1),
            r"values=\[\]: a sweep needs at least one value of 'mass'",
        ),
        (
            lambda: sweep_fractional_success(_ZeroPolicy(), gym.make("PuckMass-v0"), n_episodes=1, last_n=0),
            r"last_n=0 must be an integer >= 1",
        ),
        (
            lambda: sweep_fractional_success(_ZeroPolicy(), gym.make("Pendulum-v1"), n_episodes=1),
            r"env=PendulumEnv declares no property_distributions.*property-env contract",
        ),
        (lambda: learning_curve_plan(gym.make("PuckMass-v0"), "ood", n_episodes=2.0), r"n_episodes=2.0 must be an integer"),
        (lambda: FractionalSuccessCallback("PuckMass-v0", eval_freq=2.5), r"eval_freq=2.5 must be an integer >= 1"),
        (lambda: FractionalSuccessCallback("PuckMass-v0", eval_freq=10, last_n=0), r"last_n=0 must be an integer >= 1"),
    ],
)
def test_evaluation_refuses_bad_arguments(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_evaluation_refuses_a_vec_env():
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("PuckMass-v0", n_envs=1)
    with pytest.raises(ValueError, match=r"env=DummyVecEnv \(a VecEnv\).*pass a single gym.Env"):
        sweep_fractional_success(_ZeroPolicy(), venv, n_episodes=1)
    with pytest.raises(ValueError, match=r"env=DummyVecEnv \(a VecEnv\)"):
        learning_curve_plan(venv, "ood", n_episodes=1)
