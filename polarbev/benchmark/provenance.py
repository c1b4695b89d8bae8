"""What a benchmark result ran: the code (a commit, and a content hash of the sources that holds
even where git cannot say), the device, the driver, the library versions, the command, the date.
See ``docs/benchmarks.md``."""

from __future__ import annotations

import datetime
import platform
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import torch

import polarbev
from polarbev import runtime
from polarbev.sources import package_folders, source_hash


def _command_output(command: list[str], cwd: Path | None = None) -> str | None:
    """The stripped standard output of ``command``, or None when it is missing or fails."""
    if shutil.which(command[0]) is None:
        return None
    try:
        result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=20, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None


def git_commit(directory: Path, sources: list[Path]) -> str | None:
    """The short commit checked out at ``directory``, with ``-dirty`` when tracked files under
    ``sources`` (folders) differ from it; None when git cannot say (no git, not a checkout)."""
    commit = _command_output(["git", "rev-parse", "--short=12", "HEAD"], cwd=directory)
    if commit is None:
        return None
    status = _command_output(
        ["git", "status", "--porcelain", "--untracked-files=no", "--", *map(str, sources)], cwd=directory
    )
    return f"{commit}-dirty" if status else commit


def code_commit(given: str | None = None) -> str | None:
    """The commit a result is recorded under: ``given`` (``polarbev bench --commit``), else
    ``$POLARBEV_COMMIT`` (:func:`polarbev.runtime.commit_override`), else what git says of the
    package's checkout (``-dirty`` when the package's or the kernels' tracked files differ from it)."""
    folders = package_folders()
    return given or runtime.commit_override() or git_commit(folders[0], folders)


def command_line() -> str:
    """How this process was started, as a user would retype it: ``python -m MODULE ARGS`` for a module
    run with ``-m`` (``polarbev ARGS`` for the package's own ``__main__``), else ``polarbev ARGS``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    module = spec.name.removesuffix(".__main__") if spec is not None else "polarbev"
    program = "polarbev" if module == "polarbev" else f"python -m {module}"
    return " ".join([program, *sys.argv[1:]])


def _triton_version() -> str | None:
    try:
        import triton
    except ImportError:
        return None
    return triton.__version__


def provenance(device: torch.device, commit: str | None = None) -> dict[str, object]:
    """The record every result row of one run carries (JSON-ready).

    Keys: ``run_id`` (unique per run), ``date_utc``, ``commit`` (:func:`code_commit`; None when
    nothing says), ``source_hash``, ``command``, ``polarbev``, ``torch``, ``cuda``, ``triton``,
    ``python``, ``cpu``, ``cpu_threads``, ``device``, and on CUDA ``gpu`` and ``driver``
    (None elsewhere).
    """
    facts: dict[str, object] = {
        "run_id": uuid.uuid4().hex[:12],
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "commit": code_commit(commit),
        "source_hash": source_hash(),
        "command": command_line(),
        "polarbev": polarbev.__version__,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "triton": _triton_version(),
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_threads": torch.get_num_threads(),
        "device": str(device),
        "gpu": None,
        "driver": None,
    }
    if device.type == "cuda":
        facts["gpu"] = torch.cuda.get_device_name(device)
        facts["driver"] = _command_output(
            ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader", f"--id={device.index or 0}"]
        )
    return facts
