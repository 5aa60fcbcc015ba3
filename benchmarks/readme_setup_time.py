"""Wall time of the README's first set-up command (install, then train CausalDyna on PuckMass-v0), in a fresh clone.

Usage (the current table, ``results/benchmarks/readme_setup_time.md``)::

    python benchmarks/readme_setup_time.py --core 1 --out results/benchmarks/readme_setup_time

Clones this checkout's ``HEAD`` into a temporary folder, reads the first ``bash`` block of the README's
"Set-up" section there and runs it in two parts in that clone, pinned to ``--core``: everything before its
last ``&&`` (the virtual environment and the install), then, in the environment it made, the last command
(the training run). Records each part's wall time, the last lines the training printed, whether they hold the
fractional-success lines the README promises, the machine and its load. The clone is removed afterwards.
What pip downloads depends on its cache and on the machine's package sources: the record says which pip
ran, and the install time is that machine's, not a fresh one's everywhere.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_training import run_record, write_record  # noqa: E402  (benchmarks/ is on sys.path: scripts run from it)

from sb3_causaldyna.experiments.records import machine_description

ROOT = Path(__file__).resolve().parent.parent
#: What the README says the training run ends with.
PROMISED = ("Final mean fractional success", "Saved model:")


def setup_command(readme: str) -> str:
    """The first ``bash`` block of the README's "Set-up" section (one command line)."""
    section = readme.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)\n```", section, re.S)
    if block is None:
        raise ValueError("the README's Set-up section has no bash block")
    return block.group(1).strip()


def split_command(command: str) -> tuple[str, str]:
    """``(install, train)``: the command before its last `` && `` and the last command."""
    install, sep, train = command.rpartition(" && ")
    if not sep:
        raise ValueError(f"expected 'install && train', got {command!r}")
    return install, train


def timed(command: str, cwd: Path, core: int | None) -> tuple[float, int, str]:
    """``(wall seconds, exit status, output)`` of ``bash -c command`` in ``cwd`` (pinned to ``core``)."""
    argv = ["bash", "-c", command]
    if core is not None:
        argv = ["taskset", "-c", str(core), *argv]
    start = time.perf_counter()
    proc = subprocess.run(argv, cwd=cwd, capture_output=True, text=True)
    return time.perf_counter() - start, proc.returncode, proc.stdout + proc.stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--core", type=int, default=None, help="pin both parts to this core")
    ap.add_argument("--out", default="results/benchmarks/readme_setup_time")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="readme-setup-") as tmp:
        clone = Path(tmp) / "clone"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=clone, capture_output=True, text=True).stdout.strip()
        command = setup_command((clone / "README.md").read_text())
        install, train = split_command(command)
        install_s, install_rc, install_out = timed(install, clone, args.core)
        train_s, train_rc, train_out = (
            timed(f". .venv/bin/activate && {train}", clone, args.core) if install_rc == 0 else (0.0, -1, "")
        )
        pip = subprocess.run([str(clone / ".venv/bin/pip"), "--version"], capture_output=True, text=True).stdout.strip()
        shutil.rmtree(clone / ".venv", ignore_errors=True)
    tail = [line for line in train_out.splitlines() if line.strip()][-4:]
    machine = machine_description()
    result = {
        **run_record("readme_setup_time.py"),
        "clone_of": head,
        "machine": f"{machine.get('cpu_model')}, {machine.get('cpu_count')} cores; core {args.core}",
        "readme_command": command,
        "install": {"wall_s": round(install_s, 1), "rc": install_rc, "pip": pip, "tail": install_out.splitlines()[-3:]},
        "train": {"wall_s": round(train_s, 1), "rc": train_rc, "last_lines": tail},
        "total_wall_s": round(install_s + train_s, 1),
        "promised_lines_printed": all(any(p in line for line in tail) for p in PROMISED),
    }
    lines = [
        "# The README's first set-up command, timed in a fresh clone",
        "",
        f"- command of this benchmark: `{result['command']}`",
        f"- date: {result['date']}; clone of commit {head}; machine: {result['machine']}; load average at the end: {result['loadavg']}",
        f"- the README's command: `{command}`",
        f"- pip: {pip}",
        "",
        "| part | wall time | exit status |",
        "|---|---:|---:|",
        f"| install (`{install}`) | {install_s / 60:.1f} min | {install_rc} |",
        f"| train (`{train}`) | {train_s / 60:.1f} min | {train_rc} |",
        f"| whole command | **{(install_s + train_s) / 60:.1f} min** | |",
        "",
        "The training run's last lines:",
        "",
        "```",
        *tail,
        "```",
        "",
        f"The README's promised lines ({', '.join(PROMISED)}) printed: {result['promised_lines_printed']}.",
    ]
    write_record(args.out, result, "\n".join(lines) + "\n")
    sys.exit(0 if install_rc == 0 and train_rc == 0 else 1)


if __name__ == "__main__":
    main()
