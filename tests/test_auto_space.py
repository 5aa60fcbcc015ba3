"""counterfactual_space="auto": M from the property values of the real data (issue 18): the sampling
rule, and CausalDyna's M rebuilt from its replay buffer at every refit, logged, saved and loaded."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from conftest import learned, tiny
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.causaldyna.auto_space import RangeExtension, auto_distribution, describe
from sb3_causaldyna.common.real_buffer import real_episode_count
from sb3_causaldyna.experiments.cell import build_model
from sb3_causaldyna.experiments.config import load_config
from sb3_causaldyna.experiments.runner import prepare_experiment
from sb3_causaldyna.experiments.settings import ExperimentSettings
from sb3_causaldyna.hyperparams.schema import parse_overrides
from sb3_causaldyna_envs import Choice


def buffer_values(values_per_episode, episode_length=40):
    return np.repeat(np.asarray(values_per_episode, dtype=np.float64), episode_length)


def test_rare_values_are_drawn_most_inverse_to_their_frequency():
    rng = np.random.default_rng(0)
    episodes = rng.choice([0.25, 1.0, 3.0], size=400, p=[0.05, 0.9, 0.05])
    dist = auto_distribution(buffer_values(episodes), n_episodes=400)
    assert isinstance(dist, Choice) and dist.values == (0.25, 1.0, 3.0)
    freq = np.array([np.mean(episodes == v) for v in dist.values])
    expected = (1 / freq) / (1 / freq).sum()
    np.testing.assert_allclose(dist.probs, expected)
    assert dist.probs[1] < 0.05 < 0.4 < min(dist.probs[0], dist.probs[2])
    # drawn with those frequencies
    draws = dist.sample(np.random.default_rng(1), size=20_000)
    for value, p in zip(dist.values, dist.probs, strict=True):
        assert abs(np.mean(draws == value) - p) < 4 * math.sqrt(p * (1 - p) / draws.size)
    # temperature 0: uniform over the values; 0.5: between
    assert auto_distribution(buffer_values(episodes), 400, temperature=0).probs == pytest.approx((1 / 3,) * 3)
    half = auto_distribution(buffer_values(episodes), 400, temperature=0.5).probs
    assert dist.probs[1] < half[1] < 1 / 3


def test_a_continuous_property_gets_the_range_beyond_what_was_seen():
    rng = np.random.default_rng(0)
    episodes = rng.uniform(0.5, 1.5, size=200)
    dist = auto_distribution(buffer_values(episodes), n_episodes=200, extension=1.0)
    low, high = episodes.min(), episodes.max()
    assert isinstance(dist, RangeExtension) and dist.log_scale and (dist.low, dist.high) == (low, high)
    draws = dist.sample(np.random.default_rng(2), size=20_000)
    below, above = draws < low, draws > high
    assert (below | above).all(), "only values the data never showed"
    assert abs(below.mean() - 0.5) < 0.02
    # log space, factor 2 each side: [low / 2, low) and (high, 2 high], uniform in log
    assert draws.min() >= low / 2 and draws.max() <= 2 * high
    np.testing.assert_allclose(np.median(np.log(draws[above] / high)), math.log(2) / 2, atol=0.02)
    assert dist.support == pytest.approx((low / 2, 2 * high))
    # a property that can be <= 0 is extended linearly
    lin = auto_distribution(buffer_values(rng.uniform(-1, 1, 50)), 50, extension=0.5)
    assert not lin.log_scale
    d = lin.sample(np.random.default_rng(3), size=5000)
    span = lin.high - lin.low
    assert d.min() >= lin.low - 0.5 * span - 1e-12 and d.max() <= lin.high + 0.5 * span + 1e-12
    assert ((d < lin.low) | (d > lin.high)).all()


def test_few_episodes_of_a_continuous_property_are_not_taken_for_a_discrete_one():
    few = np.random.default_rng(0).uniform(0.5, 1.5, size=4)
    assert isinstance(auto_distribution(buffer_values(few), n_episodes=4), RangeExtension)
    # the same 4 values recurring over 40 episodes are discrete
    assert isinstance(auto_distribution(buffer_values(np.tile(few, 10)), n_episodes=40), Choice)
    # one value (a property held fixed): M is that value
    assert auto_distribution(buffer_values([0.02] * 3), n_episodes=3).values == (0.02,)


def test_bad_input_and_description():
    with pytest.raises(ValueError, match="holds none"):
        auto_distribution(np.array([]), 0)
    with pytest.raises(ValueError, match="non-finite"):
        auto_distribution(np.array([1.0, np.nan]), 2)
    with pytest.raises(ValueError, match="needs low > 0"):
        RangeExtension(0.0, 1.0)
    with pytest.raises(ValueError, match="extension"):
        RangeExtension(0.1, 1.0, extension=0)
    assert describe(Choice((0.25, 3.0), (0.5, 0.5))) == "Choice(0.25: 0.500, 3: 0.500)"
    assert describe(RangeExtension(0.5, 1.5, 1.0)) == "RangeExtension([0.25, 0.5) | (1.5, 3] log)"


# ------------------------------------------------------------------------------------ CausalDyna(counterfactual_space="auto")
MASS = 7  # PuckMass's mass entry
#: the unbalanced puck with a less extreme mix, so that a few hundred steps hold every value
MIXED = dict(mass=Choice((0.25, 1.0, 3.0), (0.2, 0.6, 0.2)))


def buffer_masses(model) -> np.ndarray:
    rb = model.replay_buffer
    return rb.observations[: rb.pos, 0, MASS].astype(np.float64)


def branch_values(model, branches, index: int = MASS) -> tuple[np.ndarray, np.ndarray]:
    """Per branch of the latest refit: the property value it carries, and whether it is counterfactual."""
    n = model.model_buffer.size()
    branch = branches.latest().numpy()
    _, first = np.unique(branch, return_index=True)
    values = model.model_buffer.observations[:n, index].numpy()[first]
    return values, model.model_buffer.counterfactual[:n].numpy()[first]


class RefitRecorder:
    """M as the hook on the branch start states drew from it, with the buffer's masses and episode count then, refit by refit."""

    def __init__(self, model):
        self.model, self.seen = model, []
        hook = model._branch_start_states

        def recording(states):
            out = hook(states)
            m = model.counterfactual_space.distributions["mass"]
            self.seen.append((m, buffer_masses(model), real_episode_count(model.replay_buffer)))
            return out

        model._branch_start_states = recording

    def close(self):
        self.model.__dict__.pop("_branch_start_states", None)


def test_auto_m_draws_the_buffer_values_inversely_to_their_frequency(record_branches):
    model = tiny(
        env=gym.make("PuckMassUnbalanced-v0", **MIXED),
        counterfactual_space="auto",
        counterfactual_ratio=0.8,
        n_rollouts=5000,
        seed=0,
    )
    assert model.counterfactual_space.indices == {"mass": MASS} and not model.counterfactual_space.distributions
    branches = record_branches(model)
    learned(model, 301)  # one refit
    values, counts = np.unique(buffer_masses(model), return_counts=True)
    assert len(values) == 3, "precondition: the seed's first episodes hold every mass"
    dist = model.counterfactual_space.distributions["mass"]
    assert isinstance(dist, Choice) and dist.values == tuple(values.tolist())
    np.testing.assert_allclose(dist.probs, (1 / counts) / (1 / counts).sum())
    # the counterfactual branches carry those values with those probabilities
    carried, cf = branch_values(model, branches)
    drawn = carried[cf]
    assert drawn.size > 3500 and set(drawn.tolist()) <= set(np.float32(values).tolist())
    for value, p in zip(values, dist.probs, strict=True):
        share = np.mean(drawn == np.float32(value))
        assert abs(share - p) < 4 * math.sqrt(p * (1 - p) / drawn.size), (value, share, p)
    # the factual branches keep the real masses, at the buffer's frequencies (the most common mass most)
    factual = carried[~cf]
    assert np.mean(factual == 1.0) > 0.4 > np.mean(drawn == 1.0)


def test_auto_m_is_rebuilt_and_logged_at_every_refit(tmp_path):
    model = tiny(
        env=gym.make("PuckMassUnbalanced-v0", **MIXED), counterfactual_space="auto", counterfactual_temperature=0.5, seed=1
    )
    recorder = RefitRecorder(model)
    model.set_logger(configure(str(tmp_path), ["csv", "log"]))
    model.learn(650)  # refits at steps 301, 401, 501, 601
    recorder.close()
    assert len(recorder.seen) == model.n_model_fits == 4
    for m, masses, n_episodes in recorder.seen:
        assert m == auto_distribution(masses, n_episodes, temperature=0.5), "M is the buffer's at that refit"
    assert all(a[0] != b[0] for a, b in itertools.pairwise(recorder.seen)), "the buffer changed, so did M"
    # logged: the weight of every value, the whole M (not on the console), the disagreement per branch type
    log = pd.read_csv(tmp_path / "progress.csv")
    last = log.iloc[-1]
    final = model.counterfactual_space.distributions["mass"]
    for value, p in zip(final.values, final.probs, strict=True):
        assert last[f"counterfactual/mass={value:.6g}"] == pytest.approx(p)
    assert last["counterfactual/mass"] == describe(final)
    assert np.isfinite(last["model/disagreement_counterfactual"]) and np.isfinite(last["model/disagreement_factual"])
    console = (tmp_path / "log.txt").read_text()
    assert "mass=0.25" in console and "Choice(" not in console


def test_the_branch_start_hook_only_intervenes_and_m_is_rebuilt_in_the_step_before_the_rollouts():
    """_branch_start_states is a query: with "auto" it draws from M and changes nothing else (it rebuilt M before);
    _prepare_rollouts, the step between a refit's fit and its rollouts, rebuilds M from the buffer."""
    model = learned(tiny(env=gym.make("PuckMassUnbalanced-v0", **MIXED), counterfactual_space="auto", seed=0), 301)
    space, logged = model.counterfactual_space, dict(model.logger.name_to_value)
    states = th.as_tensor(model.replay_buffer.observations[:50, 0])
    for _ in range(2):
        out, n_cf = model._branch_start_states(states.clone())
        assert n_cf == 10 and model.counterfactual_space is space and model.logger.name_to_value == logged
        assert set(out[:n_cf, MASS].tolist()) <= set(space.distributions["mass"].values)
    learned(model, 40, reset=False)  # more real data, no refit
    assert model.counterfactual_space is space
    model._prepare_rollouts()
    rebuilt = model.counterfactual_space.distributions["mass"]
    assert model.counterfactual_space is not space
    assert rebuilt == auto_distribution(buffer_masses(model), real_episode_count(model.replay_buffer))


def test_auto_m_of_a_continuous_property_lies_beyond_the_seen_range(record_branches):
    model = tiny(counterfactual_space="auto", counterfactual_ratio=0.5, counterfactual_extension=0.5, seed=0)
    branches = record_branches(model)
    learned(model, 301)
    masses = buffer_masses(model)
    dist = model.counterfactual_space.distributions["mass"]
    assert isinstance(dist, RangeExtension) and (dist.low, dist.high) == (masses.min(), masses.max())
    assert dist.extension == 0.5 and dist.log_scale
    carried, cf = branch_values(model, branches)
    drawn = carried[cf].astype(np.float64)
    assert drawn.size > 50
    assert ((drawn < masses.min()) | (drawn > masses.max())).all(), "only masses the data never showed"
    low, high = dist.support
    assert low == pytest.approx(masses.min() / 1.5) and high == pytest.approx(masses.max() * 1.5)
    assert (drawn >= np.float32(low)).all() and (drawn <= np.float32(high)).all()
    assert set(carried[~cf].tolist()) <= set(np.float32(masses).tolist())


def test_auto_m_is_in_physical_units_where_the_env_normalises_its_observations(record_branches):
    model = tiny(
        env=make_vec_env("PushingMass-v0", n_envs=1, seed=0),
        counterfactual_space="auto",
        counterfactual_ratio=0.5,
        n_rollouts=100,
        rollout_length=2,
        model_train_freq=1000,
        seed=0,
    )
    branches = record_branches(model)
    learned(model, 301)
    layout = gym.make("PushingMass-v0").unwrapped.observation_layout
    i_mass, i_friction = layout.index("mass"), layout.index("friction")
    observed = model.replay_buffer.observations[: model.replay_buffer.pos, 0]
    kg = layout.property_from_observation("mass", observed[:, i_mass])
    dist = model.counterfactual_space.distributions
    assert isinstance(dist["mass"], RangeExtension) and (dist["mass"].low, dist["mass"].high) == (kg.min(), kg.max())
    assert 0.015 <= kg.min() < kg.max() <= 0.045, "the training range in kg, not the observed [-1, 1] values"
    assert dist["friction"] == Choice((float(layout.property_from_observation("friction", observed[0, i_friction])),))
    mass, cf = branch_values(model, branches, i_mass)
    drawn_kg = layout.property_from_observation("mass", mass[cf])
    assert drawn_kg.size > 20 and ((drawn_kg < kg.min() - 1e-6) | (drawn_kg > kg.max() + 1e-6)).all()
    friction, _ = branch_values(model, branches, i_friction)
    assert (friction == observed[0, i_friction]).all(), "the one friction seen is written back as the env observes it"


def test_auto_m_and_its_options_survive_save_and_load_and_keep_refreshing(tmp_path):
    model = tiny(
        env=gym.make("PuckMassUnbalanced-v0", **MIXED), counterfactual_space="auto", counterfactual_temperature=0.5, seed=2
    )
    learned(model, 450)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = CausalDyna.load(tmp_path / "model", env=gym.make("PuckMassUnbalanced-v0", **MIXED))
    assert loaded.counterfactual_space == model.counterfactual_space and loaded.counterfactual_space.distributions
    assert loaded.counterfactual_space_spec == "auto" and loaded.counterfactual_temperature == 0.5
    loaded.load_replay_buffer(tmp_path / "buffer")
    recorder = RefitRecorder(loaded)
    learned(loaded, 120, reset=False)
    recorder.close()
    assert loaded.n_model_fits > model.n_model_fits and recorder.seen
    m, masses, n_episodes = recorder.seen[-1]
    assert m == auto_distribution(masses, n_episodes, temperature=0.5) != model.counterfactual_space.distributions["mass"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(counterfactual_temperature=-1), "counterfactual_temperature=-1 must be a finite number >= 0"),
        (dict(counterfactual_temperature=float("nan")), "counterfactual_temperature=nan"),
        (dict(counterfactual_temperature="high"), "counterfactual_temperature='high'"),
        (dict(counterfactual_extension=0), "counterfactual_extension=0 must be a finite number > 0"),
        (dict(counterfactual_extension=float("inf")), "counterfactual_extension=inf"),
        (dict(counterfactual_max_distinct=0), "counterfactual_max_distinct=0 must be an integer >= 1"),
        (dict(counterfactual_max_distinct=2.5), "counterfactual_max_distinct=2.5"),
        (
            dict(counterfactual_space="env", counterfactual_temperature=0.5),
            "counterfactual_temperature=0.5 applies only to counterfactual_space='auto', not to counterfactual_space='env'",
        ),
        (dict(counterfactual_space=None, counterfactual_extension=2.0), "counterfactual_extension=2.0 applies only to"),
        (dict(counterfactual_space="Auto"), "counterfactual_space='Auto': allowed are 'env' .*'auto'"),
    ],
)
def test_bad_auto_parameters_raise_value_error_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CausalDyna("MlpPolicy", "PuckMass-v0", **{"counterfactual_space": "auto", **kwargs})


def test_mbpo_refuses_the_auto_options():
    with pytest.raises(ValueError, match="counterfactual_temperature=1.0: MBPO has no counterfactual rollouts"):
        MBPO("PuckMass-v0", counterfactual_temperature=1.0)


def test_the_experiment_runner_takes_auto_for_causaldyna_and_checks_its_options_before_running(tmp_path):
    """``--hyperparams counterfactual_space=auto``: CausalDyna's cells use it, MBPO's do not get it."""
    overrides = parse_overrides(["gradient_steps=1", "counterfactual_space=auto", "counterfactual_temperature=0.5"])
    plan = prepare_experiment(
        ExperimentSettings(
            "unbalanced", "PuckMass-v0", tmp_path / "exp", algos=["causaldyna", "mbpo"], seeds=[0, 1], hyperparams=overrides
        )
    )
    entries = {spec.config.algo: spec.config.entry for spec in plan.specs}
    assert entries["causaldyna"]["counterfactual_space"] == "auto" and entries["causaldyna"]["counterfactual_temperature"] == 0.5
    assert "counterfactual_space" not in entries["mbpo"] and entries["mbpo"]["gradient_steps"] == 1
    config = next(spec.config for spec in plan.specs if spec.config.algo == "causaldyna")
    model = build_model(config, make_vec_env(plan.env_id, n_envs=1, seed=0), seed=0, device="cpu")
    assert model.auto_counterfactual_space and model.counterfactual_temperature == 0.5
    assert not (tmp_path / "exp").exists(), "prepare_experiment writes nothing"
    with pytest.raises(ValueError, match="counterfactual_temperature=-1 must be a finite number >= 0"):
        prepare_experiment(
            ExperimentSettings(
                "ood",
                "PuckMass-v0",
                tmp_path / "bad",
                algos=["causaldyna"],
                seeds=[0],
                hyperparams={**overrides, "counterfactual_temperature": -1},
            )
        )
    # the auto options do not apply to MBPO (a YAML entry that gives them fails, naming the key)
    with pytest.raises(ValueError, match="key 'counterfactual_extension' does not apply to mbpo"):
        load_config("mbpo", "PuckMass-v0", {"counterfactual_extension": 1.0})


def test_episode_count_of_a_replay_buffer():
    """Episode ends (terminations and time-outs) plus the episode each env is still in, also once the buffer wrapped."""
    rb = ReplayBuffer(12, gym.spaces.Box(-1, 1, (1,)), gym.spaces.Box(-1, 1, (1,)), n_envs=2)  # 6 steps of 2 envs
    assert real_episode_count(rb) == 0
    obs, action = np.zeros((2, 1), np.float32), np.zeros((2, 1), np.float32)
    # env 0: ends at steps 2 and 4, runs on; env 1: ends at step 5 (its last)
    for dones in [(0, 0), (0, 0), (1, 0), (0, 0), (1, 0), (0, 1)]:
        rb.add(obs, obs, action, np.zeros(2), np.array(dones, dtype=bool), [{}, {}])
    assert real_episode_count(rb) == 3 + 1
    rb.add(obs, obs, action, np.zeros(2), np.array([0, 0], dtype=bool), [{}, {}])  # wraps: drops the first step
    assert real_episode_count(rb) == 3 + 2
