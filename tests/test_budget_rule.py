"""One budget rule: every front-end refuses a training budget < 1 with the same message (issue 36, item 2).

SB3's ``learn`` accepts 0 and negative budgets (and trains nothing) and rl-zoo3 reads ``-n`` <= 0 as
"the YAML's n_timesteps"; the package's front-ends refuse them all, naming the parameter and the value.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest
import torch as th
import yaml

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.checks import BUDGET_RULE, check_budget
from sb3_causaldyna.experiments.runner import main as experiment_main
from sb3_causaldyna.hyperparams.schema import HYPERPARAMS_DIR
from sb3_causaldyna.zoo import train_main

th.set_num_threads(1)

ENV_ID = "PuckMass-v0"


def test_check_budget_accepts_whole_numbers_and_refuses_the_rest() -> None:
    assert check_budget("n", 5) == 5 and check_budget("n", 6e5) == 600_000 and isinstance(check_budget("n", 6e5), int)
    for bad in (0, -5, 0.5, 1.5, float("nan"), float("inf"), True, "100", None):
        with pytest.raises(ValueError, match=f"^n={bad!r} must be a whole number of env steps >= 1"):
            check_budget("n", bad)


@pytest.mark.parametrize("cls", [MBPO, CausalDyna])
@pytest.mark.parametrize("budget", [0, -5])
def test_learn_refuses_a_non_positive_budget_without_the_random_steps_warning(cls: type, budget: int) -> None:
    model = cls("MlpPolicy", ENV_ID, learning_starts=100, policy_kwargs={"net_arch": [8]}, model_kwargs=dict(net_arch=[8]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "only collect random-action transitions" warning first
        with pytest.raises(ValueError, match=re.escape(f"total_timesteps={budget} {BUDGET_RULE}")):
            model.learn(budget)
        with pytest.raises(ValueError, match=f"^total_timesteps={budget} "):
            model.learn(budget, reset_num_timesteps=False)
    assert model.num_timesteps == 0


def _one_line_error(prog: str, capsys: pytest.CaptureFixture) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"{prog}: error: "), err
    return err.removeprefix(f"{prog}: error: ")


def _train(args: list[str], capsys: pytest.CaptureFixture) -> str:
    with pytest.raises(SystemExit) as info:
        train_main(args)
    assert info.value.code == 2
    return _one_line_error("causaldyna-train", capsys)


@pytest.mark.parametrize("option", [["-n", "-5"], ["-n", "0"], ["--n-timesteps=-5"], ["-n-5"]])
def test_causaldyna_train_refuses_a_non_positive_n(
    option: list[str], tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """rl-zoo3 would train the YAML's whole budget for -n -5."""
    monkeypatch.chdir(tmp_path)
    value = int(option[-1].rsplit("=", 1)[-1].removeprefix("-n"))
    err = _train(["--algo", "causaldyna", "--env", ENV_ID, *option, "-f", "logs"], capsys)
    assert err == f"-n={value} {BUDGET_RULE}"
    assert not (tmp_path / "logs").exists()


def _yaml_with_budget(directory: Path, algo: str, budget: float) -> Path:
    entries = yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())
    entries[ENV_ID]["n_timesteps"] = budget
    directory.mkdir(exist_ok=True)
    path = directory / f"{algo}.yml"
    path.write_text(yaml.safe_dump(entries))
    return path


@pytest.mark.parametrize("algo", ["causaldyna", "sac"])
def test_causaldyna_train_refuses_a_non_positive_yaml_budget(
    algo: str, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Before, ``n_timesteps: -5`` trained 0 steps and exited 0 (SAC's learn accepts it)."""
    monkeypatch.chdir(tmp_path)
    conf = _yaml_with_budget(tmp_path / "conf", algo, -5)
    err = _train(["--algo", algo, "--env", ENV_ID, "-conf", str(conf), "-f", "logs"], capsys)
    assert f"{conf} [{ENV_ID}]: n_timesteps=-5 {BUDGET_RULE}" in err
    assert not list((tmp_path / "logs" / algo).glob(f"{ENV_ID}_*"))


def test_causaldyna_experiment_refuses_a_non_positive_budget(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    base = ["ood", "--env", ENV_ID, "--algos", "sac", "--seed", "0"]
    assert experiment_main([*base, "-n", "-5", "-f", str(tmp_path / "a")]) == 2
    assert _one_line_error("causaldyna-experiment", capsys) == f"--timesteps=-5 {BUDGET_RULE}"
    # the YAML's budget (no --timesteps) follows the same rule
    _yaml_with_budget(tmp_path / "conf", "sac", -5)
    assert experiment_main([*base, "--hyperparams-dir", str(tmp_path / "conf"), "-f", str(tmp_path / "b")]) == 2
    assert f"[{ENV_ID}]: n_timesteps=-5 {BUDGET_RULE}" in _one_line_error("causaldyna-experiment", capsys)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_no_shipped_command_passes_a_non_positive_budget() -> None:
    """The examples, docs and README follow the rule (the zoo example passed ``-n -1`` for "the YAML's budget")."""
    root = Path(__file__).resolve().parents[1]
    files = [
        root / "README.md",
        *(root / "docs").rglob("*.md"),
        *(root / "examples").rglob("*.sh"),
        *(root / "examples").rglob("*.py"),
    ]
    bad = re.compile(r"(?:^|\s)(?:-n|--n-timesteps|--timesteps)[ =]+[\"']?(?:-\d|0\b)|:--\d")
    found = [
        f"{path.relative_to(root)}: {line.strip()}"
        for path in files
        for line in path.read_text().splitlines()
        if bad.search(line)
    ]
    assert not found, found
