"""MBPO's model-based machinery, which CausalDyna inherits: refits (the first to convergence), the
model buffer refilled at each refit or kept FIFO, the rollout-length schedule, clocks, resumed runs,
SB3's parameter contract."""

import copy
import json
import re
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import learned, tiny
from gymnasium import spaces
from stable_baselines3.common.logger import configure

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.mbpo.rollout_schedule import RolloutLengthSchedule
from sb3_causaldyna_envs.layout import ObservationLayout


def test_counterfactual_parameters_are_refused():
    with pytest.raises(ValueError, match="counterfactual_ratio=0.5: MBPO has no counterfactual rollouts; use CausalDyna"):
        MBPO("PuckMass-v0", counterfactual_ratio=0.5)
    with pytest.raises(ValueError, match="counterfactual_space='env': MBPO"):
        MBPO("PuckMass-v0", counterfactual_space="env")


def test_model_buffer_is_replaced_at_each_refit():
    model = tiny(MBPO, model_train_freq=100, seed=0)
    model.set_logger(configure(None, []))
    model.learn(301)  # learning starts at 300: the first train() refits
    assert model.n_model_fits == 1
    first = model.model_buffer.observations[: model.model_buffer.size()].clone()
    model.learn(100, reset_num_timesteps=False)
    assert model.n_model_fits == 2
    assert model.model_buffer.size() <= model.n_rollouts * model.rollout_length
    second = model.model_buffer.observations[: first.shape[0]]
    assert not th.equal(first, second)
    model.learn(250, reset_num_timesteps=False)
    assert model.n_model_fits == 4  # every 100 env steps
    for key in ("holdout_mse", "epochs", "transitions", "disagreement_factual", "disagreement_counterfactual"):
        assert key in model.model_stats
    assert all(v > 0 for v in model.timings.values())


@pytest.mark.parametrize("cls", [MBPO, CausalDyna])
def test_a_second_learn_that_resets_num_timesteps_refits_on_schedule(cls):
    """learn() resets num_timesteps to 0 by default (SB3's reset_num_timesteps=True): a second learn() of 350 steps
    after one of 450 (last refit at 401) did no refit at all, training on the first call's model buffer."""
    model = learned(tiny(cls, model_train_freq=100, seed=0), 450)
    fits, since = model.n_model_fits, model.num_timesteps - model._last_model_fit
    assert fits == 2 and since == 49
    model.learn(350)  # num_timesteps from 0: SB3 trains once past learning_starts (300), and the refit is due
    assert model.num_timesteps == 350 and model.n_model_fits == fits + 1 and model._last_model_fit == 301


# ---------------------------------------------------------------------------------------- clocks
def test_clocks_are_carried_forward_exactly_and_branches_end_with_the_episode(record_branches):
    model = tiny(seed=0, rollout_length=10)
    branches = record_branches(model)
    learned(model)
    assert model.clocks == {0: (-0.1, 0.0)}, "PuckMass declares time_left as a clock"
    assert 0 not in model.dynamics_model.dynamic_idx.tolist(), "the ensemble does not predict the clock"
    buf = model.model_buffer
    n = buf.size()
    t, t_next, done = buf.observations[:n, 0], buf.next_observations[:n, 0], buf.dones[:n, 0]
    assert th.equal(t_next, t + th.tensor(-0.1)), "next time_left = time_left - dt, exactly"
    assert (t > 0.05).all(), "no model transition starts at or after the end of the episode"
    reached = t_next < 0.05
    assert reached.sum() > 10
    assert (done[reached] == 0).all(), "truncation is not termination"
    branch = branches.latest()
    for b in th.unique(branch[reached]).tolist():
        rows = th.nonzero(branch == b).flatten()
        assert bool(reached[rows[-1]]) and int(reached[rows].sum()) == 1, "a branch ends where the episode would"
    assert model.model_stats["truncated_share"] == pytest.approx(float(reached.float().mean()))


class CountdownEnv(gym.Env):
    """No layout: entry 0 counts the steps left (truncation at 0), entry 1 is a point on a line."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([12.0, self.np_random.uniform(-1, 1)], dtype=np.float32)
        return self.s.copy(), {}

    def step(self, action):
        self.s = np.array([self.s[0] - 1.0, self.s[1] + 0.1 * float(action[0])], dtype=np.float32)
        return self.s.copy(), -abs(float(self.s[1])), False, bool(self.s[0] <= 0), {}


def test_clock_indices_for_an_env_without_layout():
    model = learned(tiny(MBPO, env=CountdownEnv(), seed=0, clock_indices={0: (-1.0, 0.0)}, rollout_length=6))
    buf = model.model_buffer
    n = buf.size()
    assert th.equal(buf.next_observations[:n, 0], buf.observations[:n, 0] - 1.0)
    assert (buf.observations[:n, 0] >= 1.0).all() and (buf.next_observations[:n, 0] == 0).any()
    assert model.dynamics_model.dynamic_idx.tolist() == [1]


@pytest.mark.parametrize(
    "clock_indices, match",
    [
        ({9: (-0.1, 0.0)}, "clock_indices: key 9 must be an observation index in \\[0, 7\\]"),
        ({7: (-0.1, 0.0)}, "clock_indices: index 7 is also a constant or property entry"),
        ({0: (0.0, 0.0)}, "clock_indices\\[0\\]=\\(0.0, 0.0\\): expected \\(step, end\\) with a finite non-zero step"),
        ({0: "fast"}, "clock_indices\\[0\\]='fast'"),
        ([0], "clock_indices=\\[0\\]: expected a mapping"),
    ],
)
def test_bad_clock_indices_raise(clock_indices, match):
    with pytest.raises(ValueError, match=match):
        CausalDyna("MlpPolicy", "PuckMass-v0", clock_indices=clock_indices)


def test_layout_clocks_are_validated_and_described():
    layout = ObservationLayout.build([("t", 1), ("x", 2), ("g", 1)], constant=["g"], clocks={"t": (-0.5, 0.0)})
    assert layout.clock_indices == {0: (-0.5, 0.0)} and hash(layout) == hash(layout)
    assert layout.clocks == (("t", (-0.5, 0.0)),)
    assert ObservationLayout.build([("t", 1)], clocks={"t": (1, None)}).clock_indices == {0: (1.0, None)}
    for clocks, match in (
        ({"x": (-1, 0)}, "'x' must be a field of size 1"),
        ({"g": (-1, 0)}, "not constant"),
        ({"t": (0, 0)}, "step"),
    ):
        with pytest.raises(ValueError, match=match):
            ObservationLayout.build([("t", 1), ("x", 2), ("g", 1)], constant=["g"], clocks=clocks)


# ---------------------------------------------------------------------------------------- first fit
def test_first_fit_runs_to_convergence_then_warm_refits_keep_their_caps(tmp_path):
    model = tiny(seed=0, model_kwargs=dict(max_epochs=2, first_fit_max_epochs=60, first_fit_patience=5))
    learned(model, 301)
    first = dict(model.model_stats)
    assert first["first_fit"] == 1.0 and first["epochs"] >= 5, "patience 5: at least 5 epochs"
    learned(model, 100, reset=False)
    assert model.model_stats["first_fit"] == 0.0 and model.model_stats["epochs"] <= 2
    model.save(tmp_path / "m.zip")
    model.save_replay_buffer(tmp_path / "b.pkl")
    loaded = CausalDyna.load(tmp_path / "m.zip", env=gym.make("PuckMass-v0"))
    loaded.load_replay_buffer(tmp_path / "b.pkl")
    learned(loaded, 10, reset=False)
    assert loaded.model_stats["first_fit"] == 1.0 and loaded.model_stats["epochs"] >= 5, (
        "the first fit after load() converges too"
    )


def test_warm_refits_train_every_member_by_default():
    """MBPO's rule is the default: every warm refit changes every member's weights, so the model
    follows the policy's data (the pre-fit-baseline rule, ``model_prefit_baseline=True``, froze the
    model at its first fit on PushingMass-v0; tests/test_dynamics.py checks both rules)."""
    model = learned(tiny(seed=0), 301)
    assert model.model_prefit_baseline is False
    ens = model.dynamics_model.ensemble
    before = [p.detach().clone() for p in ens.parameters()]
    learned(model, 100, reset=False)
    for old, new in zip(before, ens.parameters(), strict=True):
        per_member = (old != new.detach()).flatten(1).any(1)
        assert bool(per_member.all()), "every member trained at the warm refit"


# ---------------------------------------------------------------------------------------- resumed runs
def test_resumed_run_continues_the_model_random_stream(tmp_path):
    # First fit = warm refit settings, so that the loaded model's first fit draws as many numbers
    # as the uninterrupted model's next refit.
    model = learned(tiny(seed=0, model_kwargs=dict(first_fit_max_epochs=3, first_fit_patience=2)), 450)
    model.save(tmp_path / "m.zip")
    model.save_replay_buffer(tmp_path / "b.pkl")
    loaded = CausalDyna.load(tmp_path / "m.zip", env=gym.make("PuckMass-v0"))
    loaded.load_replay_buffer(tmp_path / "b.pkl")
    loaded.set_logger(configure(None, []))
    assert loaded._model_rng.bit_generator.state == model._model_rng.bit_generator.state
    starts = {}
    for name, algo in (("uninterrupted", model), ("resumed", loaded)):
        draw = algo._start_indices
        algo._start_indices = lambda pool, n, draw=draw, name=name: starts.setdefault(name, draw(pool, n))
        algo.refit_and_rollout()
    assert th.equal(starts["uninterrupted"], starts["resumed"])


# ---------------------------------------------------------------------------------------- SB3 contract
def test_set_parameters_accepts_get_parameters_with_random_tensors():
    """SB3's own test: every tensor of every module (not the optimisers) replaced by rand_like."""
    model = learned(tiny(seed=0), 420)
    params = model.get_parameters()
    assert "dynamics_model" in params
    random_params = {
        name: state if "optim" in name else {key: th.rand_like(value) for key, value in state.items()}
        for name, state in params.items()
    }
    model.set_parameters(random_params, exact_match=True)
    for key, value in model.dynamics_model.state_dict().items():
        assert th.equal(value, random_params["dynamics_model"][key]), key
    elites = model.dynamics_model.ensemble.elites
    assert elites.numel() == 2 and elites.unique().numel() == 2 and int(elites.min()) >= 0 and int(elites.max()) < 3
    # The elites are the members with the lowest (now random) holdout error.
    error = random_params["dynamics_model"]["ensemble.holdout_error"]
    assert sorted(elites.tolist()) == sorted(th.argsort(error)[:2].tolist())
    learned(model, 120, reset=False)
    assert np.isfinite(model.model_stats["holdout_mse"])


def test_checkpoints_with_integer_elites_still_load():
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), False, n_members=3, n_elites=2, net_arch=(8,))
    state = model.state_dict()
    state.pop("ensemble.holdout_error")
    state["ensemble.elites"] = th.tensor([0, 2])
    state["dynamic_idx"] = th.tensor([0, 1, 2])
    model.load_state_dict(state, strict=True)
    assert model.ensemble.elites.tolist() == [0, 2]


# ---------------------------------------------------------------------------------------- schedule / retention
def test_rollout_length_schedule_is_mbpo_linear_rule_in_epochs_of_1000_steps(record_branches):
    model = learned(tiny(MBPO, seed=0, rollout_length=[1, 3, 2, 6], n_rollouts=None), 400)
    branches = record_branches(model)
    lengths = [model.rollout_schedule(t) for t in (0, 999, 1000, 1999, 2000, 2500, 2999, 3000, 50_000)]
    assert lengths == [2, 2, 2, 2, 4, 4, 4, 6, 6]
    assert model.model_stats["rollout_length"] == 2 and model.current_rollout_length == 2
    n_at_2 = model.n_rollouts
    model.num_timesteps = 3100
    model.refit_and_rollout()
    assert model.current_rollout_length == 6 and model.model_stats["rollout_length"] == 6
    # The default N_f follows K (each model transition drawn about once per refit).
    assert model.n_rollouts == pytest.approx(n_at_2 / 3, abs=1)
    assert model.model_buffer.buffer_size == model.n_rollouts * 6
    counts = th.bincount(branches.latest())
    assert int(counts.max()) == 6


@pytest.mark.parametrize("value", [[1, 1, 1, 1], [1, 2, 3], [0, 2, 0, 3], [0, 2, 1.5, 3], True, 0, "10"])
def test_bad_rollout_length_raises(value):
    with pytest.raises(ValueError, match="rollout_length="):
        CausalDyna("MlpPolicy", "PuckMass-v0", rollout_length=value)
    with pytest.raises(ValueError, match=re.escape(f"rollout_length={value!r} must be an integer >= 1 or a schedule")):
        RolloutLengthSchedule.from_value(value)


def test_rollout_length_is_one_schedule_built_from_the_users_value(tmp_path):
    """An integer or a 4-sequence (numpy integers too) is one RolloutLengthSchedule; the attribute keeps the given
    form, which is what files save, and a loaded model answers K from the same schedule."""
    constant = RolloutLengthSchedule.from_value(np.int64(3))
    assert [constant(t) for t in (-1, 0, 999_999)] == [3, 3, 3] and constant.value == 3 and type(constant.value) is int
    schedule = RolloutLengthSchedule.from_value([1, 3, 2, 6])
    assert schedule.value == (1, 3, 2, 6) and schedule == RolloutLengthSchedule.from_value((1, 3, 2, 6))
    model = tiny(MBPO, seed=0, rollout_length=[1, 3, 2, 6], n_rollouts=None)
    assert model.rollout_length == (1, 3, 2, 6) and model.rollout_schedule == schedule
    assert model.current_rollout_length == 2
    model.save(tmp_path / "m.zip")
    loaded = MBPO.load(tmp_path / "m.zip")
    assert loaded.rollout_schedule == schedule and loaded.rollout_length == (1, 3, 2, 6)
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["rollout_length"] == [1, 3, 2, 6] and "rollout_schedule" not in data, "built again on load, not saved"


def test_model_buffer_keeps_the_rollouts_of_several_refits():
    model = learned(tiny(MBPO, seed=0, model_retain_refits=2), 301)
    buf = model.model_buffer
    assert buf.buffer_size == 2 * 200 * 4
    first_n = buf.size()
    first = buf.observations[:first_n].clone()
    learned(model, 100, reset=False)
    assert model.n_model_fits == 2
    assert buf.size() == first_n + int(model.model_stats["transitions"]), "the previous refit's rollouts are kept"
    assert th.equal(buf.observations[:first_n], first)
    # The default empties it at each refit (the CausalDyna paper).
    default = learned(tiny(MBPO, seed=0), 401)
    assert default.model_buffer.size() == int(default.model_stats["transitions"])


def test_logged_timings_count_from_the_start_of_each_learn_call_as_sb3s_time_elapsed(tmp_path):
    """After load(), SB3's time/time_elapsed restarts; time/<part>_s did not (the saved totals carried over)."""
    import pandas as pd

    model = learned(tiny(MBPO, seed=0), steps=350)
    model.timings = {key: 1000.0 for key in model.timings}  # as saved after a long run
    model.save(tmp_path / "model")
    loaded = MBPO.load(tmp_path / "model", env=gym.make("PuckMass-v0"))
    loaded.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    loaded.learn(200, reset_num_timesteps=False, log_interval=1)
    rows = pd.read_csv(tmp_path / "log" / "progress.csv").dropna(subset=["time/policy_update_s"])
    parts = rows[["time/model_fit_s", "time/rollout_s", "time/policy_update_s"]].sum(axis=1)
    assert len(rows) and (parts <= rows["time/time_elapsed"] + 1).all(), rows.to_string()
    # the totals since construction are kept
    assert all(total >= 1000.0 for total in loaded.timings.values()) and loaded.timings["policy_update"] > 1000.0


def _state(model):
    """Copies of every tensor of the model's modules and optimisers (what set_parameters may change)."""
    return {name: copy.deepcopy(state) for name, state in model.get_parameters().items()}


def _same(a, b):
    if isinstance(a, th.Tensor):
        return isinstance(b, th.Tensor) and th.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_same, a, b))
    return a == b


@pytest.mark.parametrize("fault", ["ensemble shape", "missing part", "unknown part", "optimizer groups", "nan"])
def test_set_parameters_that_fails_changes_nothing(fault):
    """Validated first, applied after: a failing set_parameters leaves the policy, the ensemble, its
    normalisers and the optimisers as they were (SB3 replaced the policy and the model's normalisers first)."""
    model = learned(tiny(seed=0), 420)
    before = _state(model)
    params = {
        name: state if "optim" in name else {key: th.rand_like(value) for key, value in state.items()}
        for name, state in copy.deepcopy(before).items()
    }
    if fault == "ensemble shape":
        params["dynamics_model"]["ensemble.head.weight"] = th.zeros(1, 2, 3)
    elif fault == "missing part":
        del params["model_optimizer"]
    elif fault == "unknown part":
        params["no_such_part"] = {}
    elif fault == "nan":  # a NaN weight would make every prediction NaN (issue 37)
        next(iter(params["policy"].values())).view(-1)[0] = float("nan")
    else:
        params["model_optimizer"]["param_groups"].append(dict(params["model_optimizer"]["param_groups"][0]))
    with pytest.raises((RuntimeError, ValueError), match="nothing was changed"):
        model.set_parameters(params, exact_match=True)
    assert _same(_state(model), before)
