"""Atomic file writes: a crash, Ctrl-C or a full disk mid-write leaves the previous file intact.

A write that fails for want of space (``ENOSPC``) or quota (``EDQUOT``), at any point, removes its
temporary file and raises :class:`polarbev.errors.DiskFullError`, one line naming the file, the
space left on its file system and that the previous file is intact.
"""

from __future__ import annotations

import errno
import glob
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from polarbev.errors import DiskFullError

TEMPORARY_SUFFIX = ".tmp"
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
"""The ``errno`` values of a write that failed for want of space or quota."""


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


def _umask() -> int:
    """The process's file-mode creation mask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def disk_full_cause(error: BaseException) -> OSError | None:
    """The ``ENOSPC``/``EDQUOT`` :class:`OSError` behind ``error``: ``error`` itself or one in its chain
    of causes and contexts (``torch.save`` reports a failed write as a ``RuntimeError`` whose context
    is the ``OSError``); None when the failure is not for want of space."""
    seen: set[int] = set()
    current: BaseException | None = error
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in DISK_FULL_ERRNOS:
            return current
        current = current.__cause__ or current.__context__
    return None


def _free_space(folder: Path) -> str:
    """The space left to write in ``folder``, e.g. ``"12.5 MiB free"``."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return "free space unknown"
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if free >= size:
            return f"{free / size:.1f} {unit} free"
    return f"{free} bytes free"


def disk_full_error(path: Path, cause: OSError, outcome: str) -> DiskFullError:
    """The one-line :class:`DiskFullError` of a write of ``path`` that ``cause`` stopped; ``outcome``
    says what became of the file (e.g. ``"the previous last.pt is intact"``)."""
    reason = cause.strerror or os.strerror(cause.errno)
    error = DiskFullError(
        f"disk full: writing {path} failed ({reason}; {_free_space(path.parent)} on its file system); {outcome}"
    )
    error.errno = cause.errno
    return error


def _previous_state(path: Path) -> str:
    return f"the previous {path.name} is intact" if path.exists() else f"no {path.name} was written"


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary file beside ``path`` for the ``with`` block to write by name (exporters that take a
    file name); when the block ends without error it is fsynced and renamed to ``path``.

    The file gets the mode a plain ``open(path, "w")`` would give it (0666 less the user's umask),
    not the private 0600 of a temporary file. On any failure, of the block or of the fsync and
    rename, the temporary file is removed and ``path`` is left as it was.

    Raises:
        DiskFullError: the write (creating, writing, flushing, renaming) failed for want of space
            or quota.
    """
    path = Path(path)
    temporary: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, name = tempfile.mkstemp(prefix=_temporary_prefix(path), suffix=TEMPORARY_SUFFIX, dir=path.parent)
        os.close(handle)
        temporary = Path(name)
        yield temporary
        os.chmod(temporary, 0o666 & ~_umask())
        with open(temporary, "rb+") as file:
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException as error:
        if temporary is not None:
            temporary.unlink(missing_ok=True)
        cause = disk_full_cause(error)
        if cause is not None:
            raise disk_full_error(path, cause, _previous_state(path)) from error
        raise


def atomic_write(path: str | Path, writer: Callable[[BinaryIO], object]) -> Path:
    """Write ``path`` through ``writer(binary_file)`` into a temporary file beside it, fsync, rename
    (:func:`atomic_path`, which see for the errors)."""
    with atomic_path(path) as temporary, open(temporary, "wb") as file:
        writer(file)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return atomic_write(path, lambda file: file.write(text.encode("utf-8")))


def atomic_append_text(path: str | Path, text: str) -> Path:
    """Append UTF-8 ``text`` to ``path`` (created if missing), all of it or nothing: a failed write
    cuts the file back to its length before, so no partial line is left for the next append to join.

    Raises:
        DiskFullError: the append failed for want of space or quota (the file is as it was).
    """
    path = Path(path)
    data = memoryview(text.encode("utf-8"))
    with open(path, "ab", buffering=0) as file:  # unbuffered: nothing is left to flush once a write failed
        length = file.seek(0, os.SEEK_END)
        try:
            while data:
                data = data[file.write(data) :]
        except BaseException as error:
            file.truncate(length)
            cause = disk_full_cause(error)
            if cause is not None:
                raise disk_full_error(path, cause, f"{path.name} is as it was before") from error
            raise
    return path


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """Delete the temporary files that killed :func:`atomic_write` calls for ``path`` left beside it.

    Only safe while no other process writes ``path`` (the caller holds the folder's lock).
    Returns the removed files.
    """
    path = Path(path)
    stale = sorted(path.parent.glob(f"{glob.escape(_temporary_prefix(path))}*{TEMPORARY_SUFFIX}"))
    for temporary in stale:
        temporary.unlink(missing_ok=True)
    return stale
