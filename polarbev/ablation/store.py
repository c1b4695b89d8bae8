"""The run folders of an ablation, ``OUTPUT/runs/<run>/``: the settings each run trains under and its result.

A folder holds what :func:`polarbev.training.train` writes (``last.pt``, ``metrics.jsonl``, the curve
plot), ``settings.json`` (written when training starts and whenever it returns: the run's settings and
the minutes it has trained, which a resumed run's time bound subtracts; a process killed outright
leaves its last segment uncounted) and, once the run is trained, scored and timed, ``result.json``
(its numbers and settings). Both are written atomically.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from polarbev.ablation.plan import Run
from polarbev.atomic import atomic_write_text
from polarbev.config import PolarBEVConfig
from polarbev.training.config import Precision
from polarbev.training.run_folder import CHECKPOINT_NAME

SETTINGS_NAME = "settings.json"
RESULT_NAME = "result.json"
SETTINGS_KEYS = ("settings", "trained_minutes")
RESULT_KEYS = ("run", "folder", "settings", "training", "validation", "params", "timing")


@dataclass(frozen=True)
class AblationSettings:
    """What every row's numbers depend on besides its model configuration; the same for all rows.

    Attributes:
        dataroot: the nuScenes-format dataset folder (absolute).
        version: its version folder, e.g. ``v1.0-trainval``.
        steps: optimiser steps of each run (the one-cycle schedule spans them).
        minutes: the wall-time bound of each run's training, None = none.
        batch_size / global_batch: samples per forward pass and per optimiser step (None: no accumulation).
        precision: the training autocast precision (fp32 / bf16 / fp16).
        seed: the seed of the weights and the data order.
        max_val_samples: validate on the first N val samples (None: all).
    """

    dataroot: str
    version: str
    steps: int
    minutes: float | None
    batch_size: int
    global_batch: int | None
    precision: Precision
    seed: int
    max_val_samples: int | None

    def budget(self) -> str:
        """The training budget of each run in words, e.g. ``"2000 steps or 60 minutes, whichever ends first"``."""
        steps = f"{self.steps} step{'' if self.steps == 1 else 's'}"
        return steps if self.minutes is None else f"{steps} or {self.minutes:g} minutes, whichever ends first"

    def for_run(self, config: PolarBEVConfig) -> dict[str, Any]:
        """The settings of a run of ``config`` as its JSON files store them (lists for tuples)."""
        return json.loads(json.dumps({"config": config.to_dict(), **asdict(self)}))


def read_json(path: Path, keys: tuple[str, ...]) -> dict[str, Any] | None:
    """The JSON object in ``path``, which must have ``keys``; None when there is no such file.

    Raises:
        ValueError: the file is not such an object (damaged, or not written by ``polarbev ablate``);
            the message names the file and what it lacks.
    """
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON ({error}); delete it to run that row again") from None
    missing = [key for key in keys if key not in data] if isinstance(data, dict) else list(keys)
    if missing:
        raise ValueError(
            f"{path} is not a run record of polarbev ablate: it lacks {', '.join(missing)} "
            f"(expected a JSON object with {', '.join(keys)}); delete it to run that row again"
        )
    return data


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as indented JSON atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2) + "\n")


@dataclass(frozen=True)
class RunFolder:
    """The folder of one run and the files the ablation keeps in it."""

    path: Path

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT_NAME

    def result(self) -> dict[str, Any] | None:
        """The finished run's ``result.json``, None while it is not finished."""
        return read_json(self.path / RESULT_NAME, RESULT_KEYS)

    def stored_settings(self) -> dict[str, Any] | None:
        """The settings the folder's run finished or started under, None for a new folder."""
        stored = self.result() or read_json(self.path / SETTINGS_NAME, SETTINGS_KEYS)
        return stored["settings"] if stored else None

    def trained_minutes(self, settings: dict[str, Any]) -> float:
        """Minutes of training under ``settings`` before the last interruption (0 for a new run)."""
        started = read_json(self.path / SETTINGS_NAME, SETTINGS_KEYS)
        return started["trained_minutes"] if started and started["settings"] == settings else 0.0

    def start(self, settings: dict[str, Any], trained_minutes: float) -> None:
        """Record that the run trains under ``settings``, ``trained_minutes`` of it done."""
        write_json(self.path / SETTINGS_NAME, {"settings": settings, "trained_minutes": trained_minutes})

    def finish(self, result: dict[str, Any]) -> Path:
        """Write ``result.json``: the run is complete."""
        return write_json(self.path / RESULT_NAME, result)


def find_folders(runs_dir: Path, runs: list[Run]) -> list[RunFolder]:
    """Each run's folder: the folder under ``runs_dir`` whose stored configuration equals the run's
    (an earlier invocation may have named it after another of its rows), else ``runs_dir/<run.name>``."""
    stored: dict[str, Path] = {}
    for path in sorted(runs_dir.glob("*/")):
        settings = RunFolder(path).stored_settings()
        if settings is not None:
            stored.setdefault(_config_key(settings["config"]), path)
    return [RunFolder(stored.get(_config_key(run.config.to_dict()), runs_dir / run.name)) for run in runs]


def _config_key(config: dict[str, Any]) -> str:
    """A configuration dict as canonical JSON (tuples and lists alike), to compare stored and new ones."""
    return json.dumps(config, sort_keys=True)


def differences(stored: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """The settings in which ``stored`` differs from ``wanted``, e.g. ``["steps 2 (now 3)", "config.model"]``."""
    changed = []
    for name, value in wanted.items():
        if name == "config":
            old = stored.get("config", {})
            changed += [f"config.{section}" for section, values in value.items() if old.get(section) != values]
        elif stored.get(name) != value:
            changed.append(f"{name} {stored.get(name)!r} (now {value!r})")
    return changed
