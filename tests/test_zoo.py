"""rl-zoo3 training / enjoy / record-video / plots and Optuna tuning through the package's command line.

Runs on PuckMass-v0 (the fast numpy env) with tiny networks and a few hundred steps; the hyperparameter
files are additionally checked by constructing every entry (TriFinger ids included) without learning.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pandas as pd
import pytest
import torch as th
import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_causaldyna_envs
from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.evaluation import episode_fractional_success
from sb3_causaldyna.hyperparams.schema import HYPERPARAMS_DIR
from sb3_causaldyna.zoo import (
    CausalDynaExperimentManager,
    CounterfactualFSRWrapper,
    enjoy_main,
    record_video_main,
    register_algorithms,
    sample_causaldyna_params,
    train_main,
)

th.set_num_threads(1)

ENV_ID = "PuckMass-v0"
#: PuckMass-v0 trains on mass U[0.5, 1.5]; its test distribution (test_distributions) is U[1.5, 4.0].
TEST_MASS_RANGE = (1.5, 4.0)
TINY_MODEL = [
    "learning_starts:200",
    "gradient_steps:1",
    "model_kwargs:dict(ensemble_size=2, n_elites=2, net_arch=[16, 16])",
    "n_rollouts:100",
    "rollout_length:2",
    "policy_kwargs:dict(net_arch=[16])",
]
TINY_SAC = ["learning_starts:200", "gradient_steps:1", "policy_kwargs:dict(net_arch=[16])"]
TINY = {"causaldyna": TINY_MODEL, "mbpo": TINY_MODEL, "sac": TINY_SAC}
CLASSES = {"causaldyna": CausalDyna, "mbpo": MBPO, "sac": SAC}
ALGOS = tuple(CLASSES)
BIN = Path(sys.executable).parent


def command_prefix(command: str) -> list[str]:
    """A console script of the package (``python -m sb3_causaldyna.zoo <command>`` if it is not installed)."""
    script = BIN / f"causaldyna-{command}"
    return [str(script)] if script.exists() else [sys.executable, "-m", "sb3_causaldyna.zoo", command]


def cli_env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1", **extra}
    env.pop("CAUSALDYNA_TRACEBACK", None)
    return env


def cli(command: str, *args: str, cwd: Path, timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    """Run a console script of the package, with ``env`` added to the environment."""
    return subprocess.run(
        [*command_prefix(command), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=cli_env(**env)
    )


def train_args(algo: str, *extra: str, n: int = 400) -> list[str]:
    return [
        "--algo",
        algo,
        "--env",
        ENV_ID,
        "-n",
        str(n),
        "--num-threads",
        "1",
        "-f",
        "logs",
        *extra,
        "-params",
        *TINY[algo],
    ]


def check_ok(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 0, f"exit {result.returncode}\nstdout:\n{result.stdout[-3000:]}\nstderr:\n{result.stderr[-3000:]}"


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, subprocess.CompletedProcess]]:
    """One tiny training run per algorithm, in one log folder (causaldyna through the console script,
    mbpo through ``python -m sb3_causaldyna.zoo train``, sac through the console script and with
    ``-verbose 1``, which brings back SB3's logger tables)."""
    root = tmp_path_factory.mktemp("zoo")
    runs = {}
    for algo in ALGOS:
        verbose = ["-verbose", "1"] if algo == "sac" else []
        args = train_args(
            algo,
            "--seed",
            "0",
            "--eval-freq",
            "200",
            "--eval-episodes",
            "2",
            "--final-eval-episodes",
            "3",
            "--progress",
            *verbose,
        )
        if algo == "mbpo":
            env = {**os.environ, "PYTHONUNBUFFERED": "1"}
            result = subprocess.run(
                [sys.executable, "-m", "sb3_causaldyna.zoo", "train", *args],
                cwd=root,
                capture_output=True,
                text=True,
                timeout=120,
                env=env,
            )
        else:
            result = cli("train", *args, cwd=root)
        check_ok(result)
        runs[algo] = (root, result)
    return runs


# ------------------------------------------------------------------------------------ training
@pytest.mark.parametrize("algo", ALGOS)
def test_train_writes_zoo_layout_and_model_loads(trained, algo: str) -> None:
    root, result = trained[algo]
    run = root / "logs" / algo / f"{ENV_ID}_1"
    for name in (f"{ENV_ID}.zip", "evaluations.npz", "best_model.zip", "0.monitor.csv", "final_fractional_success.json"):
        assert (run / name).is_file(), name
    for name in ("config.yml", "args.yml", "command.txt"):
        assert (run / ENV_ID / name).is_file(), name
    # the package's file is the default --conf-file, chosen per algo, and -params went on top of it
    args = yaml.load((run / ENV_ID / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert Path(args["conf_file"]) == HYPERPARAMS_DIR / f"{algo}.yml"
    config = dict(yaml.load((run / ENV_ID / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert config["learning_starts"] == 200
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [200, 400]

    model = CLASSES[algo].load(run / f"{ENV_ID}.zip", device="cpu")
    if algo == "causaldyna":
        assert model.rollout_length == 2 and model.counterfactual_ratio == pytest.approx(0.2)  # -params / YAML
    if algo == "mbpo":
        assert type(model).__name__ == "MBPO" and not hasattr(model, "counterfactual_ratio"), (
            "MBPO has no counterfactual rollouts"
        )
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)

    assert "400/400" in result.stdout  # --progress: rl-zoo3's progress bar
    # --progress alone: not rl-zoo3's dump of the file and its entry (it is in config.yml), which sac's -verbose 1 brings back
    assert ("Default hyperparameters for environment" in result.stdout) == (algo == "sac")
    assert ("'learning_starts'" in result.stdout) == (algo == "sac")
    # quiet by default with --progress: no SB3 logger table (they show with -verbose 1)
    tables = [line for line in result.stdout.splitlines() if line.startswith("| ")]
    assert bool(tables) == (algo == "sac"), tables[:5]

    # rl-zoo3's tools see the paper's metric: monitor.csv and evaluations.npz carry fractional success
    monitor = pd.read_csv(run / "0.monitor.csv", skiprows=1)
    assert {"is_success", "episode_fractional_success"} <= set(monitor.columns) and len(monitor) == 10
    assert monitor["episode_fractional_success"].between(0, 1).all()
    assert evaluations["fractional_success"].shape == evaluations["results"].shape == (2, 2)
    assert evaluations["successes"].shape == (2, 2)
    assert ((evaluations["fractional_success"] >= 0) & (evaluations["fractional_success"] <= 1)).all()
    # the run ends with the final FSR evaluation and the model path
    lines = result.stdout.strip().splitlines()
    assert lines[-1] == f"Saved model: logs/{algo}/{ENV_ID}_1/{ENV_ID}.zip"
    train_line = next(
        line for line in lines if line.startswith("Final mean fractional success (3 episodes, training distribution): ")
    )
    final = json.loads((run / "final_fractional_success.json").read_text())
    assert final["protocol"] == "ood" and set(final["fractional_success"]) == {"train", "test"}
    assert float(train_line.rsplit(":", 1)[1]) == pytest.approx(final["fractional_success"]["train"], abs=0.005)
    assert all(0.0 <= v <= 1.0 for v in final["fractional_success"].values())
    # each final line's episode count is the one the file records for that group (20 in all for the default 10)
    assert final["n_episodes_by_group"] == {"train": 3, "test": 3} and final["n_episodes"] == 6
    for group, label in (("train", "training distribution"), ("test", "test distribution")):
        assert any(
            line.startswith(f"Final mean fractional success ({final['n_episodes_by_group'][group]} episodes, {label}): ")
            for line in lines
        )


def test_enjoy_record_video_and_plots(trained) -> None:
    root, _ = trained["causaldyna"]
    enjoy = cli("enjoy", "--algo", "causaldyna", "--env", ENV_ID, "--no-render", "-n", "90", "--num-threads", "1", cwd=root)
    check_ok(enjoy)
    assert "Mean reward" in enjoy.stdout and f"logs/causaldyna/{ENV_ID}_1/{ENV_ID}.zip" in enjoy.stdout
    # and the paper's metric, over the episodes enjoy ran (90 steps: two 40-step episodes)
    assert "Success rate: " in enjoy.stdout  # rl-zoo3's own line, from info["is_success"]
    fsr_line = enjoy.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"Mean fractional success: \d\.\d\d \+/- \d\.\d\d \(2 episodes\)", fsr_line), fsr_line

    video = cli("record-video", "--algo", "causaldyna", "--env", ENV_ID, "-n", "20", cwd=root)
    check_ok(video)
    assert list((root / "logs" / "causaldyna" / f"{ENV_ID}_1" / "videos").glob("*.mp4"))

    pytest.importorskip("scipy", reason="rl_zoo3.plots.all_plots imports scipy")
    # rl-zoo3's plots of fractional success: all_plots on the evaluations' key (plot_train on monitor.csv's is_success below)
    out = root / "all_plots"
    plots = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.plots.all_plots", "-a", *ALGOS, "-e", ENV_ID, "-f", "logs", "-k", "fractional_success"]
        + ["--no-display", "-o", str(out)],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
        env=cli_env(),
    )
    check_ok(plots)
    with open(f"{out}.pkl", "rb") as f:
        results = pickle.load(f)
    assert {f"{algo.upper()}-logs" for algo in ALGOS} <= set(results[ENV_ID])
    evaluations = np.load(root / "logs" / "causaldyna" / f"{ENV_ID}_1" / "evaluations.npz")
    curve = results[ENV_ID]["CAUSALDYNA-logs"]
    assert np.allclose(np.ravel(curve["mean"]), evaluations["fractional_success"].mean(axis=1))
    train_plot = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.plots.plot_train", "-a", "causaldyna", "-e", ENV_ID, "-f", "logs", "-y", "success"]
        + ["-w", "2"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
        env=cli_env(),
    )
    check_ok(train_plot)
    assert "No data available" not in train_plot.stdout

    # the package's plot: two decimals, a PNG without a display (rl-zoo3's all_plots prints "0 +/- 0" for 0.26)
    ours = cli("plot", "-e", ENV_ID, "-f", "logs", "-o", "curves.png", cwd=root)
    check_ok(ours)
    for algo in ALGOS:
        pattern = rf"  {algo}: 1 run, last evaluation at 400 steps: mean fractional success \d\.\d\d, success rate \d\.\d\d"
        assert re.search(pattern, ours.stdout), ours.stdout
    assert (root / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_folder_is_claimed_atomically(tmp_path: Path) -> None:
    """rl-zoo3 picks ``<env>_<latest + 1>`` when a manager is built: two built before either creates it pick the same id."""
    register_algorithms()
    managers = [
        CausalDynaExperimentManager(argparse.Namespace(conf_file=None), "causaldyna", ENV_ID, str(tmp_path), verbose=0)
        for _ in range(2)
    ]
    assert managers[0].save_path == managers[1].save_path  # the race
    for manager in managers:
        manager.create_log_folder()
    assert [Path(m.save_path).name for m in managers] == [f"{ENV_ID}_1", f"{ENV_ID}_2"]
    assert all(Path(m.params_path) == Path(m.save_path) / ENV_ID and Path(m.params_path).is_dir() for m in managers)


def test_concurrent_runs_get_own_folders_with_tensorboard_and_quiet_progress(tmp_path: Path) -> None:
    """Two runs started at once in one log folder, one with -tb (tensorboard is a dependency), one with --verbose 1."""
    common = ["--seed", "0", "--progress", "--eval-freq", "-1", "--final-eval-episodes", "1"]
    runs = [
        subprocess.Popen(
            [*command_prefix("train"), *train_args("causaldyna", *common, *extra)],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=cli_env(),
        )
        for extra in (["-tb", "tb"], ["--verbose", "1"])
    ]
    outputs = [run.communicate(timeout=240) for run in runs]
    for run, (out, err) in zip(runs, outputs, strict=True):
        assert run.returncode == 0, f"{out[-2000:]}\n{err[-2000:]}"
    saved = [out.strip().splitlines()[-1] for out, _ in outputs]
    assert sorted(saved) == [f"Saved model: logs/causaldyna/{ENV_ID}_{i}/{ENV_ID}.zip" for i in (1, 2)]
    for line in saved:
        run_folder = tmp_path / Path(line.removeprefix("Saved model: ")).parent
        assert (run_folder / f"{ENV_ID}.zip").is_file() and (run_folder / "0.monitor.csv").is_file()
        assert len(pd.read_csv(run_folder / "0.monitor.csv", skiprows=1)) == 10  # one run's episodes, not two

    quiet, verbose = (out.splitlines() for out, _ in outputs)
    assert not [line for line in quiet if line.startswith("| ")]  # the bar and the final lines
    assert "400/400" in "\n".join(quiet) and quiet[-3].startswith("Final mean fractional success (1 episode, training")
    assert any(line.startswith("|    actor_loss") for line in verbose)  # SB3's tables, asked for

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = (tmp_path / "tb" / ENV_ID).glob("*/events.out.tfevents.*")
    accumulator = EventAccumulator(str(events))
    accumulator.Reload()
    assert {"train/actor_loss", "model/holdout_mse", "rollout/ep_rew_mean"} <= set(accumulator.Tags()["scalars"])


def test_tensorboard_missing_is_one_line_error_and_no_run_folder(tmp_path: Path) -> None:
    """What a -tb run does where tensorboard cannot be imported (hidden here by a package that fails to import)."""
    hidden = tmp_path / "hide" / "tensorboard"
    hidden.mkdir(parents=True)
    (hidden / "__init__.py").write_text("raise ImportError('tensorboard hidden by the test')\n")
    result = cli("train", *train_args("causaldyna", "-tb", "tb", "--progress"), cwd=tmp_path, PYTHONPATH=str(hidden.parent))
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1] == (
        "causaldyna-train: error: -tb 'tb': tensorboard cannot be imported; pip install tensorboard"
    )
    assert not list((tmp_path / "logs" / "causaldyna").glob(f"{ENV_ID}_*")) and not (tmp_path / "tb").exists()


class NegatedReward(gym.Wrapper):
    """Reward and fractional success disagree: the better a policy pushes, the lower its reward."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, -reward, terminated, truncated, info


def test_eval_callback_keeps_the_best_model_by_fractional_success(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from stable_baselines3.common.logger import configure

    from sb3_causaldyna.zoo.callbacks import FractionalSuccessEvalCallback

    # the wrapper inside the Monitor: the episode returns SB3 evaluates are the negated ones
    eval_env = make_vec_env(lambda: NegatedReward(gym.make(ENV_ID)), n_envs=1, seed=3)
    model = SAC("MlpPolicy", gym.make(ENV_ID), policy_kwargs={"net_arch": [8]}, device="cpu")
    model.set_logger(configure(None, []))
    callback = FractionalSuccessEvalCallback(
        eval_env, n_eval_episodes=4, eval_freq=1, log_path=str(tmp_path), best_model_save_path=str(tmp_path), verbose=1
    )
    callback.init_callback(model)
    best = tmp_path / "best_model.zip"

    model.predict = push_to_goal  # first evaluation: the controller (high FSR, low negated reward)
    callback.on_step()
    assert best.is_file()
    best.unlink()
    model.predict = lambda obs, *args, **kwargs: (np.zeros((len(obs), 2), dtype=np.float32), None)  # then: standing still
    callback.on_step()

    evaluations = np.load(tmp_path / "evaluations.npz")
    fsr, reward = evaluations["fractional_success"].mean(axis=1), evaluations["results"].mean(axis=1)
    assert fsr[0] > fsr[1] and reward[1] > reward[0]  # the check is not vacuous: the two measures disagree
    assert not best.exists()  # the reward improved, the FSR did not: no new best model
    assert callback.best_score == pytest.approx(fsr[0])
    assert evaluations["successes"].shape == (2, 4)
    # one kind of "New best" line, the one the best model follows (SB3's by reward was printed at both evaluations)
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("New best")]
    assert printed == ["New best mean fractional success!"]
    assert callback.best_mean_reward == pytest.approx(reward[1])  # SB3's own record is kept (its stop callbacks read it)


def test_new_best_line_filter_under_rich_progress_bar_in_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    """In a terminal, SB3's progress bar (rich) replaces sys.stdout by a FileProxy of its console: the filter must
    neither loop through it nor lose the other lines."""
    import io
    import threading

    from rich.console import Console
    from rich.file_proxy import FileProxy

    from sb3_causaldyna.zoo.callbacks import SB3_NEW_BEST_LINE, _dropped_stdout_line

    terminal = io.StringIO()
    console = Console(force_terminal=True)  # no file: it writes to sys.stdout's proxied file, as rich's Live does
    monkeypatch.setattr(sys, "stdout", FileProxy(console, terminal))
    seen: dict[str, bool] = {}

    def evaluation_output() -> None:
        with _dropped_stdout_line(SB3_NEW_BEST_LINE):
            print("Eval num_timesteps=200, episode_reward=1.00 +/- 0.00")
            print(SB3_NEW_BEST_LINE)
            seen["isatty"] = sys.stdout.isatty()  # the rest is the target's
        sys.stdout.flush()

    # in a thread: a filter that the console writes back into loops forever
    thread = threading.Thread(target=evaluation_output, daemon=True)
    thread.start()
    thread.join(timeout=30)
    assert not thread.is_alive(), "the console's output went round through the filter"
    assert terminal.getvalue().splitlines() == ["Eval num_timesteps=200, episode_reward=1.00 +/- 0.00"]
    assert seen == {"isatty": terminal.isatty()}


# ------------------------------------------------------------------------------------ hyperparameter files
def _entries() -> list[tuple[str, str]]:
    return [(algo, env_id) for algo in ALGOS for env_id in yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())]


def test_hyperparameter_files_cover_every_task() -> None:
    expected = set(sb3_causaldyna_envs.ENV_IDS)
    paper = {"counterfactual_ratio": {"": 0.2, "Unbalanced": 0.667}}
    for algo in ALGOS:
        entries = yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())
        assert set(entries) == expected, algo
        for env_id in expected - {"PuckMass-v0", "PuckMassUnbalanced-v0"}:
            entry = entries[env_id]
            unbalanced = "Unbalanced" in env_id
            assert entry["n_timesteps"] == (1.2e6 if env_id == "PickingMass-v0" else 6e5), env_id
            assert entry["buffer_size"] == (1_000_000 if algo == "sac" else 100_000)
            assert (entry["learning_rate"], entry["batch_size"], entry["gradient_steps"]) == (1e-4, 256, 5)
            assert entry["policy_kwargs"] == "dict(net_arch=[256, 256])"
            if algo != "sac":
                model = entry["model_kwargs"]
                assert model["net_arch"] == [200, 200, 200] and model["ensemble_size"] == 7
                # the paper's model lr [B], but on the mass tasks issue 33 measured (tests/test_task_settings.py)
                model_lr = 1e-3 if env_id.startswith("PushingMass") else 3e-4
                assert (model["learning_rate"], model["batch_size"], entry["model_train_freq"]) == (model_lr, 256, 250)
                assert (entry["rollout_length"], entry["real_ratio"]) == (10, 0.2)
            if algo == "causaldyna":
                assert entry["counterfactual_ratio"] == paper["counterfactual_ratio"]["Unbalanced" if unbalanced else ""]
            else:
                assert "counterfactual_ratio" not in entry


def test_params_model_kwargs_update_the_entry_key_by_key(tmp_path: Path) -> None:
    """-params model_kwargs:dict(...) changes the keys it names; the entry's other world-model settings stay."""
    register_algorithms()
    given = {"model_kwargs": {"patience": 9, "activation_fn": th.nn.ReLU}}
    manager = CausalDynaExperimentManager(
        argparse.Namespace(conf_file=None), "causaldyna", ENV_ID, str(tmp_path), hyperparams=given, verbose=0
    )
    hyperparams, saved = manager.read_hyperparameters()
    entry = yaml.safe_load((HYPERPARAMS_DIR / "causaldyna.yml").read_text())[ENV_ID]["model_kwargs"]
    assert hyperparams["model_kwargs"] == {**entry, "patience": 9, "activation_fn": th.nn.ReLU}
    assert saved["model_kwargs"] == hyperparams["model_kwargs"] and entry["property_structure"] == "linear"
    kwargs, *_ = manager._preprocess_hyperparams(hyperparams)
    model = CausalDyna(kwargs.pop("policy"), ENV_ID, device="cpu", **kwargs)
    assert (model.model_patience, model.model_property_structure, model.ensemble_size) == (9, "linear", 5)
    assert type(model.dynamics_model.ensemble.activation) is th.nn.ReLU


@pytest.mark.parametrize(("algo", "env_id"), _entries())
def test_every_entry_constructs_its_algorithm(algo: str, env_id: str, tmp_path: Path) -> None:
    """rl-zoo3's own reading and preprocessing of the entry, then construction (no learning)."""
    register_algorithms()
    manager = CausalDynaExperimentManager(argparse.Namespace(conf_file=None), algo, env_id, str(tmp_path), verbose=0)
    hyperparams, _ = manager.read_hyperparameters()
    hyperparams, *_ = manager._preprocess_hyperparams(hyperparams)
    env = manager.create_envs(1, no_log=True)
    try:
        model = CLASSES[algo](env=env, device="cpu", verbose=0, **hyperparams)
    finally:
        env.close()
    assert (model.buffer_size, model.gradient_steps, model.learning_starts) == (
        hyperparams["buffer_size"],
        hyperparams["gradient_steps"],
        hyperparams["learning_starts"],
    )
    assert model.policy.net_args["net_arch"] == hyperparams["policy_kwargs"]["net_arch"]
    if algo != "sac":
        settings = hyperparams["model_kwargs"]
        assert model.ensemble_size == settings["ensemble_size"] and model.model_net_arch == settings["net_arch"]
        assert model.rollout_length == hyperparams["rollout_length"]
    if algo == "causaldyna":
        assert model.counterfactual_space is not None, "the env's counterfactual space was not found"
        assert model.counterfactual_ratio == hyperparams["counterfactual_ratio"]


# ------------------------------------------------------------------------------------ tuning objective
def push_to_goal(obs: np.ndarray, state=None, episode_start=None, deterministic: bool = True):
    """A scripted PD controller of PuckMass (obs: time, position, velocity, goal, mass) that reaches some goals."""
    position, velocity, goal = obs[..., 1:3], obs[..., 3:5], obs[..., 5:7]
    return np.clip(3.0 * (goal - position) - 1.5 * velocity, -1, 1).astype(np.float32), None


class Controller:
    """``push_to_goal`` as an SB3-style predictor."""

    predict = staticmethod(push_to_goal)


@pytest.mark.parametrize(("env_id", "check"), [("PuckMass-v0", "range"), ("PuckMassUnbalanced-v0", "tail")])
def test_tuning_eval_env_draws_test_distribution_and_scores_fsr(env_id: str, check: str) -> None:
    wrapped = CounterfactualFSRWrapper(gym.make(env_id))
    reference = gym.make(env_id)
    test_distribution = reference.unwrapped.test_distributions
    for seed in range(8):
        obs, _ = wrapped.reset(seed=seed)
        rewards, done = [], False
        while not done:
            obs, reward, terminated, truncated, _ = wrapped.step(push_to_goal(obs)[0])
            rewards.append(reward)
            done = terminated or truncated
        # the same episode without the wrapper, scored by the evaluation tools
        obs, _ = reference.reset(seed=seed, options=dict(test_distribution))
        assert reference.unwrapped.properties["mass"] == wrapped.records[-1]["mass"]
        successes, done = [], False
        while not done:
            obs, _, terminated, truncated, info = reference.step(push_to_goal(obs)[0])
            successes.append(info["fractional_success"])
            done = terminated or truncated
        expected = episode_fractional_success(successes)
        assert wrapped.records[-1]["fsr"] == pytest.approx(expected)
        assert sum(rewards) == pytest.approx(expected) and all(r == 0 for r in rewards[:-1])
    masses = [r["mass"] for r in wrapped.records]
    if check == "range":  # out of the training range U[0.5, 1.5]
        assert all(TEST_MASS_RANGE[0] <= m <= TEST_MASS_RANGE[1] for m in masses)
    else:  # only the tail values, never the head 1.0
        assert set(masses) <= {0.25, 3.0} and len(set(masses)) == 2
    assert any(r["fsr"] > 0 for r in wrapped.records), "the controller should reach some goals, or the check is vacuous"

    # through SB3's evaluate_policy with rl-zoo3's Monitor inside: the mean "reward" is the mean FSR
    venv = make_vec_env(env_id, n_envs=1, seed=0, wrapper_class=CounterfactualFSRWrapper)
    mean, _ = evaluate_policy(Controller(), venv, n_eval_episodes=4, deterministic=True)
    records = venv.envs[0].records
    assert mean == pytest.approx(np.mean([r["fsr"] for r in records[:4]]))


def _manager(tmp_path: Path, conf: str, optimize: bool) -> CausalDynaExperimentManager:
    register_algorithms()
    return CausalDynaExperimentManager(
        argparse.Namespace(conf_file=conf),
        "causaldyna",
        ENV_ID,
        str(tmp_path / "logs"),
        n_timesteps=100,
        optimize_hyperparameters=optimize,
        config=conf,
        verbose=0,
    )


@pytest.mark.parametrize("optimize", [True, False])
def test_only_the_tuning_eval_env_is_on_the_test_distribution(tmp_path: Path, optimize: bool) -> None:
    """The entry's env_kwargs (here: the unbalanced preset) reach the eval env, and only --optimize wraps it."""
    conf = _conf_with(tmp_path, env_kwargs={"preset": "unbalanced"}, model_kwargs=dict(ensemble_size=2, n_elites=2, net_arch=[8]))
    manager = _manager(tmp_path, conf, optimize)
    manager.setup_experiment()
    eval_env = manager.create_envs(1, eval_env=True).envs[0]
    train_env = manager.create_envs(1, no_log=True).envs[0]
    assert eval_env.unwrapped.preset == train_env.unwrapped.preset == "unbalanced"
    assert not isinstance(train_env, CounterfactualFSRWrapper)
    assert isinstance(eval_env, CounterfactualFSRWrapper) == optimize
    if optimize:
        assert eval_env.test_distribution == {"mass": sb3_causaldyna_envs.Choice((0.25, 3.0))}


def test_sampler_returns_constructor_kwargs() -> None:
    study = optuna.create_study()
    trial = study.ask()
    params = sample_causaldyna_params(trial, 2, 1, {})
    assert set(params) == {"counterfactual_ratio", "rollout_length"}
    assert trial.distributions["counterfactual_ratio"] == optuna.distributions.FloatDistribution(0.0, 1.0)
    assert trial.distributions["rollout_length"] == optuna.distributions.IntDistribution(1, 20)
    CausalDyna(ENV_ID, learning_starts=10, model_kwargs=dict(ensemble_size=2, net_arch=[8]), **params)  # valid values


# ------------------------------------------------------------------------------------ --optimize
OPTIMIZE = ["--optimize", "--n-evaluations", "2", "--eval-episodes", "3", "--sampler", "random"]


def optimize_args(n_trials: int, *extra: str, n: int = 300) -> list[str]:
    return train_args("causaldyna", *OPTIMIZE, "--n-trials", str(n_trials), *extra, n=n)


def test_optimize_default_storage_objective_on_test_distribution_and_resume(tmp_path: Path) -> None:
    check_ok(result := cli("train", *optimize_args(2, "--pruner", "median", "--seed", "1"), cwd=tmp_path))
    (journal,) = (tmp_path / "logs" / "causaldyna" / "optuna").glob(f"causaldyna_{ENV_ID}_300-steps_*.log")
    reports = list((tmp_path / "logs" / "causaldyna").glob(f"report_{ENV_ID}_2-trials-300-random-median_*.csv"))
    assert len(reports) == 1 and (reports[0].with_suffix(".pkl")).is_file()
    assert "Best trial" in result.stdout

    # the same command resumes the study (here: one more trial)
    check_ok(cli("train", *optimize_args(1, "--pruner", "median", "--seed", "2"), cwd=tmp_path))
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    study = optuna.load_study(study_name=journal.stem, storage=storage)
    trials = study.get_trials()
    assert [t.number for t in trials] == [0, 1, 2]
    assert "test_distributions" in study.user_attrs["objective"]
    for trial in trials:
        assert trial.state == optuna.trial.TrialState.COMPLETE
        assert set(trial.params) == {"counterfactual_ratio", "rollout_length"}
        assert 0.0 <= trial.params["counterfactual_ratio"] <= 1.0 and 1 <= trial.params["rollout_length"] <= 20
        # pruning sees the intermediate evaluations: 2 of them, each a mean FSR
        assert sorted(trial.intermediate_values) == [1, 2]
        episodes = trial.user_attrs["test_episodes"]
        assert len(episodes) == 2 * 3
        # every evaluation episode's property came from the test distribution, outside the training range
        assert all(TEST_MASS_RANGE[0] <= e["mass"] <= TEST_MASS_RANGE[1] for e in episodes)
        # the objective is the mean FSR of the last evaluation (not the return, which is negative here)
        assert trial.value == pytest.approx(np.mean([e["fsr"] for e in episodes[-3:]]))
        assert trial.intermediate_values[1] == pytest.approx(np.mean([e["fsr"] for e in episodes[:3]]))
        assert 0.0 <= trial.value <= 1.0


def test_two_workers_share_one_study(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'study.db'}"
    base = optimize_args(2, "--pruner", "none", "--storage", url, "--study-name", "shared", n=200)
    workers = [
        subprocess.Popen(
            [*command_prefix("train"), *base, "--seed", str(seed)],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (11, 12)
    ]
    outputs = [w.communicate(timeout=180)[0] for w in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-3000:]
    study = optuna.load_study(study_name="shared", storage=url)
    trials = study.get_trials()
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]
    assert len({t._trial_id for t in trials}) == 4
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    # each worker finished its own two trials: every trial is recorded once, by one worker
    finished = [{int(n) for n in re.findall(r"Trial (\d+) finished", out)} for out in outputs]
    assert [len(f) for f in finished] == [2, 2] and finished[0].isdisjoint(finished[1])


# ------------------------------------------------------------------------------------ errors
def run_train_main(args: list[str], capsys: pytest.CaptureFixture) -> str:
    with pytest.raises(SystemExit) as info:
        train_main(args)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("causaldyna-train: error: ")
    return err


def _conf_with(tmp_path: Path, **changes) -> str:
    entries = yaml.safe_load((HYPERPARAMS_DIR / "causaldyna.yml").read_text())
    entries[ENV_ID].update(changes)
    path = tmp_path / "bad.yml"
    path.write_text(yaml.safe_dump(entries))
    return str(path)


def test_params_given_twice_both_count_and_a_key_given_twice_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """rl-zoo3 keeps only the last -params' items, and the last value of a key given twice, silently."""
    monkeypatch.chdir(tmp_path)
    base = ["--algo", "causaldyna", "--env", ENV_ID, "-n", "100", "--num-threads", "1", "-f", "logs"]
    err = run_train_main([*base, "-params", "counterfactual_ratio:1.5", "--hyperparams", "learning_starts:50"], capsys)
    assert "counterfactual_ratio=1.5" in err  # the first -params counts
    err = run_train_main([*base, "-params", "gamma:0.9", "-params", "learning_starts:50", "gamma:0.8"], capsys)
    assert err == "causaldyna-train: error: -params: 'gamma' given twice; give each key once"


def test_a_yaml_budget_below_one_step_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """rl-zoo3 learned for -5 steps (none), saved the untrained model and exited 0."""
    monkeypatch.chdir(tmp_path)
    base = ["--algo", "causaldyna", "--env", ENV_ID, "--num-threads", "1", "-f", "logs"]
    err = run_train_main([*base, "-conf", _conf_with(tmp_path, n_timesteps=-5)], capsys)
    assert "n_timesteps=-5 must be a whole number of env steps >= 1" in err and "bad.yml" in err


def test_bad_values_end_with_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    base = ["--algo", "causaldyna", "--env", ENV_ID, "-n", "100", "--num-threads", "1", "-f", "logs"]
    err = run_train_main([*base, "-params", "counterfactual_ratio:1.5"], capsys)
    assert "counterfactual_ratio=1.5" in err and "[0, 1]" in err
    err = run_train_main([*base, "-conf", _conf_with(tmp_path, counterfactual_ratio=1.5)], capsys)
    assert "counterfactual_ratio=1.5" in err and "bad.yml" in err
    err = run_train_main([*base, "-conf", _conf_with(tmp_path, rollout_lenght=3)], capsys)
    assert "'rollout_lenght'" in err and "bad.yml" in err and "'rollout_length'" in err  # names it, suggests the fix
    err = run_train_main(["--algo", "causaldyna", "--env", "NoSuchEnv-v0", "-n", "100"], capsys)
    assert "NoSuchEnv-v0" in err
    err = run_train_main(["--algo", "mbpo", "--env", ENV_ID, "-n", "100", "-params", "counterfactual_ratio:0.5"], capsys)
    assert "counterfactual_ratio" in err and "mbpo" in err
    # with --optimize the fixed values are checked before any trial runs (not pruned trial after trial)
    err = run_train_main([*base, "--optimize", "--n-trials", "1", "-params", "real_ratio:0"], capsys)
    assert "real_ratio=0" in err
    assert not (tmp_path / "logs" / "causaldyna" / "optuna").exists()
    # a run that never started leaves no run folder behind
    assert not list((tmp_path / "logs" / "causaldyna").glob(f"{ENV_ID}_*"))


def test_bad_model_settings_end_with_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    base = ["--algo", "causaldyna", "--env", ENV_ID, "-n", "100", "--num-threads", "1", "-f", "logs"]
    for param, shown in [
        ("model_kwargs:dict(net_arch=[])", "model_kwargs['net_arch']=[] must be a non-empty list"),
        ("model_kwargs:dict(net_arch=[0])", "model_kwargs['net_arch']=[0] must be"),
        ("model_kwargs:dict(net_arch=[-5])", "model_kwargs['net_arch']=[-5] must be"),
        ("model_kwargs:dict(activation_fn='relu')", "model_kwargs['activation_fn']='relu' must be a torch.nn.Module class"),
        ("model_kwargs:dict(patiense=3)", "model_kwargs: unknown key 'patiense'; did you mean 'patience'?"),
        ("model_patience:3", "unknown key 'model_patience'"),
        ("buffer_size:100", "buffer_size=100 must be >= model_kwargs['batch_size']="),
    ]:
        assert shown in run_train_main([*base, "-params", param], capsys)
    assert not list((tmp_path / "logs" / "causaldyna").glob(f"{ENV_ID}_*"))


def test_unknown_algo_is_one_line_not_argparse_usage(capsys: pytest.CaptureFixture) -> None:
    """argparse printed its usage of all 40 rl-zoo3 options before the one useful line."""
    err = run_train_main(["--algo", "causaldina", "--env", ENV_ID], capsys)
    assert err.startswith("causaldyna-train: error: --algo 'causaldina': unknown (allowed are [")
    assert err.endswith("did you mean 'causaldyna'?") and "'mbpo'" in err
    for main, prog in ((enjoy_main, "causaldyna-enjoy"), (record_video_main, "causaldyna-record-video")):
        with pytest.raises(SystemExit) as info:
            main(["--algo", "nope", "--env", ENV_ID])
        assert info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith(f"{prog}: error: --algo 'nope': unknown (allowed are ["), err


def test_rl_zoo3_train_refuses_causaldyna_and_causaldyna_train_runs_the_same_command(tmp_path: Path) -> None:
    """rl-zoo3 builds --algo's choices before it imports --gym-packages (and has no plugin mechanism): the docs say
    so and name causaldyna-train, which runs an rl-zoo3 user's command unchanged. If rl-zoo3 learns to take
    algorithms from --gym-packages, this test fails: then make ``python -m rl_zoo3.train`` work and update the docs."""
    args = train_args("causaldyna", "--gym-packages", "sb3_causaldyna", "--eval-freq", "-1", n=250)
    refused = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.train", *args], cwd=tmp_path, capture_output=True, text=True, timeout=120, env=cli_env()
    )
    assert refused.returncode == 2 and "invalid choice: 'causaldyna'" in refused.stderr, refused.stderr[-1000:]
    ours = cli("train", *args, cwd=tmp_path)
    check_ok(ours)
    assert ours.stdout.strip().splitlines()[-1] == f"Saved model: logs/causaldyna/{ENV_ID}_1/{ENV_ID}.zip"
    for doc in (Path(__file__).resolve().parents[1] / name for name in ("README.md", "docs/guide/zoo.md")):
        assert "Replace `python -m rl_zoo3.train` by `causaldyna-train`" in " ".join(doc.read_text().split()), doc


def test_console_script_error_has_no_traceback(tmp_path: Path) -> None:
    result = cli("train", *train_args("causaldyna", "-conf", _conf_with(tmp_path, counterfactual_ratio=1.5)), cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith("causaldyna-train: error: causaldyna on PuckMass-v0: counterfactual_ratio=1.5")
    )


def test_evaluations_npz_is_replaced_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An interrupt while evaluations.npz is written leaves the previous evaluations readable (SB3 writes the
    file in place; its copy goes to a scratch file that is removed)."""
    from stable_baselines3.common.logger import configure

    from sb3_causaldyna.zoo.callbacks import FractionalSuccessEvalCallback

    model = SAC("MlpPolicy", gym.make(ENV_ID), policy_kwargs={"net_arch": [8]}, device="cpu")
    model.set_logger(configure(None, []))
    eval_env = make_vec_env(ENV_ID, n_envs=1, seed=3)
    callback = FractionalSuccessEvalCallback(eval_env, n_eval_episodes=2, eval_freq=1, log_path=str(tmp_path))
    callback.init_callback(model)
    model.predict = push_to_goal
    callback.on_step()
    path = tmp_path / "evaluations.npz"
    first = dict(np.load(path))
    assert set(first) == {"timesteps", "results", "ep_lengths", "fractional_success", "successes"}

    real_savez = np.savez

    def interrupted(file, **arrays):
        if not isinstance(file, str):  # the package's write (to an open temporary file): half of it, then Ctrl-C
            file.write(b"PK\x03\x04 partial")
            raise KeyboardInterrupt
        real_savez(file, **arrays)  # SB3's own write, to its scratch path

    monkeypatch.setattr(np, "savez", interrupted)
    with pytest.raises(KeyboardInterrupt):
        callback.on_step()
    monkeypatch.setattr(np, "savez", real_savez)
    kept = dict(np.load(path))
    assert kept.keys() == first.keys() and all(np.array_equal(kept[k], first[k]) for k in first)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evaluations.npz"]  # no scratch, no temporary file left
    callback.on_step()  # the next evaluation writes all three
    assert len(np.load(path)["fractional_success"]) == 3


def test_a_zoo_entry_can_give_sb3_sac_the_onednn_products_by_callback(tmp_path: Path) -> None:
    """rl-zoo3's ``callback`` key builds :class:`~sb3_causaldyna.common.matmul.MatmulBackendCallback` for SB3's SAC
    (which has no ``matmul_backend``), with its argument, and hands it to ``learn()``."""
    from sb3_causaldyna.common.matmul import MatmulBackendCallback

    register_algorithms()
    spec = [{"sb3_causaldyna.common.matmul.MatmulBackendCallback": {"matmul_backend": "onednn"}}]
    manager = CausalDynaExperimentManager(
        argparse.Namespace(conf_file=None), "sac", ENV_ID, str(tmp_path), hyperparams={"callback": spec}, verbose=0
    )
    hyperparams, _ = manager.read_hyperparameters()
    _, _, callbacks, _ = manager._preprocess_hyperparams(hyperparams)  # (hyperparams, env wrapper, callbacks, vec wrapper)
    built = [c for c in callbacks if isinstance(c, MatmulBackendCallback)]
    assert len(built) == 1 and built[0].matmul_backend == "onednn"
