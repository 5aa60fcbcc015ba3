"""Ctrl-C while one of the package's command-line tools starts: one line and exit status 130, not a traceback.

A tool imports torch, Stable-Baselines3 (and rl-zoo3) before its ``main`` runs, which takes seconds; a SIGINT
then raised ``KeyboardInterrupt`` inside some import, printed as a traceback (or, inside torch's C++ import code,
aborted the process). ``import sb3_causaldyna`` calls
:func:`quiet_interrupt_while_starting` first, which does something only in a process started as one of the
tools (a console script, or ``python -m`` of its module) and only while Python's default SIGINT handler is in
place; each tool's ``main`` calls :func:`started` first, which puts the default handler back. Imported as a
library, the package changes no signal handler.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import threading
from types import FrameType

#: The console scripts (``pyproject.toml``) and the modules ``python -m`` runs them as.
COMMANDS = ("causaldyna-experiment", "causaldyna-train", "causaldyna-enjoy", "causaldyna-record-video")
MODULES = ("sb3_causaldyna.experiments", "sb3_causaldyna.experiments.runner", "sb3_causaldyna.zoo")

#: The exit status of a process stopped by SIGINT, as the shell reports it (128 + 2).
EXIT_SIGINT = 128 + signal.SIGINT


def command_name() -> str | None:
    """The tool this process was started as (``causaldyna-train``, ``python -m sb3_causaldyna.zoo``), or ``None``.

    Read from the process's own command line (``sys.orig_argv``: a worker started by ``multiprocessing`` inherits
    its parent's ``sys.argv``, not its command line).
    """
    argv = list(getattr(sys, "orig_argv", []))
    script = os.path.basename(argv[1]) if len(argv) > 1 else ""
    if script in COMMANDS:
        return script
    if "-m" in argv[:-1]:
        module = argv[argv.index("-m") + 1]
        if module in MODULES:
            return f"python -m {module}"
    return None


#: How :func:`_interrupted` ends the process (a test replaces it).
_exit = os._exit


def _interrupted(signum: int, frame: FrameType | None) -> None:
    print(f"{command_name() or 'sb3_causaldyna'}: interrupted while starting; nothing was written", file=sys.stderr, flush=True)
    # Not SystemExit: the handler runs wherever the main thread is, and an import may be inside C++ then (torch's
    # pybind11 registrations), where a Python exception cannot unwind: std::terminate aborted the process with a
    # C++ trace instead of this line. Nothing has been written yet, so there is nothing to clean up.
    _exit(EXIT_SIGINT)


def quiet_interrupt_while_starting() -> None:
    """In a process started as one of the tools: until :func:`started`, SIGINT prints one line and exits 130."""
    if threading.current_thread() is not threading.main_thread() or multiprocessing.parent_process() is not None:
        return  # (a thread, or a worker process: its parent handles Ctrl-C)
    if command_name() is None:
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        with contextlib.suppress(ValueError, OSError):
            signal.signal(signal.SIGINT, _interrupted)


def started() -> None:
    """A tool's ``main`` has begun: SIGINT raises ``KeyboardInterrupt`` again (which the tool handles)."""
    if signal.getsignal(signal.SIGINT) is _interrupted:
        signal.signal(signal.SIGINT, signal.default_int_handler)


__all__ = ["EXIT_SIGINT", "command_name", "quiet_interrupt_while_starting", "started"]
