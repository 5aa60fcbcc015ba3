"""The hyperparameter schema both front-ends share (sb3_causaldyna.hyperparams.schema).

``causaldyna-train`` (rl-zoo3) and ``causaldyna-experiment`` read the same YAML entries, check them by
the same key table, convert them with rl-zoo3's own preprocessing, and evaluate on the same episodes;
cells recorded before the schema moved keep their identity.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_causaldyna.evaluation import FractionalSuccessCallback, evaluate_plan, learning_curve_plan
from sb3_causaldyna.experiments import cell
from sb3_causaldyna.experiments.config import load_config, split_overrides
from sb3_causaldyna.experiments.control import RunnerError
from sb3_causaldyna.experiments.runner import main, prepare_experiment
from sb3_causaldyna.experiments.settings import ExperimentSettings
from sb3_causaldyna.hyperparams import schema
from sb3_causaldyna.zoo import CausalDynaExperimentManager, ConfigurationError, check_hyperparameters, register_algorithms

RECORDED = Path(__file__).parent / "fixtures" / "recorded_cells"
ENV_ID = "PuckMass-v0"


def _zoo_kwargs(algo: str, env_id: str, conf: str | None = None, tmp_path: Path | None = None) -> dict:
    """What causaldyna-train hands the constructor: rl-zoo3's own reading and preprocessing of the entry."""
    register_algorithms()
    manager = CausalDynaExperimentManager(
        argparse.Namespace(conf_file=conf), algo, env_id, str(tmp_path or "logs"), config=conf, verbose=0
    )
    hyperparams, _ = manager.read_hyperparameters()
    kwargs, *_ = manager._preprocess_hyperparams(hyperparams)
    return kwargs


def _values(kwargs: dict) -> dict:
    """Schedules as their values at the start, middle and end of training (schedule objects do not compare)."""
    return {k: [v(p) for p in (1.0, 0.5, 0.0)] if callable(v) else v for k, v in kwargs.items()}


def _entries() -> list[tuple[str, str]]:
    return [(algo, env_id) for algo in schema.ALGORITHMS for env_id in yaml.safe_load(schema.hyperparams_file(algo).read_text())]


@pytest.mark.parametrize(("algo", "env_id"), _entries())
def test_both_front_ends_build_the_same_kwargs_from_an_entry(algo: str, env_id: str, tmp_path: Path) -> None:
    runner = load_config(algo, env_id).model_kwargs()
    zoo = _zoo_kwargs(algo, env_id, tmp_path=tmp_path)
    assert _values(runner) == _values(zoo)
    assert runner["policy_kwargs"]["net_arch"] and isinstance(runner["policy_kwargs"], dict)  # the string was evaluated


def test_runner_converts_values_with_rl_zoo3s_preprocessing(tmp_path: Path) -> None:
    entry = {
        "n_timesteps": 100,
        "policy": "MlpPolicy",
        "learning_rate": "lin_1e-3",
        "policy_kwargs": "dict(net_arch=[8], activation_fn=nn.Tanh)",
        "train_freq": [1, "step"],
        "learning_starts": 10,
    }
    (tmp_path / "sac.yml").write_text(yaml.safe_dump({ENV_ID: entry}))
    config = load_config("sac", ENV_ID, directory=tmp_path)
    kwargs = config.model_kwargs()
    assert [kwargs["learning_rate"](p) for p in (1.0, 0.5)] == pytest.approx([1e-3, 5e-4])  # rl-zoo3's linear schedule
    assert kwargs["train_freq"] == (1, "step") and "n_timesteps" not in kwargs
    assert config.entry["learning_rate"] == "lin_1e-3"  # the record keeps the entry as written
    # the zoo converts the same file the same way
    assert _values(kwargs) == _values(_zoo_kwargs("sac", ENV_ID, str(tmp_path / "sac.yml"), tmp_path))
    env = gym.make(ENV_ID)
    model = cell.build_model(config, env, seed=0, device="cpu")
    assert model.lr_schedule(0.5) == pytest.approx(5e-4)
    assert model.policy.actor.latent_pi[1].__class__.__name__ == "Tanh"


# ------------------------------------------------------------------------------------ one key table, two front-ends
@pytest.mark.parametrize("key", sorted(schema.ENTRY_KEYS))
def test_every_rl_zoo3_key_has_one_rule_for_both_front_ends(key: str) -> None:
    """Each key is refused where the table says, with the table's reason, by the zoo's and the runner's own checks."""
    rule = schema.ENTRY_KEYS[key]
    value = 2  # not None / False: those are always accepted
    for algo in schema.ALGORITHMS:
        model_based = schema.ALGORITHMS[algo].model_based
        zoo_refuses = model_based and rule.model_based is not None
        runner_refuses = zoo_refuses or rule.runner is not None
        where = f"test [{ENV_ID}]"
        if zoo_refuses:
            with pytest.raises(ConfigurationError, match=f"{key}=2 is not supported: {algo} does not support it"):
                check_hyperparameters(algo, {key: value}, where)
        else:
            check_hyperparameters(algo, {key: value}, where)
        if runner_refuses:
            reason = rule.model_based if zoo_refuses else rule.runner
            with pytest.raises(ValueError, match="not supported") as info:
                schema.check_entry(algo, {key: value}, where, schema.RUNNER)
            assert reason in str(info.value)
            with pytest.raises(ValueError, match=f"--hyperparams {key}=2: not supported"):
                split_overrides({key: value}, [algo])
        else:
            schema.check_entry(algo, {key: value}, where, schema.RUNNER)
        for off in (None, False):
            if key == "n_timesteps" and off is False:  # a budget of 0 steps: the budget rule refuses it
                with pytest.raises(ValueError, match="n_timesteps=False must be a whole number of env steps >= 1"):
                    schema.check_entry(algo, {key: off}, where, schema.RUNNER)
                continue
            schema.check_entry(algo, {key: off}, where, schema.RUNNER)
            check_hyperparameters(algo, {key: off}, where)


def test_env_wrapper_is_the_zoos_and_refused_by_the_runner_with_its_reason(tmp_path: Path, capsys) -> None:
    wrapper = "gymnasium.wrappers.ClipAction"
    check_hyperparameters("causaldyna", {"env_wrapper": wrapper}, "conf")  # rl-zoo3 wraps training and eval envs alike
    args = ["ood", "--env", ENV_ID, "--algos", "sac", "--seeds", "0", "-n", "10", "--out", str(tmp_path / "exp")]
    assert main([*args, "--hyperparams", f"env_wrapper={wrapper}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("causaldyna-experiment: error: --hyperparams env_wrapper=") and "without wrappers" in err
    assert not (tmp_path / "exp").exists()


def test_same_messages_for_front_end_kwargs_unknown_and_inapplicable_keys() -> None:
    for front_end in schema.FRONT_ENDS:
        with pytest.raises(ValueError, match=f"'seed' is set by {front_end} itself"):
            schema.check_entry("sac", {"seed": 1}, "f", front_end)
        with pytest.raises(ValueError, match="unknown key 'rollout_lenght'.*did you mean 'rollout_length'"):
            schema.check_entry("causaldyna", {"rollout_lenght": 3}, "f", front_end)
        with pytest.raises(ValueError, match="unknown key 'alpha'.*counterfactual_ratio"):
            schema.check_entry("causaldyna", {"alpha": 0.2}, "f", front_end)
        # not a table of exceptions: MBPO, CausalDyna's base, simply has no such parameter
        with pytest.raises(ValueError, match="'counterfactual_ratio' does not apply to mbpo: it is a parameter of causaldyna$"):
            schema.check_entry("mbpo", {"counterfactual_ratio": 0.2}, "f", front_end)
        with pytest.raises(ValueError, match="'rollout_length' does not apply to sac: it is a parameter of causaldyna, mbpo$"):
            schema.check_entry("sac", {"rollout_length": 3}, "f", front_end)
    with pytest.raises(ValueError, match="front_end='x'"):
        schema.refusal("sac", "normalize", True, "x")


# ------------------------------------------------------------------------------------ one evaluation seed
def test_zoo_final_evaluation_meets_the_episodes_of_the_runners_learning_curve(tmp_path: Path) -> None:
    """Same seed, same plan: the zoo's final FSR is the runner's learning-curve point for the same policy."""

    def push_to_goal(obs, state=None, episode_start=None, deterministic=True):  # reaches some goals, not all
        position, velocity, goal = obs[..., 1:3], obs[..., 3:5], obs[..., 5:7]
        return np.clip(3.0 * (goal - position) - 1.5 * velocity, -1, 1).astype(np.float32), None

    model = SAC("MlpPolicy", ENV_ID, policy_kwargs={"net_arch": [8]}, seed=0, device="cpu")
    model.predict = push_to_goal
    model.set_logger(configure(None, []))
    register_algorithms()
    manager = CausalDynaExperimentManager(argparse.Namespace(conf_file=None), "sac", ENV_ID, str(tmp_path), verbose=0)
    Path(manager.save_path).mkdir(parents=True)
    manager.final_eval_episodes = 4
    zoo = manager.evaluate_final_model(model)
    written = json.loads((Path(manager.save_path) / "final_fractional_success.json").read_text())
    assert written["seed"] == schema.EVAL_SEED == cell.EVAL_SEED

    curve = FractionalSuccessCallback(gym.make(ENV_ID), 1, n_episodes=4, seed=cell.EVAL_SEED)  # as run_cell makes it
    curve.init_callback(model)
    row = curve.evaluate(0)
    assert zoo == {group: row[f"fsr_{group}"] for group in ("train", "test")}
    assert 0 < zoo["train"] < 1  # not a vacuous match
    # another seed meets other episodes: with the zoo's former seed 0 the numbers were not comparable
    env = gym.make(ENV_ID)
    other = evaluate_plan(model, env, learning_curve_plan(env, "ood", 4, seed=0), seed=0)
    assert other != zoo


# ------------------------------------------------------------------------------------ recorded cells resume
#: ``--hyperparams model_kwargs=...`` that gives a PushingMass entry the paper's world model back (README, Results).
PAPER_MODEL_OVERRIDE = (
    "dict(learning_rate=3e-4, epoch_size=4000, max_epochs=6, patience=2, property_structure='input', "
    "property_features=None, reward_from='sample')"
)


@pytest.mark.parametrize("name", ["pushing-ood", "puck-unbalanced"])
def test_cells_recorded_before_the_schema_moved_keep_their_identity(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The runner's resume check accepts the config.json its earlier versions wrote (see the fixture's README)."""
    out = tmp_path / name
    shutil.copytree(RECORDED / name, out, ignore=shutil.ignore_patterns("README.md"))
    record = json.loads((out / "experiment.json").read_text())
    algos = sorted(p.parent.parent.name for p in out.glob("*/seed_0/config.json"))

    overrides = dict(record["overrides"])
    if record["env_id"].startswith("PushingMass"):
        # recorded with the paper's world model, which the entry no longer sets: given back, as the README says
        overrides["model_kwargs"] = PAPER_MODEL_OVERRIDE

    def plan_settings():
        return ExperimentSettings(
            record["protocol"],
            record["env_id"],
            out,
            algos=algos,
            seeds=[0],
            timesteps=record["timesteps"],
            hyperparams=overrides,
            eval_freq=record["eval_freq"],
        )

    def plan():
        return prepare_experiment(plan_settings())

    specs = plan().specs  # checks every cell's identity: raises if one changed
    assert len(specs) == len(algos)
    if "model_kwargs" in overrides:  # the entry's own world model is another one: refused, naming it
        with pytest.raises(RunnerError, match="property_structure"):
            prepare_experiment(replace(plan_settings(), hyperparams=record["overrides"]))
    # the check is not vacuous: another evaluation seed is refused
    monkeypatch.setattr(cell, "EVAL_SEED", schema.EVAL_SEED + 1)
    with pytest.raises(RunnerError, match="eval_seed"):
        plan()


# ------------------------------------------------------------------------------------ model_kwargs
def test_runner_model_kwargs_override_updates_the_entry_key_by_key() -> None:
    entry = yaml.safe_load((Path(schema.__file__).parent.parent / "hyperparams" / "mbpo.yml").read_text())["PuckMass-v0"]
    for given in ("dict(patience=7, epoch_size=1024)", {"patience": 7, "epoch_size": 1024}):
        config = load_config("mbpo", "PuckMass-v0", {"model_kwargs": given})
        assert config.entry["model_kwargs"] == {**entry["model_kwargs"], "patience": 7, "epoch_size": 1024}
        json.dumps(config.entry)  # the records store it
        model = cell.build_model(config, gym.make("PuckMass-v0"), seed=0, device="cpu")
        assert (model.model_patience, model.model_epoch_size, model.model_property_structure) == (7, 1024, "linear")
    with pytest.raises(ValueError, match=r"model_kwargs: unknown key 'patiense'; did you mean 'patience'\?"):
        load_config("mbpo", "PuckMass-v0", {"model_kwargs": "dict(patiense=7)"})
    with pytest.raises(ValueError, match=r"unknown key 'model_patience'.*model_kwargs"):
        load_config("mbpo", "PuckMass-v0", {"model_patience": 7})


def test_recorded_flat_model_settings_read_as_model_kwargs() -> None:
    from sb3_causaldyna.common.dynamics.settings import moved_to_model_kwargs

    recorded = {"gradient_steps": 5, "ensemble_size": 7, "model_epoch_size": 4000, "holdout_ratio": 0.2}
    assert moved_to_model_kwargs(recorded) == {
        "gradient_steps": 5,
        "model_kwargs": {"ensemble_size": 7, "epoch_size": 4000, "holdout_ratio": 0.2},
    }
    assert moved_to_model_kwargs({"gradient_steps": 5}) == {"gradient_steps": 5}
