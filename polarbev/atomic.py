"""Atomic file writes: a crash or Ctrl-C mid-write leaves the previous file intact."""

from __future__ import annotations

import glob
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

TEMPORARY_SUFFIX = ".tmp"


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


def _umask() -> int:
    """The process's file-mode creation mask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, writer: Callable[[BinaryIO], object]) -> Path:
    """Write ``path`` through ``writer(binary_file)`` into a temporary file beside it, fsync, rename.

    The file gets the mode a plain ``open(path, "w")`` would give it (0666 less the user's umask),
    not the private 0600 of a temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=_temporary_prefix(path), suffix=TEMPORARY_SUFFIX, dir=path.parent)
    try:
        os.fchmod(handle, 0o666 & ~_umask())
        with os.fdopen(handle, "wb") as file:
            writer(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return atomic_write(path, lambda file: file.write(text.encode("utf-8")))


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
