"""An exclusive lock on a training output folder, so two runs never write into one.

``fsjax train`` holds ``OUT/.lock`` (an ``flock``) for the whole run. The kernel drops an
flock when its holder exits for any reason, ``kill -9`` included, so a crashed run never
leaves a stale lock behind; the pid written into the file only serves the error message.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path
from typing import Iterator

from fsjax.errors import FsjaxError

LOCK_NAME = ".lock"


class RunLock:
    """A held lock on ``folder``; :meth:`release` (or process exit) gives it up."""

    def __init__(self, folder: Path, handle):
        self.folder = folder
        self._handle = handle

    @property
    def held(self) -> bool:
        return self._handle is not None

    def release(self) -> None:
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None


def acquire(folder: str | Path) -> RunLock:
    """Lock ``folder`` (which must exist) for this process, without waiting.

    Raises:
      FsjaxError: naming the folder and the pid of the process that holds it, or saying
        why the lock file cannot be opened.
    """
    folder = Path(folder)
    path = folder / LOCK_NAME
    try:
        # "a+": never truncates a lock file another process holds; read and write it.
        handle = open(path, "a+")
    except OSError as error:
        raise FsjaxError(f"{folder}: cannot create the run lock {LOCK_NAME} "
                         f"({error.strerror or error})") from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _read_pid(handle)
        handle.close()
        who = f"pid {holder}" if holder else "another process"
        raise FsjaxError(f"{folder}: output folder is in use by another fsjax train ({who}); "
                         f"wait for it to end or choose another --out") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return RunLock(folder, handle)


@contextlib.contextmanager
def hold(folder: str | Path) -> Iterator[RunLock]:
    """``with hold(out): ...`` - :func:`acquire` for the block, released after it."""
    lock = acquire(folder)
    try:
        yield lock
    finally:
        lock.release()


def _read_pid(handle) -> int | None:
    handle.seek(0)
    text = handle.read().strip()
    return int(text) if text.isdigit() else None
