"""Advisory file locks between processes (POSIX ``flock``): one writer of a folder at a time.

The lock is tied to the open file, so the operating system releases it when the holder exits,
also after ``kill -9``: a stale lock file never blocks anyone. A process forked while holding a
lock (a worker) closes its inherited copy at once: otherwise a worker outliving its parent would
keep the lock, and every process waiting for it, until the worker ends.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from polarbev.errors import PolarBEVError


class LockedError(PolarBEVError, RuntimeError):
    """Another process holds the lock and the caller chose not to wait."""


_held: set[int] = set()
"""Descriptors of the lock files this process has open."""


def _close_inherited_locks() -> None:
    """In a forked child: close the lock files inherited from the parent (the parent keeps its locks)."""
    for descriptor in _held:
        os.close(descriptor)
    _held.clear()


os.register_at_fork(after_in_child=_close_inherited_locks)


@contextmanager
def file_lock(path: str | Path, *, wait: bool = True, waiting_message: str | None = None) -> Iterator[Path]:
    """Hold an exclusive lock on ``path`` (created if missing) for the ``with`` block.

    Args:
        path: the lock file; its folder is created.
        wait: block until the lock is free; False raises :class:`LockedError` at once instead.
        waiting_message: printed once when the lock is busy and ``wait`` is True.

    Raises:
        LockedError: ``wait`` is False and another process holds the lock (the message names
            the lock file and the holder's process id as it wrote it).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    _held.add(descriptor)
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(descriptor, 32, 0).decode(errors="replace").strip() or "unknown"
            if not wait:
                raise LockedError(f"{path} is held by another process (pid {holder})") from None
            if waiting_message:
                print(waiting_message.format(pid=holder), flush=True)
            fcntl.flock(descriptor, fcntl.LOCK_EX)
        os.ftruncate(descriptor, 0)
        os.pwrite(descriptor, str(os.getpid()).encode(), 0)
        yield path
    finally:
        if descriptor in _held:  # not when a forked child unwinds its parent's frames: it closed it already
            _held.discard(descriptor)
            os.close(descriptor)
