"""Who may write an experiment folder, and how a run is asked to stop.

- :class:`FolderLock` -- an exclusive ``flock`` on a file (``<out>/.lock`` for the whole experiment,
  ``<cell>/.lock`` for one cell), released by the kernel when its process dies, so a killed run never
  leaves a stale lock behind (the file is removed on a normal release). The holder's pid, host, start time and command are written into the file
  for the message another run gets. ``flock`` works across machines on NFS (Linux emulates it with
  POSIX locks there); a shared file system without lock support gives an ``OSError`` at the start.
- Stop requests: the first SIGINT or SIGTERM asks the running cells to checkpoint at the end of the
  current env step (after its transition is stored and its ``train()`` has run) and stop; a second
  signal aborts at once (the cells keep their previous checkpoint). The runner also writes a stop file into the
  experiment folder (:data:`STOP_FILE`): cells that run in other processes or on other machines (Ray)
  poll it, at most once a second.
- Local worker processes (:func:`ignore_sigint_and_die_with_parent`) checkpoint once however many signals
  arrive (their runner aborts them with SIGKILL, never with a second signal), and exit when their runner
  dies: at once when idle, after the current cell's checkpoint otherwise (:func:`worker_task`).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

try:
    import fcntl
except ImportError:  # not on a POSIX system: no locking (a warning says so)
    fcntl = None  # type: ignore[assignment]

#: The experiment folder's stop file: present while its runner asks every cell to stop.
STOP_FILE = ".stop-requested"
#: Seconds between two looks at the stop file.
STOP_FILE_POLL_S = 1.0
#: Seconds between two looks of a local worker process at its runner.
PARENT_POLL_S = 1.0

SIGNAL_NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


class RunnerError(Exception):
    """A refusal meant for the user (another run holds the folder, the folder is not ours, ...): printed in one line."""


class FolderBusy(RunnerError):
    """Another process holds the lock of an experiment folder or cell."""


class FolderLock:
    """An exclusive, non-blocking lock on ``path`` (created if missing), held until :meth:`release`.

    :param path: the lock file.
    :param what: what the lock protects, for the message (e.g. ``"experiment folder /x"``).
    :param command: the command of the holder, written into the file.
    """

    def __init__(self, path: str | os.PathLike, what: str, command: str = ""):
        self.path = Path(path)
        self.what = what
        self.command = command
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        """Take the lock.

        :raises FolderBusy: if another process holds it (the message names the holder).
        """
        if fcntl is None:
            import warnings

            warnings.warn(f"no file locking on this platform: nothing stops a second run from writing {self.what}", stacklevel=2)
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise FolderBusy(
                    f"{self.what} is in use by another run ({holder}); wait for it to end or stop it, then rerun"
                ) from None
            except OSError:
                os.close(fd)
                raise
            # the holder before us may have removed the file between our open and our flock: lock the file that is there now
            try:
                if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        info = {
            "pid": os.getpid(),
            "host": platform.node(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "command": self.command,
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file and release the lock (a run killed before this leaves the file, unlocked: harmless)."""
        if self._fd is not None:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()  # while still holding it: a waiting run then retries on a new file
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    """The holder's description from a lock file: ``pid 123 on host, since ..., running `cmd```."""
    try:
        info = json.loads(os.pread(fd, 65536, 0).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "holder unknown"
    text = f"pid {info.get('pid')} on {info.get('host')}, since {info.get('since')}"
    return text + (f", running `{info['command']}`" if info.get("command") else "")


class _StopState:
    """Process-wide stop request: the first signal (or stop file) seen, and how many signals came."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self.signals = 0
        self._next_poll = 0.0
        self.on_first: Callable[[str], None] | None = None
        self.installed = False
        #: whether a signal after the first aborts (``KeyboardInterrupt``); not in a local worker process.
        self.repeat_aborts = True
        #: a local worker process's parent (its runner), and whether it runs a cell now.
        self.parent_pid: int | None = None
        self.busy = False


_STATE = _StopState()


def stop_requested(stop_file: str | os.PathLike | None = None) -> str | None:
    """Why this process should stop (``"SIGINT"``, ``"SIGTERM"``, ``"stop file"``), or ``None``.

    :param stop_file: a stop file to look at as well (at most every :data:`STOP_FILE_POLL_S` seconds).
    """
    if _STATE.reason is None and stop_file is not None:
        now = time.monotonic()
        if now >= _STATE._next_poll:
            _STATE._next_poll = now + STOP_FILE_POLL_S
            if Path(stop_file).exists():
                _STATE.reason = "stop file"
    return _STATE.reason


def stop_signal() -> int | None:
    """The signal number of the stop request, if a signal made it (for the exit status 128 + n)."""
    return next((num for num, name in SIGNAL_NAMES.items() if name == _STATE.reason), None)


def reset_stop_request() -> None:
    """Forget an earlier stop request (a Ray worker process runs cells of several runs one after the other)."""
    _STATE.reason = None
    _STATE.signals = 0
    _STATE._next_poll = 0.0


def request_stop_file(directory: str | os.PathLike, reason: str) -> None:
    """Write the stop file of an experiment folder (cells in other processes and machines see it)."""
    with contextlib.suppress(OSError):  # the folder may be gone or read-only: the signal still stops this process
        Path(directory, STOP_FILE).write_text(json.dumps({"reason": reason, "pid": os.getpid(), "host": platform.node()}) + "\n")


def clear_stop_file(directory: str | os.PathLike) -> None:
    """Remove the stop file of an experiment folder, if any."""
    with contextlib.suppress(FileNotFoundError):
        Path(directory, STOP_FILE).unlink()


def _handle(signum: int, frame: FrameType | None) -> None:
    _STATE.signals += 1
    name = SIGNAL_NAMES.get(signum, str(signum))
    if _STATE.signals == 1:  # the stop file may have come first: a signal still stops at a step's end
        _STATE.reason = _STATE.reason or name
        if _STATE.on_first is not None:
            _STATE.on_first(name)
        return
    if not _STATE.repeat_aborts:
        # A worker: the first signal's checkpoint is under way, and a second (SIGTERM from its dying runner
        # and from a user, say) must not abort it; its runner aborts a worker with SIGKILL.
        return
    raise KeyboardInterrupt(f"{name} received again: stopping at once")


@contextlib.contextmanager
def handle_stop_signals(on_first: Callable[[str], None] | None = None) -> Iterator[bool]:
    """Within the block, SIGINT and SIGTERM request a stop (first) or abort (second, as ``KeyboardInterrupt``).

    Nested use keeps the outer handlers (and their ``on_first``). Outside the main thread, where Python
    cannot handle signals, it changes nothing.

    :param on_first: called with the signal's name on the first signal (e.g. to print and to write the stop file).
    :return: (as the context value) whether this call installed the handlers.
    """
    previous = None
    if signal.getsignal(signal.SIGTERM) is not _handle:
        # (Not around the yield: a ValueError of the block must reach the caller, not this handler.)
        with contextlib.suppress(ValueError):  # not the main thread
            previous = {num: signal.signal(num, _handle) for num in SIGNAL_NAMES}
    if previous is None:
        yield False
        return
    _STATE.on_first = on_first
    _STATE.installed = True
    try:
        yield True
    finally:
        for num, handler in previous.items():
            signal.signal(num, handler)
        _STATE.on_first = None
        _STATE.installed = False


def reinstall_stop_signals() -> None:
    """Put the handlers of :func:`handle_stop_signals` back in place after a library replaced them
    (``ray.init()`` installs its own SIGTERM handler, which would end the runner without a checkpoint)."""
    if _STATE.installed:
        with contextlib.suppress(ValueError):  # not the main thread
            for num in SIGNAL_NAMES:
                signal.signal(num, _handle)


def ignore_sigint_and_die_with_parent() -> None:
    """For worker processes: Ctrl-C reaches the whole process group, but a cell handles it itself
    (:func:`handle_stop_signals`) and an idle worker must not die with a traceback; and when the
    runner process dies (even by SIGKILL), the kernel sends the worker SIGTERM, so its cell checkpoints and stops.

    A signal after the first does not abort the worker's cell (its checkpoint is written once), and a
    thread watches the parent: when it is gone, an idle worker exits at once and a busy one asks its
    cell to stop (where no SIGTERM came, off Linux), then exits after it (:func:`worker_task`), so no
    orphaned worker keeps its memory (and the runner's resource tracker) alive.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _STATE.repeat_aborts = False
    _STATE.parent_pid = os.getppid()
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    threading.Thread(target=_watch_parent, name="watch-runner", daemon=True).start()


def _parent_died() -> bool:
    """Whether this worker's runner is gone (the worker was re-parented)."""
    return _STATE.parent_pid is not None and os.getppid() != _STATE.parent_pid


def _exit_orphan() -> None:
    """End an orphaned worker: nobody waits for its results, and its task queue never ends."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0)


def _watch_parent() -> None:
    while True:
        time.sleep(PARENT_POLL_S)
        if _parent_died():
            if not _STATE.busy:
                _exit_orphan()
            _STATE.reason = _STATE.reason or "runner died"  # the cell checkpoints at its step's end


@contextlib.contextmanager
def worker_task() -> Iterator[None]:
    """Around a task of a local worker process: when the runner died meanwhile, exit after it."""
    _STATE.busy = True
    try:
        yield
    finally:
        _STATE.busy = False
        if _parent_died():
            _exit_orphan()
