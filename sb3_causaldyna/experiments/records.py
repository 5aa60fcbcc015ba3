"""What every cell records about where and how it ran, and the file helpers the records use.

Files are written atomically (a temporary file in the same folder, then ``os.replace``): a run
killed mid-write leaves the previous version, never a truncated file.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_causaldyna.common.atomic import atomic_path
from sb3_causaldyna.evaluation.callbacks import write_csv_atomic as write_csv  # noqa: F401  (one implementation)
from sb3_causaldyna.experiments.control import RunnerError


def software_versions() -> dict[str, str]:
    """Versions of python, torch, stable-baselines3, gymnasium, numpy and this package."""
    import gymnasium
    import numpy
    import stable_baselines3
    import torch

    import sb3_causaldyna

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": numpy.__version__,
        "sb3_causaldyna": sb3_causaldyna.__version__,
    }


def cpu_capability() -> str:
    """torch's CPU kernel level (``torch.backends.cpu.get_cpu_capability()``: ``"AVX2"``, ``"AVX512"``, ...)."""
    import torch as th  # imported here: nothing else in this module uses torch

    return str(th.backends.cpu.get_cpu_capability())


def machine_description() -> dict[str, Any]:
    """CPU model (``lscpu``'s "Model name", else ``/proc/cpuinfo``), torch's CPU kernel level, core count, OS and
    host name."""
    model = None
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, env={**os.environ, "LC_ALL": "C"}).stdout
        model = next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")), None)
    except (OSError, subprocess.SubprocessError):
        pass
    if model is None and Path("/proc/cpuinfo").is_file():
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        model = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), None)
    return {
        "cpu_model": model or platform.processor() or "unknown",
        # torch's kernel level (AVX2, AVX512, ...): one CPU model name (e.g. "AMD EPYC") covers machines whose
        # kernels, and so whose exact float results, differ
        "cpu_capability": cpu_capability(),
        "cpu_count": available_cores(),
        "platform": platform.platform(),
        "hostname": platform.node(),
    }


def source_commit() -> str | None:
    """The git commit of the package's source tree (``-dirty`` when tracked files differ from it), so that
    a measurement names the code it measured; ``None`` outside a git checkout (an installed package)."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = ["git", "status", "--porcelain", "--untracked-files=no"]
        dirty = subprocess.run(status, cwd=root, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def command_line(argv: list[str] | None = None) -> str:
    """The command as a shell line: ``causaldyna-experiment <argv>`` (``sys.argv[1:]`` by default)."""
    import shlex

    return shlex.join(["causaldyna-experiment", *(sys.argv[1:] if argv is None else argv)])


def to_jsonable(value: Any) -> Any:
    """``value`` with only JSON types: mappings and sequences recursively, numpy scalars unwrapped, NaN as None, others as repr."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return to_jsonable(value.item())
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def write_json(path: str | os.PathLike, data: Mapping[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically and flushed to disk (non-JSON values become their ``repr``, NaN becomes null)."""
    # (atomic_path flushes the file to disk before the rename; a failed write leaves no .tmp behind.)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(to_jsonable(data), f, indent=2, sort_keys=False)
        f.write("\n")


def read_json(path: str | os.PathLike) -> dict[str, Any] | None:
    """The JSON object in ``path``, or ``None`` if the file does not exist."""
    path = Path(path)
    if not path.is_file():
        return None
    with open(path) as f:
        return json.load(f)


#: What to do about a cell record that cannot be read, per file name.
_CELL_RECORD_FIX = {
    "result.json": "delete it and rerun: the cell resumes from its latest checkpoint (the sessions it listed are lost)",
    "config.json": "delete it and rerun: the cell's settings are recorded again from this run (unchecked against its earlier ones)",
}


class UnreadableRecord(RunnerError):
    """A cell's record (``result.json``, ``config.json``) is not a JSON object; the message names the file and the fix."""


def read_cell_record(path: str | os.PathLike) -> dict[str, Any] | None:
    """:func:`read_json` of a cell's record; ``None`` if the file does not exist.

    :raises UnreadableRecord: when the file is not a JSON object (cut short, edited, damaged), naming it and the fix.
    """
    path = Path(path)
    try:
        data = read_json(path)
    except (ValueError, OSError) as exc:  # (json's errors and UnicodeDecodeError are ValueErrors)
        problem = f"{type(exc).__name__}: {exc}"
    else:
        if data is None or isinstance(data, dict):
            return data
        problem = f"it holds a {type(data).__name__}, not a JSON object"
    fix = _CELL_RECORD_FIX.get(path.name, "delete it and rerun")
    raise UnreadableRecord(f"{path} is unreadable ({problem}): restore it from a copy (an export, a backup), or {fix}")


def read_experiment_record(folder: str | os.PathLike, flag: str) -> dict[str, Any] | None:
    """The ``experiment.json`` of an experiment folder; ``None`` when the folder or the file does not exist.

    :param folder: the folder.
    :param flag: the command-line option that named it (``--out``, ``--to``), for the messages.
    :raises RunnerError: when ``folder`` is a file or its ``experiment.json`` is unreadable.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise RunnerError(f"{flag} {folder} is a file, not a folder")
    try:
        return read_json(folder / "experiment.json")
    except ValueError as exc:
        raise RunnerError(f"{flag} {folder}: experiment.json is unreadable ({exc})") from None
