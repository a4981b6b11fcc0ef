"""One trainer at a time per run folder: an exclusive ``fcntl.flock`` on ``RUN_DIR/train.lock``.

Two trainers writing one folder interleave their checkpoints, logs and records (one run's weights
beside the other's ``train_config.json``, every ``metrics.csv`` row twice), so the training
commands take this lock before they write anything and hold it until they exit. ``flock`` is
released by the kernel when the process ends in any way, ``kill -9`` included, so a crashed run
never leaves a stale lock behind (the file stays; only the lock on it counts). The holder writes
its PID and host into the file, which is how a refused trainer names it; the holder empties the
file again before it lets go.

Under ``torchrun`` only rank 0 locks (one job, one lock) and tells every rank whether it got it,
so a refused job stops on all ranks together (:func:`hold_run_lock`). A child that forks from the
holder (a DataLoader worker) shares the lock until it exits too.
"""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path
from typing import Iterator

__all__ = ["LOCK_FILE", "RunLockedError", "RunLock", "hold_run_lock"]

LOCK_FILE = "train.lock"
_HELD: set[str] = set()  # run folders this process holds through hold_run_lock (on every rank)


class RunLockedError(ValueError):
    """The run folder is locked by another trainer (or cannot be locked at all)."""


class RunLock:
    """The exclusive lock of one run folder; :meth:`acquire` never waits."""

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> "RunLock":
        """Take the lock (creating the folder and the lock file) or raise :class:`RunLockedError`."""
        import fcntl  # POSIX only; imported here so that importing the module never fails

        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise RunLockedError(f"--out {self.run_dir}: is a file, not a folder")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise RunLockedError(f"{self.path}: another trainer ({holder}) is using run folder {self.run_dir}; "
                                 "wait for it to end or choose another --out") from None
        except OSError as e:  # e.g. a file system without locks
            os.close(fd)
            raise RunLockedError(f"{self.path}: cannot lock the run folder ({e.strerror or e})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Empty the file (no stale PID for the next reader) and let go; a no-op when not held."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        os.close(fd)  # closing the last descriptor of the open file releases the flock

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    """"PID 123 on host" from the lock file's content, as far as the holder has written it."""
    try:
        text = os.pread(fd, 256, 0).decode("utf-8", "replace").split()
    except OSError:
        text = []
    if not text or not text[0].isdigit():
        return "PID unknown: it has not written its PID yet"
    return f"PID {text[0]}" + (f" on {text[1]}" if len(text) > 1 and text[1] != socket.gethostname() else "")


@contextlib.contextmanager
def hold_run_lock(run_dir: str | os.PathLike, is_main: bool = True) -> Iterator[RunLock | None]:
    """Hold ``run_dir``'s lock for the ``with`` block: rank 0 locks, every rank raises if it could not.

    Yields the lock on rank 0, None on the other ranks. Call it on every rank (it broadcasts).
    Re-entrant: inside a block that holds the same folder it yields None and changes nothing (so a
    command may lock early and the shared training path lock again).
    """
    from occtens.distributed import broadcast_object

    key = os.path.abspath(run_dir)
    if key in _HELD:
        yield None
        return
    lock, error = None, None
    if is_main:
        try:
            lock = RunLock(run_dir).acquire()
        except (RunLockedError, OSError) as e:
            error = e
    error = broadcast_object(error)
    if error is not None:
        raise error
    _HELD.add(key)
    try:
        yield lock
    finally:
        _HELD.discard(key)
        if lock is not None:
            lock.release()
