"""Every example in examples/ runs to completion at a tiny budget, as a user would start it.

The examples are scripts, not library code: they run here as separate processes (``python
examples/...`` and ``bash examples/zoo/...``) from a temporary folder, so a renamed function, a
changed default or a broken command line in them fails the suite instead of the user.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
#: A budget at which each example fits a model and trains a few hundred steps: seconds.
SMOKE_TIMESTEPS = "600"


def run(command: list[str], cwd: Path, **extra_env: str) -> subprocess.CompletedProcess:
    # the console scripts (causaldyna-train, ...) sit beside this interpreter, also in a venv not activated
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    env = {**os.environ, "PATH": path, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1", **extra_env}
    env.pop("CAUSALDYNA_TRACEBACK", None)
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{command} exited {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def test_python_api_example_trains_sweeps_and_saves(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = run(
        [sys.executable, str(EXAMPLES / "python_api.py"), "--timesteps", SMOKE_TIMESTEPS, "--episodes", "1", "--out", str(out)],
        cwd=tmp_path,
    )
    for key in ("auc_ratio_train", "auc_ratio_test", "fsr_seen", "fsr_unseen"):
        assert key in result.stdout
    assert (out / "causaldyna_puckmass.zip").is_file()
    assert (out / "sweep.png").stat().st_size > 0
    curve = (out / "learning_curve.csv").read_text().splitlines()
    assert curve[0].startswith("timesteps") and len(curve) >= 3  # header, the untrained policy, later points


def test_custom_property_env_example_reads_its_budget_from_the_environment(tmp_path: Path) -> None:
    result = run(
        [sys.executable, str(EXAMPLES / "custom_property_env.py"), "--episodes", "1"],
        cwd=tmp_path,
        CAUSALDYNA_EXAMPLE_TIMESTEPS=SMOKE_TIMESTEPS,
    )
    # the layout CausalDyna reads: goal and friction constant, friction the property
    assert "constant entries: [3, 4] properties: {'friction': 4}" in result.stdout
    assert "FSR seen" in result.stdout and "FSR unseen" in result.stdout


@pytest.mark.skipif(sys.platform == "win32", reason="a bash script")
def test_zoo_example_trains_replays_and_tunes(tmp_path: Path) -> None:
    run(
        ["bash", str(EXAMPLES / "zoo" / "train_and_tune.sh")],
        cwd=tmp_path,
        CAUSALDYNA_EXAMPLE_TIMESTEPS=SMOKE_TIMESTEPS,
        CAUSALDYNA_EXAMPLE_TRIALS="1",
        CAUSALDYNA_EXAMPLE_LOGS="zoo-logs",
    )
    run_dir = tmp_path / "zoo-logs" / "causaldyna" / "PuckMass-v0_1"
    assert (run_dir / "PuckMass-v0.zip").is_file()
    final = json.loads((run_dir / "final_fractional_success.json").read_text())
    assert "fractional_success" in final, final
    # the YAML's env_kwargs and constructor parameters reached the run (rl-zoo3 saves what it used)
    config = (run_dir / "PuckMass-v0" / "config.yml").read_text()
    assert "counterfactual_space" in config and "rollout_length" in config
    journals = list((tmp_path / "zoo-logs" / "causaldyna" / "optuna").glob("*.log"))
    assert journals, "the Optuna study's journal file is missing"
