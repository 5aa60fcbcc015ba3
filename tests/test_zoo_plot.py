"""``causaldyna-plot``: fractional success and success rate of rl-zoo3 runs, two decimals, a PNG without a display.

The log folders here are written as the eval callback writes them (``evaluations.npz`` with ``timesteps``,
``results``, ``ep_lengths``, ``successes`` and ``fractional_success``), so no training runs; the test of the
whole pipeline (train, then plot) is in ``test_zoo.py``.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from sb3_causaldyna.zoo.plot import main

ENV_ID = "PuckMass-v0"
ROOT = Path(__file__).resolve().parents[1]


def write_run(folder: Path, fsr: list[list[float]], successes: list[list[bool]] | None = None) -> None:
    """One run folder with its ``evaluations.npz`` (evaluations every 100 steps, one row of episodes each)."""
    folder.mkdir(parents=True)
    extra = {} if successes is None else {"successes": successes}
    np.savez(
        folder / "evaluations",
        timesteps=[100 * (i + 1) for i in range(len(fsr))],
        results=np.zeros((len(fsr), len(fsr[0]))),
        ep_lengths=np.full((len(fsr), len(fsr[0])), 40),
        fractional_success=fsr,
        **extra,
    )


@pytest.fixture
def log_folder(tmp_path: Path) -> Path:
    logs = tmp_path / "logs"
    # causaldyna: two runs whose last evaluations have mean FSR 0.255 and 0.265 (rl-zoo3 prints "0 +/- 0")
    write_run(logs / "causaldyna" / f"{ENV_ID}_1", [[0.1, 0.2], [0.25, 0.26]], [[False, False], [False, True]])
    write_run(logs / "causaldyna" / f"{ENV_ID}_2", [[0.1, 0.1], [0.26, 0.27]], [[False, False], [True, True]])
    write_run(logs / "sac" / f"{ENV_ID}_1", [[0.0, 0.1], [0.04, 0.08]], [[False, False], [False, False]])
    write_run(logs / "sac" / "PushingMass-v0_1", [[0.9, 0.9]])  # another env: not read
    (logs / "mbpo" / f"{ENV_ID}_1").mkdir(parents=True)  # a run without evaluations (--eval-freq -1): skipped
    return logs


def test_plot_prints_two_decimals_and_writes_a_png(log_folder: Path, capsys: pytest.CaptureFixture) -> None:
    out = log_folder.parent / "plots" / "curves.png"
    assert main(["-e", ENV_ID, "-f", str(log_folder), "-o", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        f"{ENV_ID}: 3 runs in {log_folder} (mean ± sample SD over each algorithm's runs)",
        "  causaldyna: 2 runs, last evaluation at 200 steps: mean fractional success 0.26 ± 0.01, success rate 0.75 ± 0.35",
        "  sac: 1 run, last evaluation at 200 steps: mean fractional success 0.06, success rate 0.00",
        f"Saved plot: {out}",
    ]
    image = matplotlib.image.imread(out)
    assert image.shape[1] > 2 * image.shape[0]  # two panels side by side


def test_plot_default_output_and_algorithm_choice(log_folder: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["-e", ENV_ID, "-f", str(log_folder), "-a", "sac"]) == 0
    out = capsys.readouterr().out
    assert "causaldyna" not in out and out.strip().endswith(f"Saved plot: {log_folder}/{ENV_ID}_success.png")
    assert (log_folder / f"{ENV_ID}_success.png").is_file()


def test_plot_without_success_flags_draws_fractional_success_only(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_run(tmp_path / "logs" / "mbpo" / f"{ENV_ID}_1", [[0.5, 0.5]])
    assert main(["-e", ENV_ID, "-f", str(tmp_path / "logs"), "-o", str(tmp_path / "a.png")]) == 0
    assert "mbpo: 1 run, last evaluation at 100 steps: mean fractional success 0.50\n" in capsys.readouterr().out
    image = matplotlib.image.imread(tmp_path / "a.png")
    assert image.shape[1] < 2 * image.shape[0]  # one panel


@pytest.mark.parametrize("case", ["empty", "experiment", "missing"])
def test_plot_errors_are_one_line_exit_2(case: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = tmp_path / "logs"
    if case != "missing":
        folder.mkdir()
    if case == "experiment":
        (folder / "experiment.json").write_text("{}")
    assert main(["-e", ENV_ID, "-f", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("causaldyna-plot: error: ")
    expected = {
        "empty": "no evaluations.npz with fractional_success or successes",
        "experiment": f"causaldyna-experiment report --out {folder}",
        "missing": "no such folder",
    }[case]
    assert expected in err
    assert not list(tmp_path.rglob("*.png"))


def test_plot_module_runs_headless(log_folder: Path) -> None:
    """``python -m sb3_causaldyna.zoo.plot`` without a display or MPLBACKEND, and ``python -m sb3_causaldyna.zoo plot``."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    for i, module in enumerate((["sb3_causaldyna.zoo.plot"], ["sb3_causaldyna.zoo", "plot"])):
        out = log_folder.parent / f"headless_{i}.png"
        result = subprocess.run(
            [sys.executable, "-W", "error::RuntimeWarning", "-m", *module, "-e", ENV_ID, "-f", str(log_folder), "-o", str(out)],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
        assert result.returncode == 0, result.stderr[-2000:]
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_console_scripts_point_at_callables() -> None:
    """Every ``[project.scripts]`` entry of pyproject.toml names a function that exists (causaldyna-plot included)."""
    tomllib = pytest.importorskip("tomllib", reason="Python >= 3.11")
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["causaldyna-plot"] == "sb3_causaldyna.zoo.plot:plot_main"
    for name, target in scripts.items():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function)), name
