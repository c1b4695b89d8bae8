"""What a benchmark ran on: the device, the driver, the library versions, the commit, the date."""

from __future__ import annotations

import datetime
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import torch

import polarbev


def _command_output(command: list[str], cwd: Path | None = None) -> str | None:
    """The stripped standard output of ``command``, or None when it is missing or fails."""
    if shutil.which(command[0]) is None:
        return None
    try:
        result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=20, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None


def command_line() -> str:
    """How this process was started, as a user would retype it: ``python -m MODULE ARGS`` for a module
    run with ``-m`` (``polarbev ARGS`` for the package's own ``__main__``), else ``polarbev ARGS``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    module = spec.name.removesuffix(".__main__") if spec is not None else "polarbev"
    program = "polarbev" if module == "polarbev" else f"python -m {module}"
    return " ".join([program, *sys.argv[1:]])


def environment(device: torch.device) -> dict[str, object]:
    """The facts a benchmark result needs beside it (JSON-ready)."""
    try:
        import triton

        triton_version = triton.__version__
    except ImportError:
        triton_version = None
    source = Path(polarbev.__file__).resolve().parent
    facts: dict[str, object] = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "command": command_line(),
        "polarbev": polarbev.__version__,
        "commit": _command_output(["git", "rev-parse", "--short", "HEAD"], cwd=source),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "triton": triton_version,
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_threads": torch.get_num_threads(),
        "device": str(device),
    }
    if device.type == "cuda":
        facts["gpu"] = torch.cuda.get_device_name(device)
        facts["driver"] = _command_output(
            ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader", f"--id={device.index or 0}"]
        )
    return facts
