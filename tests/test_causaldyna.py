"""CausalDyna's counterfactual branches: M from the env's test distributions or given, its
validation, m_CF fixed along every branch and written as the env observes it, envs without
metadata, several envs."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import learned, tiny
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_causaldyna import CausalDyna
from sb3_causaldyna.common.rollouts import RolloutCounts
from sb3_causaldyna.evaluation import learning_curve_plan
from sb3_causaldyna_envs import Choice, Uniform


def test_m_defaults_to_the_env_test_distributions():
    model = CausalDyna("PuckMass-v0")
    assert model.counterfactual_ratio == 0.2
    # M comes from the env: the out-of-distribution mass range.
    assert model.counterfactual_space.distributions == {"mass": Uniform(1.5, 4.0)}
    assert model.counterfactual_space.indices == {"mass": 7}


def test_m_can_differ_from_the_test_distributions_which_the_evaluation_reads():
    """M is CausalDyna's own; the env's test distributions stay what the evaluation draws from."""
    env = gym.make("PuckMass-v0")
    model = tiny(env=env, counterfactual_space={"mass": Uniform(2.0, 3.0)})
    assert model.counterfactual_space.distributions == {"mass": Uniform(2.0, 3.0)}
    assert env.unwrapped.test_distributions == {"mass": Uniform(1.5, 4.0)}
    plan = learning_curve_plan(env, "ood", n_episodes=50)
    test = [v for v, w in zip(plan.values, plan.groups["test"], strict=True) if w > 0]
    assert min(test) < 2.0 and max(test) > 3.0, "the learning curve's test group draws from U[1.5, 4.0], not from M"
    # ... and an env made with other test distributions gives CausalDyna that M by default
    other = gym.make("PuckMass-v0", test_distributions={"mass": Choice((5.0,))})
    assert tiny(env=other).counterfactual_space.distributions == {"mass": Choice((5.0,))}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(counterfactual_ratio=1.5), "counterfactual_ratio=1.5 must be in \\[0, 1\\]"),
        (dict(counterfactual_ratio=-0.1), "counterfactual_ratio"),
        (dict(counterfactual_space={"mass": -1.0}), "counterfactual_space\\['mass'\\].*invalid for property 'mass'"),
        (dict(counterfactual_space={"mass": {"low": 2, "high": 1}}), "counterfactual_space"),
        (dict(counterfactual_space={"friction": Uniform(0.1, 0.2)}), "'friction'.*observation index is unknown"),
        (dict(counterfactual_space="test"), "counterfactual_space='test'"),
    ],
)
def test_bad_counterfactual_parameters_raise_value_error_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CausalDyna("MlpPolicy", "PuckMass-v0", **kwargs)


def test_counterfactual_branches_carry_m_cf_at_every_step(record_branches):
    model = tiny(counterfactual_ratio=0.25, seed=1)
    branches = record_branches(model)
    learned(model, 500)
    buf = model.model_buffer
    n = buf.size()
    assert n > 0
    mass = 7
    obs, nxt = buf.observations[:n, mass], buf.next_observations[:n, mass]
    cf, branch = buf.counterfactual[:n], branches.latest()
    assert branch.shape == (n,)
    assert th.equal(obs, nxt), "the property must not change within a step"
    real_masses = set(model.replay_buffer.observations[: model.replay_buffer.pos, 0, mass].tolist())
    seen_branches = th.unique(branch)
    assert len(seen_branches) > 100
    for b in seen_branches.tolist():
        rows = branch == b
        values = obs[rows]
        assert th.all(values == values[0]), "m must stay fixed over all K steps of a branch"
        if bool(cf[rows][0]):
            assert 1.5 <= float(values[0]) <= 4.0, "counterfactual branches carry a draw from M"
            assert float(values[0]) not in real_masses
        else:
            assert float(values[0]) in real_masses, "factual branches keep the real m"
    # The first round(alpha * N_f) branches are the counterfactual ones.
    assert th.equal(th.unique(branch[cf]), th.unique(branch[branch < 50]))
    assert model.model_stats["counterfactual_rollout_share"] == pytest.approx(0.25)
    assert model.model_stats["counterfactual_share"] == pytest.approx(float(cf.float().mean()))


@pytest.mark.parametrize("normalize", [True, False])
def test_counterfactual_mass_is_written_as_the_env_observes_it(normalize):
    """M stays in kg; the intervened observation entry is exactly what the env reports after
    ``reset(options={"mass": m_cf})``, with bound-normalised observations and without."""
    env_kwargs = {"normalize_observations": normalize}
    m_cf = (0.0617, 0.0893)
    model = tiny(
        env=make_vec_env("PushingMass-v0", n_envs=1, seed=0, env_kwargs=env_kwargs),
        counterfactual_ratio=0.5,
        counterfactual_space={"mass": Choice(m_cf)},
        learning_starts=300,
        n_rollouts=100,
        rollout_length=2,
        model_train_freq=1000,
        seed=0,
    )
    learned(model, steps=301)
    buf = model.model_buffer
    n = buf.size()
    index = gym.make("PushingMass-v0").unwrapped.observation_layout.index("mass")
    cf_values = set(buf.observations[:n][buf.counterfactual[:n], index].tolist())
    reference = gym.make("PushingMass-v0", **env_kwargs)
    expected = {m: float(reference.reset(options={"mass": m})[0][index]) for m in m_cf}
    assert cf_values == set(expected.values())
    if normalize:  # the observed value is not the mass in kg
        assert not cf_values & set(np.float32(m_cf).tolist())
    factual = buf.observations[:n][~buf.counterfactual[:n], index]
    real = th.as_tensor(model.replay_buffer.observations[: model.replay_buffer.pos, 0, index])
    assert th.isin(factual, real).all()
    # the TriFinger clock, declared in observed units, is carried forward exactly, never past the episode's end
    ((name, (step, end)),) = reference.unwrapped.observation_layout.clocks
    t = reference.unwrapped.observation_layout.index(name)
    now, nxt = buf.observations[:n, t], buf.next_observations[:n, t]
    assert th.equal(nxt, now + th.tensor(step, dtype=th.float32))
    assert bool((now > end + abs(step) / 2).all())


class NoMetadataEnv(gym.Env):
    """A 1-D point whose step size is scaled by an observed constant (index 1); no layout declared."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.s = np.array([self.np_random.uniform(-1, 1), self.np_random.uniform(0.5, 1.0)], dtype=np.float32)
        return self.s.copy(), {}

    def step(self, action):
        self.t += 1
        self.s[0] += 0.1 * float(action[0]) * self.s[1]
        return self.s.copy(), -abs(float(self.s[0])), False, self.t >= 20, {}


def test_env_without_metadata_trains_as_mbpo_with_a_warning():
    with pytest.warns(UserWarning, match="training as MBPO"):
        model = tiny(env=NoMetadataEnv())
    assert model.counterfactual_space is None and not model.use_env_reward
    learned(model, 400)
    assert model.model_stats["counterfactual_share"] == 0.0


def test_an_m_so_far_from_the_data_that_every_branch_is_invalid_warns_once_with_the_share(recwarn):
    model = learned(tiny(counterfactual_space={"mass": 1e6}, counterfactual_ratio=0.5, seed=0), 450)
    assert model.n_model_fits == 2 and model.model_stats["counterfactual_share"] == 0.0
    found = [str(w.message) for w in recwarn if "counterfactual branches" in str(w.message)]
    assert len(found) == 1, found
    assert found[0].startswith("CausalDyna: 100% of the 100 counterfactual branches of the refit at num_timesteps=301")
    assert "of the factual ones 0%" in found[0] and "Fixed(value=1000000.0)" in found[0]
    # an M within reach of the model says nothing
    learned(tiny(counterfactual_space={"mass": 4.0}, counterfactual_ratio=0.5, seed=0), 350)
    assert not [w for w in recwarn if "counterfactual branches" in str(w.message)][1:]
    # nor does a model whose factual branches fail as well (the model is at fault, not M: model/invalid_share)
    fresh = tiny()
    fresh.set_logger(configure(None, []))
    fresh._check_counterfactual_branches(RolloutCounts(10, 0, 0, 0, 0, started=5, started_counterfactual=0), 100, 50)
    assert not [w for w in recwarn if "counterfactual branches" in str(w.message)][1:]


def test_explicit_property_indices_and_space_on_a_plain_env():
    model = tiny(
        env=NoMetadataEnv(),
        property_indices={"gain": 1},
        counterfactual_space={"gain": Choice((2.0, 3.0))},
        counterfactual_ratio=0.5,
    )
    learned(model, 400)
    buf = model.model_buffer
    n = buf.size()
    cf = buf.counterfactual[:n]
    assert set(buf.observations[:n][cf, 1].tolist()) <= {2.0, 3.0}
    assert th.equal(buf.observations[:n, 1], buf.next_observations[:n, 1])
    assert model.model_stats["counterfactual_share"] > 0.3
    assert np.isfinite(model.model_stats["holdout_mse"])


def test_vec_env_with_two_envs():
    env = make_vec_env("PuckMassUnbalanced-v0", n_envs=2, seed=0)
    model = tiny(env=env, counterfactual_ratio=0.667)
    learned(model, 400)
    assert model.counterfactual_space.distributions["mass"] == Choice((0.25, 3.0))
    cf_values = model.model_buffer.observations[: model.model_buffer.size()][
        model.model_buffer.counterfactual[: model.model_buffer.size()], 7
    ]
    assert set(np.round(cf_values.numpy(), 4).tolist()) <= {0.25, 3.0}
