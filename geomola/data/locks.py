"""An exclusive lock on a folder being written (a conversion's OUT, a training run's folder).

The lock is a file beside the folder (``.NAME.lock``, so swapping or deleting the folder never
drops it) held with ``flock``: the kernel releases it when its holder dies, so a lock left by a
killed process is stale by construction and the next run takes it over. The holder's PID is
written into the file only to name it in the error a second writer gets. Forked children (the
converter's worker pool) close their copy of a held lock at once: an orphaned worker of a killed
run must not keep the lock alive.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from geomola.errors import GeomolaError

_HELD: set[int] = set()  # fds of the locks this process holds


def _close_inherited() -> None:
    """In a forked child: drop the copies of the parent's lock fds (the parent keeps its locks)."""
    for fd in _HELD:
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


os.register_at_fork(after_in_child=_close_inherited)


class LockedError(GeomolaError):
    """Another live process is writing the same folder."""


def lock_path(folder: str | Path) -> Path:
    """The lock file of `folder`: a hidden file beside it."""
    folder = Path(folder).absolute()
    return folder.with_name(f".{folder.name}.lock")


def _holder(path: Path) -> str:
    """The PID written in a lock file, as text ('unknown' when unreadable)."""
    try:
        return path.read_text().strip() or "unknown"
    except OSError:
        return "unknown"


def _acquire(path: Path, folder: Path, what: str) -> int:
    """Open and flock the lock file without waiting; the fd of a lock that still names `path`."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockedError(
                f"{folder}: another {what} is writing it (process {_holder(path)}, lock {path}); wait for it to finish"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:  # else the previous holder unlinked it between our open and flock: retry on the new file
            return fd
        os.close(fd)


@contextmanager
def folder_lock(folder: str | Path, what: str = "process") -> Iterator[Path]:
    """Hold the exclusive lock of `folder` for the block; LockedError at once when a live process holds it.

    `what` names the kind of writer in the error (e.g. "conversion", "training run").
    """
    folder = Path(folder).absolute()
    path = lock_path(folder)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = _acquire(path, folder, what)
    except OSError as exc:
        raise GeomolaError(f"{path}: cannot take the lock of {folder} ({exc.strerror or exc})") from None
    _HELD.add(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield path
    finally:
        if fd in _HELD:  # else this is a forked child, which holds no lock
            try:
                path.unlink()  # while still holding it: a waiter that opened this inode retries on a new file
            except OSError:
                pass
            _HELD.discard(fd)
            os.close(fd)
