"""Atomic file writes: a temporary file beside the target, then ``os.replace``.

An interrupt (Ctrl-C), a full disk or any other error while writing leaves the previous file at the
target as it was, never a truncated one, and the partial temporary file is removed; a kill that gives
no chance to clean up (SIGKILL, power loss) leaves at most a hidden ``.<name>.<pid>.tmp`` beside it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file, or a folder's entries, to disk (so that a rename after it never exposes a file the disk lost)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot fsync a folder; the file data was flushed already
        if Path(path).is_file():
            raise
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, durable: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; it replaces ``path`` when the block ends without error.

    On any exception, ``KeyboardInterrupt`` included, the temporary file is removed and ``path`` is
    left as it was. The temporary name keeps a suffix (``.tmp``), so SB3's savers, which append
    ``.zip`` / ``.pkl`` to a path without one, write to it as given.

    :param path: the file to write (its folder is created when missing).
    :param durable: flush the file to disk before the rename (a power loss then exposes the old or the
        new file, never an empty one).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The pid keeps two processes that save the same file from writing into one temporary file.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        if durable:
            fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


def sb3_zip_path(path: str | os.PathLike) -> Path:
    """The file SB3's ``save(path)`` writes: ``path``, with ``.zip`` appended when it has no suffix."""
    path = Path(path)
    return path if path.suffix else path.with_name(f"{path.name}.zip")


def write_zip_atomically(save: Callable[[Any], None], path: Any) -> None:
    """Run ``save(target)``, an SB3 saver, so that it writes ``path`` atomically (:func:`atomic_path`).

    :param save: writes the file it is given (``lambda p: model.save(p)``).
    :param path: where SB3's saver would write (``.zip`` appended when it has no suffix); a file object
        is the caller's and is written to directly, as is a folder, which SB3 saves beside (with a warning).
    """
    target = sb3_zip_path(path) if isinstance(path, (str, os.PathLike)) else None
    if target is None or target.is_dir():
        save(path)
        return
    with atomic_path(target) as tmp:
        save(tmp)


def save_atomically(model: Any, path: Any) -> None:
    """``model.save(path)`` for any SB3 algorithm, written atomically (:func:`write_zip_atomically`).

    :param model: the algorithm (CausalDyna and MBPO save atomically themselves).
    :param path: as SB3's ``save``.
    """
    if getattr(model, "saves_atomically", False):
        model.save(path)
    else:
        write_zip_atomically(model.save, path)


__all__ = ["atomic_path", "fsync_path", "save_atomically", "sb3_zip_path", "write_zip_atomically"]
