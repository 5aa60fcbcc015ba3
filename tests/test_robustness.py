"""Bad input to the algorithms (issue 13): non-finite data, bad model settings, unsupported spaces,
buffers too small to fit a model, and load() with another env or a file without the world model."""

from __future__ import annotations

import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import MODEL_BASED, learned, tiny
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.torch_layers import NatureCNN
from torch import nn

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna_envs import ObservationLayout, Uniform


class NaNFinalObservation(gym.Wrapper):
    """Emits a NaN in entry 2 of the final observation of its first episode (and nothing else)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.poisoned = False

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if (terminated or truncated) and not self.poisoned:
            obs = obs.copy()
            obs[2] = np.nan
            self.poisoned = True
        return obs, reward, terminated, truncated, info


class NaNReward(gym.Wrapper):
    """Returns an infinite reward at its third step."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, (np.inf if self.steps == 3 else reward), terminated, truncated, info


#: The non-finite tests stop before learning_starts (no update needed to reach the replay buffer).
before_learning = pytest.mark.filterwarnings("ignore:.*not past learning_starts")


# ------------------------------------------------------------------------ non-finite data
@before_learning
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_nan_final_observation_is_refused_before_the_replay_buffer(cls):
    env = NaNFinalObservation(gym.make("PuckMass-v0", episode_steps=5))
    model = tiny(cls, env, learning_starts=50)
    with pytest.raises(ValueError) as info:
        learned(model, 20)
    message = str(info.value)
    # the step, the env index and the entry, as VecCheckNan names them
    assert "num_timesteps=5" in message and "env index 0: next_obs[2]=nan" in message, message
    assert "terminal_observation" in message and "VecCheckNan" in message
    # nothing of that step was stored: the buffer holds the 4 finite transitions before it
    assert model.replay_buffer.size() == 4 and np.isfinite(model.replay_buffer.next_observations[:4]).all()


@before_learning
def test_an_infinite_reward_is_refused_naming_it():
    model = tiny(MBPO, NaNReward(gym.make("PuckMass-v0")), learning_starts=50)
    with pytest.raises(ValueError, match=r"num_timesteps=3 \(env index 0: reward=inf\)"):
        learned(model, 10)


def _fitted_model() -> tuple[DynamicsModel, th.optim.Adam, np.random.Generator, dict, tuple[th.Tensor, ...]]:
    th.manual_seed(0)
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), learn_reward=True, n_members=3, n_elites=2, net_arch=[16])
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    n = 200
    obs, actions = th.randn(n, 4), th.randn(n, 2)
    data = (obs, actions, obs + 0.1 * th.randn(n, 4), th.randn(n))
    kwargs = dict(batch_size=32, epoch_size=64, max_epochs=2, patience=2, holdout_eval_size=None)
    fit = model.fit(*data, optimizer, rng, **kwargs)
    assert fit.updates == 4 and fit.skipped_updates == 0 and optimizer.state, "a first fit gives Adam its moments"
    return model, optimizer, rng, kwargs, data


def _all_finite(model: DynamicsModel, optimizer: th.optim.Optimizer) -> bool:
    states = [v for state in optimizer.state.values() for v in state.values() if isinstance(v, th.Tensor)]
    return all(bool(th.isfinite(t).all()) for t in [*model.parameters(), *states])


def test_a_fit_on_data_with_a_nan_row_changes_nothing():
    model, optimizer, rng, kwargs, (obs, actions, next_obs, rewards) = _fitted_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    next_obs = next_obs.clone()
    next_obs[7, 1] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite values in 1 of 200 transitions \(rows \[7\]; row 7: next_obs="):
        model.fit(obs, actions, next_obs, rewards, optimizer, rng, **kwargs)
    assert _all_finite(model, optimizer)
    assert all(th.equal(before[k], v) for k, v in model.state_dict().items()), "no parameter or buffer changed"


def test_a_fit_never_steps_on_a_non_finite_loss():
    """Finite data of extreme magnitude overflows the normalisers: every loss is NaN, and no step is taken."""
    model, optimizer, rng, kwargs, (obs, actions, next_obs, rewards) = _fitted_model()
    params = [p.detach().clone() for p in model.parameters()]
    obs = obs.clone()
    obs[:5, 0] = 3e38
    fit = model.fit(obs, actions, next_obs, rewards, optimizer, rng, **kwargs)
    assert (fit.updates, fit.skipped_updates) == (0, 4) and np.isnan(fit.train_loss)
    assert _all_finite(model, optimizer)
    assert all(th.equal(a, b) for a, b in zip(params, model.parameters(), strict=True))
    # and the next fit on sound data trains again
    assert model.fit(obs.clamp(-10, 10), actions, next_obs, rewards, optimizer, rng, **kwargs).updates == 4


# ------------------------------------------------------------------------ bad settings
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(model_kwargs=dict(net_arch=[])),
            r"model_kwargs\['net_arch'\]=\[\] must be a non-empty list of hidden layer widths, integers >= 1",
        ),
        (dict(model_kwargs=dict(net_arch=[0])), r"model_kwargs\['net_arch'\]=\[0\] must be"),
        (dict(model_kwargs=dict(net_arch=[-5])), r"model_kwargs\['net_arch'\]=\[-5\] must be"),
        (dict(model_kwargs=dict(net_arch="200")), r"model_kwargs\['net_arch'\]='200' must be"),
        (
            dict(model_kwargs=dict(activation_fn="relu")),
            r"model_kwargs\['activation_fn'\]='relu' must be a torch.nn.Module class",
        ),
        (
            dict(model_kwargs=dict(activation_fn=nn.ReLU())),
            r"model_kwargs\['activation_fn'\]=ReLU\(\) must be a torch.nn.Module class",
        ),
        (dict(buffer_size=100), r"buffer_size=100 must be >= model_kwargs\['batch_size'\]=256.*at most 100 transitions"),
        (dict(buffer_size=0), r"buffer_size=0 must be an integer >= 1"),
        # SAC's own settings that would train nothing or nonsense
        (dict(gradient_steps=0), r"gradient_steps=0 must be an integer >= 1, or -1 \(as many updates as env steps"),
        (dict(gradient_steps=-2), r"gradient_steps=-2 must be an integer >= 1, or -1"),
        (dict(gradient_steps="5"), r"gradient_steps='5' must be an integer >= 1, or -1"),
        (dict(gradient_steps=2.5), r"gradient_steps=2.5 must be"),
        (dict(batch_size=0), r"batch_size=0 must be an integer >= 1"),
        (dict(batch_size=-32), r"batch_size=-32 must be an integer >= 1"),
        (dict(learning_starts=-5), r"learning_starts=-5 must be an integer >= 0"),
        (dict(train_freq=0), r"train_freq=0 must be an integer >= 1, or a tuple \(n, 'step'\) or \(n, 'episode'\)"),
        (dict(train_freq=(0, "step")), r"train_freq=\(0, 'step'\) must be an integer >= 1"),
        (dict(train_freq=(-1, "episode")), r"train_freq=\(-1, 'episode'\) must be"),
        (dict(tau=2), r"tau=2 must be in \(0, 1\]"),
        (dict(tau=0.0), r"tau=0.0 must be in \(0, 1\]"),
        (dict(tau=float("nan")), r"tau=nan must be in \(0, 1\]"),
        (dict(gamma=1.5), r"gamma=1.5 must be in \[0, 1\]"),
        (dict(gamma=-0.1), r"gamma=-0.1 must be in \[0, 1\]"),
        # bool("no") is True, int(1.5) is 1: a switch or an index of another type is a mistake, not a value
        (dict(fast_update="no"), r"fast_update='no' must be True or False"),
        (dict(fast_update=1), r"fast_update=1 must be True or False"),
        (dict(constant_indices=[1.5]), r"constant_indices=\[1.5\]: index 1.5 must be an integer observation index"),
        (dict(constant_indices=3), r"constant_indices=3: expected a sequence of observation indices"),
    ],
)
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_bad_settings_fail_in_init_naming_them(cls, kwargs, match):
    """World-model settings that could never work, and SAC's that would train nothing or nonsense."""
    with pytest.raises(ValueError, match=match):
        cls("MlpPolicy", "PuckMass-v0", **kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(gradient_steps=-1),  # SB3's: as many updates as env steps collected
        dict(gamma=1.0),
        dict(tau=1.0),
        dict(learning_starts=0),
        dict(train_freq=(2, "episode")),
        dict(gradient_steps=np.int64(2), batch_size=np.int64(32)),
    ],
)
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_sac_settings_sb3_accepts_are_accepted(cls, kwargs):
    model = cls("MlpPolicy", "PuckMass-v0", **kwargs)
    for name, value in kwargs.items():
        assert getattr(model, name) == value or name == "train_freq"


@pytest.mark.parametrize("ratio", [np.float32(0.5), np.float64(0.5), np.int64(1)])
def test_a_numpy_counterfactual_ratio_is_accepted(ratio):
    assert CausalDyna("MlpPolicy", "PuckMass-v0", counterfactual_ratio=ratio).counterfactual_ratio == float(ratio)


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_non_finite_model_learning_rate_is_refused(cls):
    with pytest.raises(ValueError, match=r"model_kwargs\['learning_rate'\]=inf"):
        cls("MlpPolicy", "PuckMass-v0", model_kwargs=dict(learning_rate=float("inf")))


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_predict_on_a_nan_observation_is_refused_naming_it(cls):
    model = tiny(cls)
    obs = model.observation_space.sample()
    obs[2] = np.nan
    with pytest.raises(
        ValueError, match=rf"{cls.__name__}.predict\(\): the observation holds non-finite values \(observation\[2\]=nan;"
    ):
        model.predict(obs, deterministic=True)
    batch = np.stack([model.observation_space.sample(), obs])
    batch[0, 0] = np.inf
    with pytest.raises(ValueError, match=r"\(observation\[0\]=inf, observation\[10\]=nan;"):
        model.predict(batch)
    assert model.predict(np.nan_to_num(batch))[0].shape == (2, *model.action_space.shape)


@pytest.mark.skipif(th.cuda.is_available(), reason="CUDA is available here")
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_cuda_without_cuda_is_refused_as_the_runner_refuses_it(cls, tmp_path):
    """SB3 falls back to the CPU without a word; the runner refused it already."""
    with pytest.raises(ValueError, match=rf"device='cuda': CUDA is not available here .*{cls.__name__} would run on the CPU"):
        cls("MlpPolicy", "PuckMass-v0", device="cuda")
    tiny(cls).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"device='cuda:1': CUDA is not available here"):
        cls.load(tmp_path / "m.zip", device="cuda:1")
    assert cls("MlpPolicy", "PuckMass-v0", device="auto").device.type == "cpu"


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_cuda_device_that_is_not_there_is_refused(cls):
    with pytest.raises(ValueError, match=rf"device='cuda:{th.cuda.device_count()}': this machine has"):
        cls("MlpPolicy", "PuckMass-v0", device=f"cuda:{th.cuda.device_count()}")
    assert cls("MlpPolicy", "PuckMass-v0", device="cuda").device.type == "cuda"


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(policy="CnnPolicy"), r"policy=CnnPolicy: (CausalDyna|MBPO) supports MlpPolicy"),
        (dict(policy="MultiInputPolicy"), r"policy=MultiInputPolicy: (CausalDyna|MBPO) supports MlpPolicy"),
        (
            dict(policy="MlpPolicy", policy_kwargs=dict(features_extractor_class=NatureCNN)),
            r"policy_kwargs\['features_extractor_class'\]=NatureCNN: (CausalDyna|MBPO) needs a features extractor",
        ),
    ],
)
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_cnn_policy_is_refused_before_a_conv_layer_fails(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(env="PuckMass-v0", **kwargs)


def test_buffer_size_counts_every_env():
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("PuckMass-v0", n_envs=4)
    with pytest.raises(ValueError, match=r"buffer_size=258.*at most 256 transitions \(4 envs\)"):
        MBPO("MlpPolicy", env, buffer_size=258, model_kwargs=dict(batch_size=257))
    assert MBPO("MlpPolicy", env, buffer_size=256, model_kwargs=dict(batch_size=256)).replay_buffer.buffer_size == 64


def test_model_activation_class_is_used():
    model = tiny(MBPO, model_kwargs=dict(activation_fn=nn.ReLU))
    assert type(model.dynamics_model.ensemble.activation) is nn.ReLU


class DiscreteActions(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Discrete(4)


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_discrete_action_space_is_refused_clearly(cls):
    with pytest.raises(ValueError, match=rf"action_space=Discrete\(4\): {cls.__name__} supports only Box .*not Discrete"):
        cls("MlpPolicy", DiscreteActions())


# ------------------------------------------------------------------------ load
class NoMetadataPuck(gym.Env):
    """PuckMass-v0's spaces, and nothing else: no layout, no reward function, no test distributions."""

    observation_space = gym.make("PuckMass-v0").observation_space
    action_space = gym.make("PuckMass-v0").action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_load_with_another_env_reads_its_metadata(tmp_path):
    model = tiny(CausalDyna, "PuckMass-v0")
    model.save(tmp_path / "cd.zip")
    # another preset: the same roles, other test distributions; M follows the given env, with a warning
    unbalanced = gym.make("PuckMassUnbalanced-v0")
    with pytest.warns(UserWarning, match=r"M \(counterfactual_space='env'\) is now"):
        loaded = CausalDyna.load(tmp_path / "cd.zip", env=unbalanced)
    assert loaded.counterfactual_space.distributions == unbalanced.unwrapped.test_distributions
    assert loaded.counterfactual_space != model.counterfactual_space and loaded.n_rollouts == model.n_rollouts
    # the same env: nothing to say
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = CausalDyna.load(tmp_path / "cd.zip", env=gym.make("PuckMass-v0"))
    assert same.counterfactual_space == model.counterfactual_space
    # an env without the reward function the saved ensemble relies on: refused, naming why
    with (
        pytest.raises(ValueError, match=r"does not fit this env: its ensemble has no reward head .*this env has no compute_tr"),
        pytest.warns(UserWarning, match="declares no properties"),
    ):
        CausalDyna.load(tmp_path / "cd.zip", env=NoMetadataPuck())


def test_set_env_reads_the_new_envs_metadata_like_load():
    model = tiny(CausalDyna, "PuckMass-v0")
    declared = model.counterfactual_space
    unbalanced = gym.make("PuckMassUnbalanced-v0")
    with pytest.warns(UserWarning, match=r"M \(counterfactual_space='env'\) is now"):
        model.set_env(unbalanced)
    assert model.counterfactual_space.distributions == unbalanced.unwrapped.test_distributions != declared.distributions
    with pytest.raises(ValueError, match=r"does not fit this env: its ensemble has no reward head"), pytest.warns(UserWarning):
        model.set_env(NoMetadataPuck())


class RewardOnlyPuck(NoMetadataPuck):
    """PuckMass-v0's spaces and a reward function, but no layout (so no constant entries, no clock)."""

    def compute_transition_reward(self, obs, action, next_obs):
        return -np.linalg.norm(next_obs[:, 1:3] - next_obs[:, 5:7], axis=1)


def test_load_keeps_what_the_saved_ensemble_is_shaped_by(tmp_path):
    """The entries the ensemble predicts stay as saved (a file of an earlier version may predict an entry the
    env now declares a clock), with a warning naming both; a learned reward head stays in use."""
    model = tiny(MBPO, "PuckMass-v0")
    model.save(tmp_path / "mbpo.zip")
    with pytest.warns(
        UserWarning, match=r"keeps its constant entries \[5, 6, 7\] and clocks \{0: \(-0.1, 0.0\)\}; this env declares \[\]"
    ):
        loaded = MBPO.load(tmp_path / "mbpo.zip", env=RewardOnlyPuck())
    assert loaded.constant_mask.tolist() == model.constant_mask.tolist() and loaded.clocks == model.clocks
    assert loaded.dynamics_model.dynamic_idx.tolist() == [1, 2, 3, 4] and loaded.use_env_reward
    # an ensemble with a reward head, loaded with an env that has a reward function: the head stays in use
    learned_reward = tiny(MBPO, NoMetadataPuck(), property_indices={"mass": 7})
    assert not learned_reward.use_env_reward
    learned_reward.save(tmp_path / "head.zip")
    with pytest.warns(UserWarning, match="predicts the reward and keeps doing so"):
        loaded = MBPO.load(tmp_path / "head.zip", env=RewardOnlyPuck(), learning_starts=20, model_kwargs=dict(batch_size=16))
    assert not loaded.use_env_reward and loaded.dynamics_model.learn_reward
    learned(loaded, 30)
    assert loaded.n_model_fits == 1 and loaded.model_buffer.size() > 0  # rollouts with the learned reward


class MassElsewherePuck(RewardOnlyPuck):
    """PuckMass-v0's spaces with a layout whose property (mass) is entry 1, which PuckMass' ensemble predicts."""

    observation_layout = ObservationLayout.build(
        [("time_left", 1), ("mass", 1), ("rest", 6)], properties=["mass"], clocks={"time_left": (-0.1, 0.0)}
    )
    test_distributions = {"mass": Uniform(1.5, 4.0)}


def test_load_refuses_an_env_whose_properties_the_ensemble_predicts(tmp_path):
    tiny(CausalDyna, "PuckMass-v0").save(tmp_path / "cd.zip")
    with (
        pytest.raises(ValueError, match=r"properties \{'mass': 1\} .* are entries the saved ensemble predicts"),
        pytest.warns(UserWarning, match="keeps its constant entries"),
    ):
        CausalDyna.load(tmp_path / "cd.zip", env=MassElsewherePuck())


def test_load_refuses_a_file_without_the_world_model(tmp_path):
    tiny(SAC).save(tmp_path / "sac.zip")
    for cls in MODEL_BASED:
        with pytest.raises(ValueError, match=r"sac.zip: this file holds no MBPO / CausalDyna model.*stable_baselines3.sac"):
            cls.load(tmp_path / "sac.zip")
    tiny(MBPO).save(tmp_path / "mbpo.zip")
    with zipfile.ZipFile(tmp_path / "mbpo.zip") as full, zipfile.ZipFile(tmp_path / "cut.zip", "w") as cut:
        for name in full.namelist():
            if name != "world_model.pt":
                cut.writestr(name, full.read(name))
    with pytest.raises(ValueError, match=r"cut.zip: this file has no world_model.pt \(the world model's ensemble"):
        MBPO.load(tmp_path / "cut.zip")


# ------------------------------------------------------------------------ unreadable files (issue 37)
@pytest.fixture(scope="module")
def saved_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("saved") / "model.zip"
    tiny(MBPO).save(path)
    return path.read_bytes()


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_load_of_a_missing_file_names_it_not_path_zip_zip(cls, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"load\(\): no such file: '.*missing\.zip'$") as info:
        cls.load(tmp_path / "missing.zip")
    assert ".zip.zip" not in str(info.value)
    with pytest.raises(FileNotFoundError, match=r"no such file: '.*missing' \(nor .*missing\.zip\)"):
        cls.load(tmp_path / "missing")


@pytest.mark.parametrize(
    "cut, match",
    [
        (100, r"not a zip file \(100 bytes\): truncated, damaged"),
        # at half the file the directory of a torch part inside it is found: SB3 said `AssertionError: No data found`
        (0.5, r"truncated or damaged \(\d+ bytes\): its zip directory lists no 'data' part"),
        (-1, r"not a zip file \(\d+ bytes\): truncated"),
    ],
)
def test_load_of_a_truncated_file_says_so(saved_bytes, tmp_path, cut, match):
    n = int(len(saved_bytes) * cut) if isinstance(cut, float) else cut % len(saved_bytes)
    (tmp_path / "cut.zip").write_bytes(saved_bytes[:n])
    with pytest.raises(ValueError, match=rf"cut\.zip: {match}"):
        MBPO.load(tmp_path / "cut.zip")


def test_load_of_a_damaged_part_names_it_and_never_suggests_loading_unsafely(saved_bytes, tmp_path):
    damaged = bytearray(saved_bytes)
    damaged[len(damaged) // 3] ^= 0xFF  # a flipped byte inside a part
    (tmp_path / "flipped.zip").write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match=r"flipped\.zip: damaged: its part '[^']+' does not match its checksum"):
        MBPO.load(tmp_path / "flipped.zip")
    (tmp_path / "saved.zip").write_bytes(saved_bytes)
    with zipfile.ZipFile(tmp_path / "saved.zip") as src, zipfile.ZipFile(tmp_path / "garbage.zip", "w") as dst:
        for name in src.namelist():  # a part replaced by garbage, with a valid checksum
            dst.writestr(name, b"garbage" * 10 if name == "policy.pth" else src.read(name))
    with pytest.raises(ValueError, match=r"garbage\.zip: its part 'policy\.pth' is not a tensor file saved by save\(\)") as info:
        MBPO.load(tmp_path / "garbage.zip")
    assert "will likely succeed" not in str(info.value)  # torch's hint to load it unsafely


class _VectorReward(gym.Wrapper):
    """A step that returns the reward as an array of shape (1,)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, np.array([reward], dtype=np.float32), terminated, truncated, info


class _ShortObservation(gym.Wrapper):
    """A step whose observation has one entry fewer than the observation space."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs[:-1], reward, terminated, truncated, info


@pytest.mark.parametrize("cls", MODEL_BASED)
@pytest.mark.parametrize(
    "wrapper, match",
    [
        (_VectorReward, r"env.step\(\) returned reward=array\(\[.*\) of shape \(1,\): .*scalar reward"),
        (_ShortObservation, r"env.step\(\) returned an observation of shape \(7,\), but the env's observation_space .*\(8,\)"),
    ],
)
def test_an_env_breaking_the_step_contract_is_named_before_sb3s_wrappers_fail(cls, wrapper, match):
    """SB3's Monitor raised 'only 0-dimensional arrays can be converted to Python scalars' and DummyVecEnv a numpy
    broadcast error, naming neither the env's step nor what it returned."""
    model = tiny(cls, wrapper(gym.make("PuckMass-v0")), learning_starts=10)
    with pytest.raises(ValueError, match=match):
        learned(model, 20)


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_load_checks_the_sac_settings_it_sets(cls, tmp_path):
    """SB3's load sets keyword arguments as attributes, past __init__: the same checks refuse them (issue 37)."""
    tiny(cls).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"^gradient_steps=0 must be an integer >= 1"):
        cls.load(tmp_path / "m.zip", gradient_steps=0)
    with pytest.raises(ValueError, match=r"gamma"):
        cls.load(tmp_path / "m.zip", gamma=1.5)
    assert cls.load(tmp_path / "m.zip", gradient_steps=3).gradient_steps == 3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(real_ratio=5.0), r"^real_ratio=5.0 must be in \(0, 1\]"),
        (dict(model_train_freq=0), r"^model_train_freq=0 must be an integer >= 1"),
        (dict(n_rollouts=0), r"^n_rollouts=0 must be an integer >= 1"),
        (dict(fast_update="no"), r"^fast_update='no' must be True or False"),
        (dict(precision="fp8"), r"^precision='fp8' must be one of"),
        (dict(model_retain_refits=1.5), r"^model_retain_refits=1.5 must be an integer >= 1"),
        (dict(constant_indices=[1.5]), r"constant_indices=\[1.5\]: index 1.5 must be an integer"),
    ],
)
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_load_checks_the_model_based_settings_it_sets(cls, kwargs, match, tmp_path):
    """As the SAC settings: load(path, real_ratio=5.0) set the attribute past __init__'s checks and trained on it."""
    tiny(cls).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=match):
        cls.load(tmp_path / "m.zip", env=gym.make("PuckMass-v0"), **kwargs)


def test_load_checks_the_counterfactual_settings_and_mbpo_refuses_them(tmp_path):
    tiny(CausalDyna).save(tmp_path / "cd.zip")
    tiny(MBPO).save(tmp_path / "mbpo.zip")
    with pytest.raises(ValueError, match=r"^counterfactual_ratio=2.0 must be in \[0, 1\]"):
        CausalDyna.load(tmp_path / "cd.zip", counterfactual_ratio=2.0)
    with pytest.raises(ValueError, match=r"^counterfactual_temperature=1.0 applies only to counterfactual_space='auto'"):
        CausalDyna.load(tmp_path / "cd.zip", counterfactual_temperature=1.0)
    with pytest.raises(ValueError, match=r"^counterfactual_ratio=0.5: MBPO has no counterfactual rollouts"):
        MBPO.load(tmp_path / "mbpo.zip", counterfactual_ratio=0.5)


def test_load_takes_arguments_kept_under_another_attribute(tmp_path):
    """n_rollouts and counterfactual_space are kept as n_rollouts_spec / counterfactual_space_spec (the resolved
    values have the names): load() sets those, so they take effect at the next refit instead of being overwritten."""
    model = learned(tiny(CausalDyna), 350)
    model.save(tmp_path / "m.zip")
    model.save_replay_buffer(tmp_path / "rb.pkl")
    with pytest.warns(UserWarning, match=r"M \(counterfactual_space=\{'mass': Uniform\(low=3.0, high=3.5\)\}\) is now"):
        loaded = CausalDyna.load(
            tmp_path / "m.zip", env=gym.make("PuckMass-v0"), n_rollouts=150, counterfactual_space={"mass": Uniform(3.0, 3.5)}
        )
    loaded.load_replay_buffer(tmp_path / "rb.pkl")
    fits = loaded.n_model_fits
    learned(loaded, 60, reset=False)  # one refit: at the first update after load (the model buffer is not saved)
    assert loaded.n_model_fits == fits + 1 and loaded.model_stats["rollouts"] == 150.0
    buf = loaded.model_buffer
    n, mass = buf.size(), loaded.counterfactual_space.indices["mass"]
    counterfactual = buf.counterfactual[:n]
    assert counterfactual.any() and (~counterfactual).any()
    cf_mass = buf.observations[:n][counterfactual, mass]
    assert bool(((cf_mass >= 3.0) & (cf_mass <= 3.5)).all()), "counterfactual branches carry the new M's values"
    assert bool((buf.observations[:n][~counterfactual, mass] <= 1.5).all()), "factual branches keep training masses"
