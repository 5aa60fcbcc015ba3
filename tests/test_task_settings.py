"""The Python API takes a registered task's settings as the front-ends do (issue 36 item 1)."""

from __future__ import annotations

import gymnasium as gym
import pytest

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.dynamics.settings import MODEL_KWARGS_DEFAULTS, attribute_name
from sb3_causaldyna.hyperparams.schema import read_entry
from sb3_causaldyna.hyperparams.task_settings import algorithm_name, task_settings


def test_an_env_id_gets_the_tasks_settings_and_an_env_object_the_constructors():
    entry = read_entry("causaldyna", "PuckMass-v0")
    by_id = CausalDyna("PuckMass-v0", device="cpu")
    by_object = CausalDyna(gym.make("PuckMass-v0"), device="cpu")
    # the entry's values, which differ from the constructor's defaults (else this test could not fail)
    assert (by_id.learning_rate, by_id.gamma, by_id.gradient_steps) == (
        entry["learning_rate"],
        entry["gamma"],
        entry["gradient_steps"],
    )
    assert (by_object.learning_rate, by_object.gamma, by_object.gradient_steps) == (1e-4, 0.99, 5)
    assert by_id.policy_kwargs["net_arch"] == [64, 64] and by_object.policy_kwargs.get("net_arch") is None
    assert by_id.ensemble_size == entry["model_kwargs"]["ensemble_size"] == 5 and by_object.ensemble_size == 7
    assert by_id.model_property_structure == "linear" and by_object.model_property_structure == "input"
    # both spellings name the task
    assert CausalDyna("MlpPolicy", "PuckMass-v0", device="cpu").gamma == entry["gamma"]


def test_an_argument_passed_wins_model_kwargs_as_a_whole():
    model = MBPO("PuckMass-v0", gamma=0.9, learning_starts=123, model_kwargs=dict(ensemble_size=2), device="cpu")
    assert (model.gamma, model.learning_starts) == (0.9, 123)
    # the model_kwargs passed are the model's (the entry's n_elites=3 would not fit 2 members), the rest defaults
    assert (model.ensemble_size, model.n_elites, model.model_property_structure) == (2, 2, "input")
    assert model.learning_rate == read_entry("mbpo", "PuckMass-v0")["learning_rate"]  # the entry's other settings stay


def test_the_unbalanced_task_gets_its_counterfactual_ratio():
    """The paper's alpha = 2/3 of the unbalanced protocol, which the constructor's default (0.2) is not."""
    assert CausalDyna("PuckMassUnbalanced-v0", device="cpu").counterfactual_ratio == pytest.approx(0.667)
    assert CausalDyna(gym.make("PuckMassUnbalanced-v0"), device="cpu").counterfactual_ratio == 0.2


def test_a_subclass_gets_its_base_classs_settings_once():
    class Mine(CausalDyna):
        def __init__(self, policy="MlpPolicy", env=None, **kwargs):
            self.seen = dict(kwargs)
            super().__init__(policy, env, **kwargs)

    model = Mine("PuckMass-v0", gamma=0.5, device="cpu")
    assert algorithm_name(Mine) == "causaldyna"
    assert model.gamma == 0.5 and model.gradient_steps == read_entry("causaldyna", "PuckMass-v0")["gradient_steps"]
    assert not hasattr(model, "_applying_task_settings")


def test_no_entry_no_task_and_load_get_the_constructors_defaults(tmp_path):
    assert task_settings("causaldyna", "InvertedPendulum-v5") == {}
    model = CausalDyna("PuckMass-v0", device="cpu")
    model.save(tmp_path / "model.zip")
    loaded = CausalDyna.load(tmp_path / "model.zip", device="cpu")
    assert (loaded.gamma, loaded.gradient_steps, loaded.ensemble_size) == (model.gamma, model.gradient_steps, model.ensemble_size)
    with pytest.raises(ValueError, match="neither a policy alias"):
        CausalDyna("PuckMas-v0")


SAC_SETTINGS = ["learning_rate", "buffer_size", "learning_starts", "batch_size", "gamma", "tau", "gradient_steps"]
SAC_SETTINGS += ["rollout_length", "model_train_freq", "real_ratio"]
MODEL_SETTINGS = [attribute_name(key) for key in MODEL_KWARGS_DEFAULTS]

#: The world model of issue 33 that the measured mass tasks' entries set (the YAML comments give the figures).
MASS_TASK_MODEL = dict(
    learning_rate=1e-3,
    epoch_size=2560,
    max_epochs=20,
    patience=20,
    property_structure="linear",
    property_features="env",
    reward_from="mean",
)


def settings(model, names):
    return {name: getattr(model, name) for name in names}


@pytest.mark.parametrize("env_id", ["PushingFriction-v0", "PickingMass-v0", "PushingFrictionUnbalanced-v0"])
def test_the_trifinger_entries_are_the_constructors_paper_settings(env_id):
    """The documented claim: for a TriFinger task but the mass tasks measured, the id and an env object build the
    same model (the paper's settings), so the constructor's defaults and the YAML entry cannot drift apart."""
    by_id, by_object = (CausalDyna(env, device="cpu") for env in (env_id, gym.make(env_id)))
    names = [*SAC_SETTINGS, *MODEL_SETTINGS]
    if not env_id.endswith("Unbalanced-v0"):
        names.append("counterfactual_ratio")
    assert settings(by_id, names) == settings(by_object, names)
    assert by_id.policy.actor.latent_pi[0].out_features == by_object.policy.actor.latent_pi[0].out_features == 256


@pytest.mark.parametrize("cls", [CausalDyna, MBPO])
@pytest.mark.parametrize("env_id", ["PushingMass-v0", "PushingMassUnbalanced-v0"])
def test_the_pushing_mass_entries_change_the_world_model_only_and_the_papers_is_one_setting_away(cls, env_id):
    """PushingMass's entries differ from the paper's settings (the constructor's) in the seven world-model keys the
    YAML comments justify, nothing else; ``model_kwargs=dict()`` gives the paper's model back."""
    by_id, by_object, paper = (
        cls(env, device="cpu", **kwargs)
        for env, kwargs in ((env_id, {}), (gym.make(env_id), {}), (env_id, {"model_kwargs": dict()}))
    )
    assert settings(by_id, SAC_SETTINGS) == settings(by_object, SAC_SETTINGS)
    changed = {name for name in MODEL_SETTINGS if getattr(by_id, name) != getattr(by_object, name)}
    assert changed == {attribute_name(key) for key in MASS_TASK_MODEL}
    assert all(getattr(by_id, attribute_name(key)) == value for key, value in MASS_TASK_MODEL.items())
    assert settings(paper, MODEL_SETTINGS) == settings(by_object, MODEL_SETTINGS)
    # the structure reaches the network: a property-linear model has per-property heads, the paper's none
    assert by_id.dynamics_model.linear_idx.numel() > 0 and by_object.dynamics_model.linear_idx.numel() == 0
