"""CausalDyna / MBPO as SB3 algorithms: construction, validation, counterfactual branches, the
real/model mix, refits, save/load, seeding."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.buffers import MixedReplayView, ModelReplayBuffer
from sb3_causaldyna_envs import Choice, Uniform

th.set_num_threads(1)

TINY = dict(
    learning_starts=300,
    gradient_steps=1,
    batch_size=64,
    ensemble_size=3,
    n_elites=2,
    model_net_arch=(32, 32),
    model_train_freq=100,
    rollout_length=4,
    n_rollouts=200,
    model_max_epochs=3,
    model_epoch_size=512,
    policy_kwargs=dict(net_arch=[32, 32]),
)


def tiny(cls=CausalDyna, env="PuckMass-v0", **kwargs):
    return cls("MlpPolicy", env, **{**TINY, **kwargs})


def test_env_id_alone_builds_the_paper_defaults():
    model = CausalDyna("PuckMass-v0")
    assert isinstance(model.policy, SAC.policy_aliases["MlpPolicy"])
    assert model.counterfactual_ratio == 0.2 and model.rollout_length == 10 and model.real_ratio == 0.2
    assert model.gradient_steps == 5 and model.learning_rate == 1e-4 and model.buffer_size == 100_000
    assert model.ensemble_size == 7 and model.n_elites == 7 and model.model_net_arch == [200, 200, 200]
    assert model.model_train_freq == 250 and model.model_learning_rate == 3e-4 and model.model_batch_size == 256
    # N_f sized to what SAC consumes between refits: 5 * 250 * 256 * 0.8 / 10.
    assert model.n_rollouts == 25_600
    # M comes from the env: the out-of-distribution mass range.
    assert model.counterfactual_space.distributions == {"mass": Uniform(1.5, 4.0)}
    assert model.counterfactual_space.indices == {"mass": 7}
    assert model.use_env_reward
    # position and velocity are predicted; goal and mass are copied; time_left is a clock (-dt per step).
    assert model.constant_mask.tolist() == [False] * 5 + [True] * 3
    assert model.clocks == {0: (-0.1, 0.0)} and model.dynamics_model.dynamic_idx.tolist() == [1, 2, 3, 4]
    # The first fit runs to convergence; warm refits keep their caps; the holdout honours the ratio.
    assert (model.model_first_fit_max_epochs, model.model_first_fit_patience) == (300, 5)
    assert (model.model_max_epochs, model.model_epoch_size, model.model_patience) == (6, 4000, 2)
    assert (model.holdout_ratio, model.model_holdout_eval_size, model.model_retain_refits) == (0.2, 5000, 1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(counterfactual_ratio=1.5), "counterfactual_ratio=1.5 must be in \\[0, 1\\]"),
        (dict(counterfactual_ratio=-0.1), "counterfactual_ratio"),
        (dict(rollout_length=0), "rollout_length=0"),
        (dict(real_ratio=0.0), "real_ratio=0.0 must be in \\(0, 1\\]"),
        (dict(real_ratio=1.2), "real_ratio"),
        (dict(ensemble_size=3, n_elites=4), "n_elites=4 must be <= ensemble_size=3"),
        (dict(property_indices={"mass": 99}), "property_indices\\['mass'\\]=99"),
        (dict(property_indices={"mass": 7, "friction": 7}), "overlap"),
        (dict(counterfactual_space={"mass": -1.0}), "counterfactual_space\\['mass'\\].*invalid for property 'mass'"),
        (dict(counterfactual_space={"mass": {"low": 2, "high": 1}}), "counterfactual_space"),
        (dict(counterfactual_space={"friction": Uniform(0.1, 0.2)}), "'friction'.*observation index is unknown"),
        (dict(counterfactual_space="test"), "counterfactual_space='test'"),
        (dict(holdout_ratio=1.0), "holdout_ratio"),
        (dict(optimize_memory_usage=True), "optimize_memory_usage"),
        (dict(precision="float16"), "precision='float16' must be one of \\['bfloat16', 'float32'\\]"),
    ],
)
def test_bad_parameters_raise_value_error_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CausalDyna("MlpPolicy", "PuckMass-v0", **kwargs)


def test_mbpo_is_causaldyna_without_counterfactuals():
    model = MBPO("PuckMass-v0")
    assert model.counterfactual_ratio == 0.0 and model.counterfactual_space is None
    with pytest.raises(ValueError, match="counterfactual_ratio=0.5: MBPO"):
        MBPO("PuckMass-v0", counterfactual_ratio=0.5)


def learned(model, steps=500):
    model.set_logger(configure(None, []))
    model.learn(steps)
    return model


def test_counterfactual_branches_carry_m_cf_at_every_step():
    model = learned(tiny(counterfactual_ratio=0.25, seed=1))
    buf = model.model_buffer
    n = buf.size()
    assert n > 0
    mass = 7
    obs, nxt = buf.observations[:n, mass], buf.next_observations[:n, mass]
    cf, branch = buf.counterfactual[:n], buf.rollout_index[:n]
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


@pytest.mark.parametrize("real_ratio", [0.2, 0.5, 1.0])
def test_batches_mix_real_and_model_data_at_real_ratio(real_ratio):
    model = tiny()
    real = model.replay_buffer
    for _ in range(50):
        o = np.zeros((1, 8), dtype=np.float32)
        real.add(o, o, np.zeros((1, 2), np.float32), np.zeros(1), np.zeros(1), [{}])
    mbuf = ModelReplayBuffer(100, 8, 2)
    ones = th.ones(100, 8)
    mbuf.add_batch(ones, th.ones(100, 2), ones, th.ones(100), th.zeros(100), th.zeros(100, dtype=th.bool), th.arange(100))
    view = MixedReplayView(real, mbuf, real_ratio, 0.99)
    batch = view.sample(200)
    from_model = (batch.observations[:, 0] == 1).sum().item()
    assert from_model == 200 - round(real_ratio * 200)
    assert batch.observations.shape == (200, 8) and batch.rewards.shape == (200, 1)
    mbuf.reset()
    assert (view.sample(64).observations == 0).all(), "with an empty model buffer, batches are real data only"


def test_model_buffer_is_replaced_at_each_refit():
    model = tiny(model_train_freq=100, seed=0)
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


def test_save_load_gives_identical_predictions_and_continues(tmp_path):
    model = learned(tiny(seed=0), 450)
    path = tmp_path / "cd.zip"
    model.save(path)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = CausalDyna.load(path, env=gym.make("PuckMass-v0"))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    obs = np.stack([model.env.observation_space.sample() for _ in range(16)])
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(a1, a2)
    for (k1, v1), (k2, v2) in zip(
        model.dynamics_model.state_dict().items(), loaded.dynamics_model.state_dict().items(), strict=True
    ):
        assert k1 == k2 and th.equal(v1, v2)
    x = th.as_tensor(np.concatenate([obs, np.zeros((16, 2), np.float32)], 1))
    m1, _ = model.dynamics_model.ensemble(model.dynamics_model.ensemble.normalize_inputs(x).expand(3, -1, -1))
    m2, _ = loaded.dynamics_model.ensemble(loaded.dynamics_model.ensemble.normalize_inputs(x).expand(3, -1, -1))
    assert th.equal(m1, m2)
    assert loaded.model_optimizer.state_dict()["state"], "the model optimiser state is saved"
    assert loaded.counterfactual_space == model.counterfactual_space
    loaded.set_logger(configure(None, []))
    loaded.learn(120, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 120
    assert loaded.n_model_fits > model.n_model_fits, "training continues with a refit (the model buffer is not saved)"


def test_seeded_runs_repeat_exactly():
    params = []
    for _ in range(2):
        model = learned(tiny(seed=7), 420)
        params.append(
            [p.detach().clone() for p in model.policy.parameters()]
            + [p.detach().clone() for p in model.dynamics_model.parameters()]
        )
    for a, b in zip(*params, strict=True):
        assert th.equal(a, b)


def test_bfloat16_precision_computes_in_bf16_keeps_float32_state_and_is_saved(tmp_path):
    fp32 = learned(tiny(seed=3), 420)
    bf16 = learned(tiny(seed=3, precision="bfloat16"), 420)
    assert bf16.compute_dtype == th.bfloat16 and fp32.compute_dtype is None
    tensors = [*bf16.policy.parameters(), *bf16.dynamics_model.parameters(), bf16.model_buffer.observations]
    assert all(t.dtype == th.float32 for t in tensors), "parameters and buffers stay float32"
    assert bf16.n_model_fits >= 2 and np.isfinite(bf16.model_stats["holdout_mse"])
    # Same seed, same data up to the first update: only the compute precision differs, and it shows.
    diff = max(float((a - b).abs().max()) for a, b in zip(fp32.actor.parameters(), bf16.actor.parameters(), strict=True))
    assert 0 < diff < 0.5, diff
    bf16.save(tmp_path / "bf16.zip")
    assert CausalDyna.load(tmp_path / "bf16.zip", env=gym.make("PuckMass-v0")).precision == "bfloat16"


class NoMetadataEnv(gym.Env):
    """A 1-D point whose step size is scaled by an observed constant (index 1); no layout declared."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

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
