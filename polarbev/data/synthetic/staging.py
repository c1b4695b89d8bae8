"""A dataset is written into a staging folder inside its root and moved into place only when complete.

``root/.polarbev-partial-<pid>`` holds everything a writer produced so far. An interrupted or
failed write removes it, leaving ``root`` as it was (or absent, if the writer created it); a
finished one moves its files into ``root``, the devkit tables last, so that no reader finds tables
beside files of another run. A staging folder of a writer that was killed outright (its process
id no longer runs) is removed by the next writer of that root.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

STAGING_PREFIX = ".polarbev-partial-"


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def stale_staging_folders(root: Path) -> list[Path]:
    """Staging folders under ``root`` whose writer no longer runs (this process's own pid counts as
    stale: a folder of that name predates this writer)."""
    stale = []
    for folder in sorted(root.glob(f"{STAGING_PREFIX}*")):
        pid = folder.name.removeprefix(STAGING_PREFIX)
        if not pid.isdigit() or int(pid) == os.getpid() or not _process_exists(int(pid)):
            stale.append(folder)
    return stale


def new_staging_folder(root: Path) -> Path:
    """Create ``root`` (and its parents) if missing, remove stale staging folders, and create this
    process's empty staging folder ``root/.polarbev-partial-<pid>``."""
    root.mkdir(parents=True, exist_ok=True)
    for folder in stale_staging_folders(root):
        shutil.rmtree(folder, ignore_errors=True)
    staging = root / f"{STAGING_PREFIX}{os.getpid()}"
    staging.mkdir()
    return staging


def discard(staging: Path, root: Path, remove_root: bool) -> None:
    """Remove ``staging``; also ``root`` when ``remove_root`` (the writer created it) and it is empty."""
    shutil.rmtree(staging, ignore_errors=True)
    if remove_root:
        with contextlib.suppress(OSError):  # not empty: another process put files there meanwhile
            root.rmdir()


def publish(staging: Path, root: Path, last: str) -> None:
    """Move every file under ``staging`` to the same relative path under ``root`` (replacing what is
    there), the folder ``last`` (the tables) after all others and only once the files of the same
    names under ``root/last`` are gone; then remove ``staging``."""
    files = sorted(path for path in staging.rglob("*") if path.is_file())
    final = [path for path in files if path.relative_to(staging).parts[0] == last]
    others = [path for path in files if path.relative_to(staging).parts[0] != last]
    for path in final:
        (root / path.relative_to(staging)).unlink(missing_ok=True)
    for path in others + final:
        target = root / path.relative_to(staging)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
    shutil.rmtree(staging)
