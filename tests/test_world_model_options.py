"""The world model's options: property features, the property-linear ensemble, rewards judged on the
mean prediction, deterministic rollouts and periodic re-initialisation."""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

import sb3_causaldyna_envs  # noqa: F401
from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.dynamics.features import InputFeatures
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.common.model_env import ModelEnv
from sb3_causaldyna.common.observation_roles import resolve_observation_roles
from sb3_causaldyna.hyperparams.schema import merge_overrides
from sb3_causaldyna_envs.layout import ObservationLayout

# [position, velocity, mass]: v' = v + 0.1 (2 a / m - 0.5 v), p' = p + 0.1 v' (the puck's law, one axis)
MASK = np.array([False, False, True])


def force_over_mass(n: int, rng: np.random.Generator, low: float = 0.5, high: float = 1.5):
    obs = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(low, high, n)], 1).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    nxt = obs.copy()
    nxt[:, 1] = obs[:, 1] + 0.1 * (2.0 * act[:, 0] / obs[:, 2] - 0.5 * obs[:, 1])
    nxt[:, 0] = obs[:, 0] + 0.1 * nxt[:, 1]
    return [th.as_tensor(a) for a in (obs, act, nxt, np.zeros(n, np.float32))]


def fitted(rng, **kwargs) -> DynamicsModel:
    th.manual_seed(0)
    model = DynamicsModel(3, 1, MASK, learn_reward=False, n_members=3, n_elites=3, net_arch=(64, 64), **kwargs)
    model.fit(
        *force_over_mass(3000, rng), th.optim.Adam(model.parameters(), lr=1e-3), rng, epoch_size=None, max_epochs=100, patience=10
    )
    return model


def push_response(model: DynamicsModel, mass: float) -> float:
    """The elite-mean velocity change of a full push from rest."""
    obs, act = th.tensor([[0.0, 0.0, mass]]), th.tensor([[1.0]])
    nxt, _, _ = model.predictor().step(obs.expand(3, -1), act.expand(3, -1), deterministic=True)
    return float((nxt[:, 1] - obs[0, 1]).mean())


def test_input_features_transform_the_physical_value_of_a_normalised_entry():
    # observed = physical * 20 - 1 (mass bounds [0, 0.1] kg)
    features = InputFeatures({2: ("inverse", 20.0, -1.0), 0: ("identity", 1.0, 0.0)})
    obs = th.tensor([[0.3, 0.4, 0.05 * 20 - 1], [0.1, 0.2, 0.02 * 20 - 1]])
    out = features(obs)
    th.testing.assert_close(out[:, 2], th.tensor([1 / 0.05, 1 / 0.02]))
    assert th.equal(out[:, :2], obs[:, :2]) and list(features.spec) == [2]
    assert not th.equal(obs[:, 2], out[:, 2]), "the caller's tensor is not changed"
    with pytest.raises(ValueError, match="'cube'"):
        InputFeatures({2: ("cube", 1.0, 0.0)})


def test_a_property_linear_model_extrapolates_force_over_mass_to_unseen_masses():
    """Trained on m in [0.5, 1.5]: affine in 1/m, the response to a push at m = 3 and 4 is the law's
    (within 15%); the same network fed m as an input misses m = 4 by more than that."""
    linear = fitted(np.random.default_rng(0), linear_features={2: ("inverse", 1.0, 0.0)})
    assert linear.ensemble.n_linear == 1 and linear.ensemble.net_input_dim == 3  # [p, v, a]
    plain = fitted(np.random.default_rng(0))
    for mass in (1.0, 3.0, 4.0):
        truth = 0.2 / mass
        assert abs(push_response(linear, mass) - truth) < 0.15 * truth, (mass, push_response(linear, mass))
    assert abs(push_response(plain, 4.0) - 0.05) > 0.15 * 0.05, push_response(plain, 4.0)


def test_the_linear_predictor_equals_the_ensemble_forward():
    rng = np.random.default_rng(1)
    model = DynamicsModel(
        3, 1, MASK, learn_reward=True, n_members=3, n_elites=2, net_arch=(16,), linear_features={2: ("inverse", 1.0, 0.0)}
    )
    obs, act, nxt, rew = force_over_mass(600, rng)
    model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=2)
    ens = model.ensemble
    next_obs, reward, _ = model.predictor().step(obs[:4], act[:4], deterministic=True)
    for rows, member in ((slice(0, 2), 0), (slice(2, 4), 1)):
        mean, _ = ens(ens.normalize_inputs(model.model_inputs(obs[rows], act[rows]))[None], ens.elites[member : member + 1])
        target = mean[0] * ens.target_std + ens.target_mean
        th.testing.assert_close(next_obs[rows, :2], obs[rows, :2] + target[:, :2], atol=1e-5, rtol=1e-5)
        th.testing.assert_close(reward[rows], target[:, 2], atol=1e-5, rtol=1e-5)
    # mse() (the holdout error) runs the same mean through its own path
    x = ens.normalize_inputs(model.model_inputs(obs, act))
    y = (model.targets(obs, nxt, rew) - ens.target_mean) / ens.target_std
    mean, _ = ens(x.expand(3, -1, -1))
    th.testing.assert_close(ens.mse(x, y, chunk=100), ((mean - y) ** 2).mean(-1).mean(-1), rtol=1e-5, atol=1e-6)


def test_model_env_judges_rewards_and_terminations_on_the_mean_but_stores_the_sample():
    rng = np.random.default_rng(2)
    model = DynamicsModel(3, 1, MASK, learn_reward=False, n_members=2, n_elites=2, net_arch=(16,))
    model.fit(*force_over_mass(500, rng), th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=2)
    seen = {}

    def reward(obs, action, next_obs):
        seen["reward"] = next_obs
        return next_obs[:, 0]

    def terminated(obs, action, next_obs):
        seen["terminated"] = next_obs
        return next_obs[:, 0] > 10

    obs, act = force_over_mass(64, rng)[:2]
    box = spaces.Box(-1.0, 1.0, (1,), np.float32)
    th.manual_seed(0)
    step = ModelEnv(model.predictor(), box, reward, terminated, reward_from="mean").step(obs, act)
    mean, _, _ = model.predictor().step(obs, act, deterministic=True)
    th.testing.assert_close(step.rewards, mean[:, 0])
    assert th.equal(seen["terminated"], seen["reward"])
    assert (step.next_obs[:, :2] - mean[:, :2]).abs().max() > 1e-4, "the stored next state stays sampled"
    th.manual_seed(0)
    sampled = ModelEnv(model.predictor(), box, reward, terminated).step(obs, act)
    assert th.equal(sampled.next_obs, step.next_obs), "the same draw"
    th.testing.assert_close(sampled.rewards, sampled.next_obs[:, 0])
    deterministic = ModelEnv(model.predictor(), box, reward, terminated, deterministic=True).step(obs, act)
    assert th.equal(deterministic.next_obs, mean)
    with pytest.raises(ValueError, match="reward_from='median'"):
        ModelEnv(model.predictor(), box, reward, reward_from="median")


def test_layout_property_features_are_checked_and_resolved():
    layout = ObservationLayout.build(
        [("x", 1), ("mass", 1)], properties=["mass"], bounds={"mass": (0.0, 0.1)}, property_features={"mass": "inverse"}
    )
    assert layout.property_feature("mass") == "inverse"
    roles = resolve_observation_roles(2, layout, property_features="env")
    assert roles.input_features == {1: ("inverse", 20.0, -1.0)}
    assert resolve_observation_roles(2, layout).input_features == {}
    assert resolve_observation_roles(2, layout).property_features == {1: ("identity", 20.0, -1.0)}
    with pytest.raises(ValueError, match="property_features"):
        ObservationLayout.build([("x", 1), ("mass", 1)], properties=["mass"], property_features={"x": "inverse"})
    with pytest.raises(ValueError, match="'square'"):
        ObservationLayout.build([("x", 1), ("mass", 1)], properties=["mass"], property_features={"mass": "square"})
    with pytest.raises(ValueError, match="property_features"):
        resolve_observation_roles(2, layout, property_features={"size": "log"})


SMALL = dict(
    learning_starts=300,
    model_kwargs=dict(first_fit_max_epochs=20, net_arch=[16, 16]),
    policy_kwargs=dict(net_arch=[16]),
    batch_size=64,
    gradient_steps=1,
    verbose=0,
)


def small(**model_kwargs: Any) -> dict[str, Any]:
    """:data:`SMALL` with ``model_kwargs`` updated key by key."""
    return merge_overrides(SMALL, {"model_kwargs": model_kwargs})


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(model_kwargs=dict(reward_from="median")), "model_kwargs\\['reward_from'\\]='median'"),
        (dict(model_kwargs=dict(property_structure="product")), "model_kwargs\\['property_structure'\\]='product'"),
        (dict(model_kwargs=dict(property_features="physics")), "model_kwargs\\['property_features'\\]='physics'"),
        (dict(model_kwargs=dict(property_features=3)), "model_kwargs\\['property_features'\\]=3"),
        (dict(model_kwargs=dict(reinit_freq=0)), "model_kwargs\\[.reinit_freq.\\]=0"),
        (dict(model_kwargs=dict(deterministic_rollouts="yes")), "model_kwargs\\['deterministic_rollouts'\\]='yes'"),
    ],
)
def test_bad_model_options_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MBPO(gym.make("PuckMass-v0"), **merge_overrides(SMALL, kwargs))


def test_causaldyna_with_a_linear_model_saves_and_loads_its_structure(tmp_path):
    model = CausalDyna(
        gym.make("PuckMass-v0"), **small(property_features="env", property_structure="linear", reward_from="mean"), seed=0
    )
    mass = gym.make("PuckMass-v0").unwrapped.observation_layout.index("mass")
    assert model.linear_features == {mass: ("inverse", 1.0, 0.0)} and model.input_features == {}
    model.learn(600)
    obs = th.as_tensor(model.replay_buffer.observations[:5, 0])
    act = th.as_tensor(model.replay_buffer.actions[:5, 0])
    before, _, _ = model.dynamics_model.predictor().step(obs, act, deterministic=True)
    model.save(tmp_path / "m.zip")
    loaded = CausalDyna.load(tmp_path / "m.zip", env=model.env)
    assert loaded.linear_features == model.linear_features and loaded.dynamics_model.ensemble.n_linear == 1
    after, _, _ = loaded.dynamics_model.predictor().step(obs, act, deterministic=True)
    assert th.equal(before, after)


def test_reinit_freq_starts_the_ensemble_afresh_and_fits_it_to_convergence():
    model = MBPO(
        gym.make("PuckMass-v0"),
        **small(first_fit_max_epochs=7, reinit_freq=2),
        model_train_freq=100,
        seed=0,
    )
    ensemble, fit = model.dynamics_model.ensemble, model.dynamics_model.fit
    max_epochs, changed, fresh_optimizer = [], [], []

    def spy_fit(*args, **kwargs):
        max_epochs.append(kwargs["max_epochs"])
        fresh_optimizer.append(not model.model_optimizer.state)
        return fit(*args, **kwargs)

    reset = ensemble.reset_parameters

    def spy_reset():
        before = ensemble.hidden[0].weight.detach().clone()
        reset()
        changed.append(not th.equal(before, ensemble.hidden[0].weight))

    model.dynamics_model.fit, ensemble.reset_parameters = spy_fit, spy_reset
    model.learn(800)
    # Fits at 301, 401, ...: the first and every second after it are fresh, to convergence (7 epochs max).
    assert len(max_epochs) == 5 and max_epochs == [7, 6, 7, 6, 7], max_epochs
    assert changed == [True, True] and fresh_optimizer == [True, False, True, False, True]


def test_derived_entries_are_recomputed_not_predicted():
    """Entry 2 is x + v (a known function of the others): the model predicts 2 entries, and every
    predicted state carries the function's value exactly."""
    rng = np.random.default_rng(3)
    obs, act, nxt, rew = force_over_mass(400, rng)
    obs, nxt = (th.cat([t[:, :2], t[:, :2].sum(1, keepdim=True), t[:, 2:]], 1) for t in (obs, nxt))
    mask = np.array([False, False, False, True])
    model = DynamicsModel(4, 1, mask, learn_reward=False, n_members=2, n_elites=2, net_arch=(16,), derived_indices=[2])
    assert model.n_dynamic == 2
    model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=2)

    def derive(o):
        out = o.clone()
        out[:, 2] = o[:, 0] + o[:, 1]
        return out

    pred, _, _ = model.predictor(derive=derive).step(obs[:50], act[:50])
    assert th.equal(pred[:, 2], pred[:, 0] + pred[:, 1])
    with pytest.raises(ValueError, match="derive=None"):
        model.predictor()
    with pytest.raises(ValueError, match="derived_indices"):
        DynamicsModel(4, 1, mask, learn_reward=False, derived_indices=[3])
    with pytest.raises(ValueError, match="derived"):
        ObservationLayout.build([("x", 1), ("mass", 1)], properties=["mass"], derived=["mass"])


def test_trifinger_fingertips_are_the_forward_kinematics_of_the_predicted_joints():
    model = MBPO(gym.make("PushingMass-v0"), **small(derived_entries="env"))
    env = model.env.envs[0].unwrapped
    layout = env.observation_layout
    tips, joints = layout.slice("fingertip_positions"), layout.slice("joint_positions")
    assert model.derived_indices == list(range(tips.start, tips.stop))
    assert model.dynamics_model.n_dynamic == MBPO(gym.make("PushingMass-v0"), **SMALL).dynamics_model.n_dynamic - 9
    obs = th.as_tensor(np.stack([env.reset(seed=s)[0] for s in range(8)]))
    model._resolve_transition_fns()
    pred, _, _ = model.dynamics_model.predictor(derive=model._derive_fn).step(obs, th.zeros(8, 9))
    physical = layout.to_physical(pred.numpy())
    from sb3_causaldyna_envs.trifinger.kinematics import fingertip_positions

    np.testing.assert_allclose(physical[:, tips], fingertip_positions(physical[:, joints]), atol=1e-5)
    assert not np.allclose(pred[:, joints].numpy(), obs[:, joints].numpy()), "an untrained model moves the joints"
    with pytest.raises(ValueError, match="model_kwargs\\['derived_entries'\\]='all'"):
        MBPO(gym.make("PushingMass-v0"), **small(derived_entries="all"))


def test_options_with_nothing_to_act_on_warn():
    with pytest.warns(
        UserWarning, match="model_kwargs\\['derived_entries'\\]='env' \\(the env layout declares no derived entry\\)"
    ):
        MBPO(gym.make("PuckMass-v0"), **small(derived_entries="env"))
    with pytest.warns(UserWarning, match="model_kwargs\\['property_features'\\]=\\{'mass': 'identity'\\}"):
        MBPO(gym.make("PuckMass-v0"), **small(property_features={"mass": "identity"}))


# ------------------------------------------------------------------------------------- model_kwargs
@pytest.mark.parametrize("cls", [MBPO, CausalDyna])
def test_former_flat_model_arguments_are_refused_with_a_pointer(cls, tmp_path):
    with pytest.raises(ValueError, match=r"^model_epoch_size=512: .*model_kwargs=dict\(epoch_size=512\)$"):
        cls("PuckMass-v0", model_epoch_size=512)
    with pytest.raises(ValueError, match=r"^ensemble_size=3: .*model_kwargs=dict\(ensemble_size=3\)$"):
        cls("PuckMass-v0", ensemble_size=3)
    with pytest.raises(ValueError, match=r"unknown key 'model_patience'; did you mean 'patience'\?"):
        cls(gym.make("PuckMass-v0"), model_kwargs=dict(model_patience=3))
    with pytest.raises(ValueError, match=r"unknown key 'epoch_sise'; did you mean 'epoch_size'\?"):
        cls(gym.make("PuckMass-v0"), model_kwargs=dict(epoch_sise=3))
    with pytest.raises(ValueError, match=r"model_kwargs=\[\('patience', 3\)\] must be a dict"):
        cls(gym.make("PuckMass-v0"), model_kwargs=[("patience", 3)])
    model = cls(gym.make("PuckMass-v0"), **small())
    model.save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"^model_patience=3: .*model_kwargs=dict\(patience=3\)$"):
        cls.load(tmp_path / "m.zip", model_patience=3)


def test_model_kwargs_set_the_model_and_its_fit_and_load_can_change_the_fit(tmp_path):
    model = MBPO(
        gym.make("PuckMass-v0"), **small(ensemble_size=4, n_elites=3, epoch_size=None, patience=3, learning_rate=np.float32(1e-3))
    )
    ensemble = model.dynamics_model.ensemble
    assert (ensemble.n_members, model.n_elites, model.model_epoch_size, model.model_patience) == (4, 3, None, 3)
    assert [layer.weight.shape[-1] for layer in ensemble.hidden] == [16, 16]
    assert isinstance(model.model_learning_rate, float) and model.model_kwargs["ensemble_size"] == 4
    learned = model.learn(350)  # one fit, with these settings
    assert learned.model_stats["updates"] > 0
    model.save(tmp_path / "m.zip")
    loaded = MBPO.load(tmp_path / "m.zip", env=gym.make("PuckMass-v0"), model_kwargs=dict(patience=7))
    assert (loaded.model_patience, loaded.model_epoch_size, loaded.dynamics_model.ensemble.n_members) == (7, None, 4)
    assert loaded.model_kwargs == {**model.model_kwargs, "patience": 7}
    with pytest.raises(ValueError, match=r"model_kwargs\['patience'\]=0 must be an integer >= 1"):
        MBPO.load(tmp_path / "m.zip", model_kwargs=dict(patience=0))
