"""Values too large to be safe (issue 37.1): the SAC updates and the model fit stop at the step that went
non-finite, naming it; nothing non-finite is saved or checkpointed; the envs refuse property values that
the float32 observation cannot hold.

A finite value of extreme magnitude passes the checks where data enters the replay buffer (3e38 is a
float32), and its squared error overflows: these tests feed such values, or poison a parameter directly.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from conftest import MODEL_BASED, learned, tiny
from stable_baselines3 import SAC

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.non_finite import NonFiniteError
from sb3_causaldyna.experiments.cell import CheckpointStore

#: Learning from step 50 on real data only (the huge reward is drawn into the first batches).
QUICK = dict(learning_starts=50, gradient_steps=2, real_ratio=1.0)


class HugeReward(gym.Wrapper):
    """A reward of 3e38 (finite, a float32) at env step ``at``."""

    def __init__(self, env: gym.Env, at: int):
        super().__init__(env)
        self.at, self.steps = at, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, (3e38 if self.steps == self.at else reward), terminated, truncated, info


@pytest.mark.parametrize("fast_update", [True, False], ids=["fused", "sb3"])
@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_huge_reward_stops_training_at_the_update_naming_it(cls, fast_update, tmp_path):
    model = tiny(cls, HugeReward(gym.make("PuckMass-v0"), at=60), fast_update=fast_update, **QUICK)
    with pytest.raises(NonFiniteError) as info:
        learned(model, 200)
    message = str(info.value)
    assert f"{cls.__name__}: the SAC update at num_timesteps=" in message and "gradient steps" in message, message
    step = int(message.split("num_timesteps=")[1].split()[0])
    assert 60 <= step < 200, message
    # what went non-finite: the critic's loss (first), or the parameters SB3's Normal then refused
    assert "critic_loss=inf" in message or "non-finite parameters after the update: policy." in message, message
    if fast_update:
        assert "(first at gradient step" in message, message
    # and the non-finite model cannot be saved
    with pytest.raises(NonFiniteError, match=r"save\(.*\): refused, the model at num_timesteps=\d+ holds non-finite"):
        model.save(tmp_path / "model.zip")
    assert not any(tmp_path.iterdir()), "nothing written"


def _trained(cls: type = MBPO, **kwargs) -> MBPO:
    return learned(tiny(cls, **{**QUICK, **kwargs}), 60)


@pytest.mark.parametrize("fast_update", [True, False], ids=["fused", "sb3"])
def test_a_nan_parameter_stops_the_next_update_naming_the_gradient_step(fast_update):
    model = _trained(fast_update=fast_update)
    n_updates = model._n_updates
    with th.no_grad():
        next(model.critic.parameters())[0, 0] = float("nan")
    with pytest.raises(NonFiniteError) as info:
        model.train(gradient_steps=3, batch_size=64)
    message = str(info.value)
    assert f"num_timesteps=60 (gradient steps {n_updates + 1}..{n_updates + 3} of the run)" in message, message
    assert "non-finite parameters after the update: policy." in message, message
    if fast_update:
        assert "non-finite losses: actor_loss=nan (first at gradient step 1 of 3)" in message, message


def test_parameters_non_finite_after_finite_losses_are_caught_in_the_same_call():
    """An infinite actor learning rate: the one update's losses are finite, the actor after it is not."""
    model = _trained()
    update_learning_rate = model._update_learning_rate

    def infinite_actor_rate(optimizers):
        update_learning_rate(optimizers)
        for group in model.actor.optimizer.param_groups:
            group["lr"] = float("inf")

    model._update_learning_rate = infinite_actor_rate
    with pytest.raises(NonFiniteError, match=r"non-finite parameters after the update: policy\.actor\.") as info:
        model.train(gradient_steps=1, batch_size=64)
    assert "non-finite losses" not in str(info.value)


def test_a_sound_update_passes_the_guard_and_logs_as_before():
    model = _trained(CausalDyna)
    model.train(gradient_steps=2, batch_size=64)
    logged = model.logger.name_to_value
    assert all(np.isfinite(logged[f"train/{k}"]) for k in ("critic_loss", "actor_loss", "ent_coef_loss", "ent_coef"))


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_save_refuses_non_finite_weights_and_keeps_the_previous_file(cls, tmp_path):
    model = _trained(cls)
    model.save(tmp_path / "model.zip")
    before = (tmp_path / "model.zip").read_bytes()
    with th.no_grad():
        model.dynamics_model.ensemble.head.bias[0, 0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match=r"dynamics_model\.ensemble\.head\.bias \(1 of \d+ entries non-finite, e\.g\. inf\)"):
        model.save(tmp_path / "model.zip")
    assert (tmp_path / "model.zip").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]


def test_an_untrained_model_with_infinite_bounds_saves(tmp_path):
    """The model's observation bounds are infinite by design: not a reason to refuse a save."""
    model = tiny(MBPO)
    assert th.isinf(model.dynamics_model.obs_high).all()
    model.save(tmp_path / "model.zip")
    assert MBPO.load(tmp_path / "model.zip").num_timesteps == 0


def test_a_runner_checkpoint_of_non_finite_sac_weights_is_refused(tmp_path):
    model = tiny(SAC)
    store = CheckpointStore(tmp_path / "checkpoint")
    first = store.save(model, pd.DataFrame({"timesteps": [0]}), 1.0, None)
    with th.no_grad():
        model.actor.mu.weight[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match=r"the checkpoint at step 0 in .*checkpoint: refused.*policy\.actor\.mu\.weight"):
        store.save(model, pd.DataFrame({"timesteps": [0]}), 2.0, first)
    assert sorted(p.name for p in store.directory.iterdir()) == ["state.json", first.directory.name]


@pytest.mark.filterwarnings("ignore:.*not past learning_starts")
def test_a_model_fit_whose_every_loss_is_non_finite_stops_training():
    model = learned(tiny(MBPO, learning_starts=100), 60)
    model.replay_buffer.observations[:5, 0, 0] = 3e38  # finite, a float32: the normalisers overflow
    with pytest.raises(
        NonFiniteError, match=r"model fit at num_timesteps=60 took no optimiser step: the loss of each of its \d+ minibatches"
    ):
        model.refit_and_rollout()


@pytest.mark.parametrize(
    "value, problem",
    [
        (1e300, "overflows float32"),
        (-1e39, "overflows float32"),
        (1e-320, "is below float32's smallest normal value"),
        (1e-40, "is below float32's smallest normal value"),
        ({"low": 0.01, "high": 1e39}, "overflows float32"),
    ],
)
def test_env_refuses_property_values_float32_cannot_hold(value, problem):
    with pytest.raises(
        ValueError,
        match=rf"mass=.*: the value .* of property 'mass' {problem}.*allowed is 0 or a magnitude in \[1.175e-38, 3.403e\+38\]",
    ):
        gym.make("PuckMass-v0", mass=value)
    env = gym.make("PuckMass-v0")
    with pytest.raises(ValueError, match=rf"options\['mass'\]=.*{problem}"):
        env.reset(options={"mass": value})
    with pytest.raises(ValueError, match=rf"test_distributions\['mass'\]=.*{problem}"):
        gym.make("PuckMass-v0", test_distributions={"mass": value})


def test_env_accepts_small_normal_property_values():
    assert gym.make("PuckMass-v0", mass=1e-30).unwrapped.property_distributions["mass"].support == (1e-30, 1e-30)
