"""What CausalDyna and MBPO share as SB3 algorithms (and SAC where it applies): the class relations,
construction, learn / save / load / predict, seeding, TensorBoard names, reduced precision."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import MODEL_BASED, learned, tiny
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_causaldyna import MBPO, CausalDyna


def test_mbpo_is_the_base_and_causaldyna_adds_the_counterfactual_hook():
    mbpo, causaldyna = tiny(MBPO), tiny(CausalDyna)
    assert isinstance(mbpo, SAC) and not isinstance(mbpo, CausalDyna)
    assert isinstance(causaldyna, MBPO) and isinstance(causaldyna, SAC)
    assert not hasattr(mbpo, "counterfactual_ratio") and not hasattr(mbpo, "counterfactual_space")
    # one hook: everything model-based is MBPO's; CausalDyna overrides the branch start states only
    assert CausalDyna._branch_start_states is not MBPO._branch_start_states
    for name in ("train", "refit_and_rollout", "generate_rollouts", "fit_model", "_store_rollout_step", "learn"):
        assert name not in vars(CausalDyna), name


def test_causaldyna_with_no_counterfactual_rollouts_is_mbpo_bit_for_bit():
    """The paper's MBPO is CausalDyna with alpha = 0: the same seed trains the same policy and world model."""
    models = [learned(tiny(cls, seed=4, **kw), 450) for cls, kw in ((MBPO, {}), (CausalDyna, dict(counterfactual_ratio=0.0)))]
    assert models[0].n_model_fits == models[1].n_model_fits == 2
    for part in ("policy", "dynamics_model"):
        a, b = (getattr(m, part).state_dict() for m in models)
        assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a), part
    assert th.equal(models[0].model_buffer.observations, models[1].model_buffer.observations)


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_an_env_alone_builds_the_paper_defaults(cls):
    """An env object gets the constructor's defaults, the paper's settings (an env id gets its task's: test_task_settings)."""
    model = cls(gym.make("PuckMass-v0"))
    assert isinstance(model.policy, SAC.policy_aliases["MlpPolicy"])
    assert model.rollout_length == 10 and model.real_ratio == 0.2
    assert model.gradient_steps == 5 and model.learning_rate == 1e-4 and model.buffer_size == 100_000
    assert model.ensemble_size == 7 and model.n_elites == 7 and model.model_net_arch == [200, 200, 200]
    assert model.model_train_freq == 250 and model.model_learning_rate == 3e-4 and model.model_batch_size == 256
    # N_f sized to what SAC consumes between refits: 5 * 250 * 256 * 0.8 / 10.
    assert model.n_rollouts == 25_600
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
        (dict(rollout_length=0), "rollout_length=0"),
        (dict(real_ratio=0.0), "real_ratio=0.0 must be in \\(0, 1\\]"),
        (dict(real_ratio=1.2), "real_ratio"),
        (
            dict(model_kwargs=dict(ensemble_size=3, n_elites=4)),
            "model_kwargs\\['n_elites'\\]=4 must be <= model_kwargs\\['ensemble_size'\\]=3",
        ),
        (dict(property_indices={"mass": 99}), "property_indices\\['mass'\\]=99"),
        (dict(property_indices={"mass": 7, "friction": 7}), "overlap"),
        (dict(model_kwargs=dict(holdout_ratio=1.0)), "holdout_ratio"),
        (dict(optimize_memory_usage=True), "optimize_memory_usage"),
        (dict(precision="float16"), "precision='float16' must be one of \\['bfloat16', 'float32'\\]"),
        (dict(model_retain_refits=0), "model_retain_refits=0 must be an integer >= 1"),
        (dict(model_kwargs=dict(holdout_eval_size=0)), "model_kwargs\\['holdout_eval_size'\\]=0"),
        (dict(model_kwargs=dict(first_fit_max_epochs=0)), "model_kwargs\\['first_fit_max_epochs'\\]=0"),
        (dict(model_kwargs=dict(first_fit_patience=1.5)), "model_kwargs\\['first_fit_patience'\\]=1.5"),
        (dict(model_kwargs=dict(epoch_size=0)), "model_kwargs\\['epoch_size'\\]=0"),
        (dict(model_kwargs=dict(prefit_baseline=1)), "model_kwargs\\['prefit_baseline'\\]=1 must be True or False"),
    ],
)
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_bad_parameters_raise_value_error_naming_them(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls("MlpPolicy", "PuckMass-v0", **kwargs)


@pytest.mark.parametrize("cls", [*MODEL_BASED, SAC])
def test_save_load_gives_identical_predictions_and_continues(cls, tmp_path):
    model = learned(tiny(cls, seed=0), 450)
    path = tmp_path / "model.zip"
    model.save(path)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = cls.load(path, env=gym.make("PuckMass-v0"))
    assert type(loaded) is cls
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    obs = np.stack([model.env.observation_space.sample() for _ in range(16)])
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(a1, a2)
    if cls is not SAC:
        for (k1, v1), (k2, v2) in zip(
            model.dynamics_model.state_dict().items(), loaded.dynamics_model.state_dict().items(), strict=True
        ):
            assert k1 == k2 and th.equal(v1, v2)
        x = th.as_tensor(np.concatenate([obs, np.zeros((16, 2), np.float32)], 1))
        m1, _ = model.dynamics_model.ensemble(model.dynamics_model.ensemble.normalize_inputs(x).expand(3, -1, -1))
        m2, _ = loaded.dynamics_model.ensemble(loaded.dynamics_model.ensemble.normalize_inputs(x).expand(3, -1, -1))
        assert th.equal(m1, m2)
        assert loaded.model_optimizer.state_dict()["state"], "the model optimiser state is saved"
    if cls is CausalDyna:
        assert loaded.counterfactual_space == model.counterfactual_space
    loaded.set_logger(configure(None, []))
    loaded.learn(120, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 120
    if cls is not SAC:
        assert loaded.n_model_fits > model.n_model_fits, "training continues with a refit (the model buffer is not saved)"


def test_each_class_loads_only_its_own_files(tmp_path):
    """MBPO.load() of a CausalDyna file would give an 'MBPO' with counterfactual rollouts, and
    CausalDyna.load() of an MBPO file a 'CausalDyna' without them: both fail, naming the class to use."""
    for cls in MODEL_BASED:
        tiny(cls).save(tmp_path / cls.__name__)
    with pytest.raises(
        ValueError, match="holds a CausalDyna model \\(counterfactual_ratio=0.2, counterfactual_space='env'\\).*CausalDyna.load"
    ):
        MBPO.load(tmp_path / "CausalDyna.zip")
    with pytest.raises(ValueError, match="holds an MBPO model.*MBPO.load"):
        CausalDyna.load(tmp_path / "MBPO.zip")
    with open(tmp_path / "MBPO.zip", "rb") as file:  # a file object is read from its start again
        assert type(MBPO.load(file)) is MBPO
    # A CausalDyna without counterfactual rollouts is still a CausalDyna file.
    tiny(CausalDyna, counterfactual_ratio=0.0).save(tmp_path / "cd0.zip")
    with pytest.raises(ValueError, match="counterfactual_ratio=0.0, counterfactual_space='env'"):
        MBPO.load(tmp_path / "cd0.zip")


def test_files_of_version_0_1_load_into_the_right_class():
    """Version 0.1's MBPO was CausalDyna with counterfactual_ratio=0 and no M: its files load as
    MBPO (without those attributes) and, as before, as CausalDyna; its CausalDyna files do not
    load as MBPO. (tests/test_behaviour_pinned.py checks that they also train on identically.)"""
    import pinned_behaviour as pinned

    mbpo = MBPO.load(pinned.SAVED_MODELS["mbpo"])
    assert type(mbpo) is MBPO and not hasattr(mbpo, "counterfactual_ratio") and not hasattr(mbpo, "counterfactual_space_spec")
    as_cd = CausalDyna.load(pinned.SAVED_MODELS["mbpo"])
    assert as_cd.counterfactual_ratio == 0.0 and as_cd.counterfactual_space is None
    causaldyna = CausalDyna.load(pinned.SAVED_MODELS["causaldyna"])
    assert causaldyna.counterfactual_space.distributions and causaldyna.counterfactual_ratio == 0.25
    with pytest.raises(ValueError, match="holds a CausalDyna model \\(counterfactual_ratio=0.25.*load it with CausalDyna.load"):
        MBPO.load(pinned.SAVED_MODELS["causaldyna"])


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


def test_tensorboard_runs_are_named_after_the_algorithm(tmp_path):
    pytest.importorskip("tensorboard")
    for cls in MODEL_BASED:
        model = tiny(cls, learning_starts=100, tensorboard_log=str(tmp_path))
        model.learn(120)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["CausalDyna_1", "MBPO_1"]


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_learn_that_ends_within_learning_starts_warns_once(cls):
    model = tiny(cls, learning_starts=100, model_kwargs=dict(batch_size=32))
    model.set_logger(configure(None, []))
    with pytest.warns(UserWarning, match=f"{cls.__name__}.learn\\(\\) ends at 60 env steps, not past learning_starts=100"):
        model.learn(60)
    assert model.n_model_fits == 0 and model._n_updates == 0, "nothing was trained"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(30, reset_num_timesteps=False)  # still within learning_starts: said once already
        model.learn(20, reset_num_timesteps=False)  # past it: trains, says nothing
    assert not [w for w in caught if "learning_starts" in str(w.message)]
    assert model.n_model_fits == 1 and model._n_updates > 0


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


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_first_argument_that_is_neither_a_policy_nor_an_env_id_is_refused_naming_both(cls):
    with pytest.raises(
        ValueError, match=r"policy='MlpPolcy' with no env: neither a policy alias .*'MlpPolicy'.*did you mean 'MlpPolicy'\?"
    ):
        cls("MlpPolcy")
    with pytest.raises(ValueError, match=r"neither a policy alias .* nor a registered env id; did you mean 'PuckMass-v0'\?"):
        cls("PuckMas-v0")
    assert cls("PuckMass-v0", learning_starts=10).env is not None  # the sugar itself still works
