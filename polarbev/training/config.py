"""Configuration of a training run (the recipe of SPEC section 8 as defaults)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from polarbev.config import PRESETS, VisibilityMode, apply_overrides, preset
from polarbev.errors import OptionError
from polarbev.fields import check_fields, unknown_name
from polarbev.options import NON_NEGATIVE_FLOAT, NON_NEGATIVE_INT, POSITIVE_FLOAT, POSITIVE_INT, SEED, check_device_name
from polarbev.runtime import default_loader_workers

Precision = Literal["fp32", "bf16", "fp16"]

RESUME_FIXED_FIELDS = (
    "train_split",
    "preset",
    "overrides",
    "visibility",
    "steps",
    "batch_size",
    "global_batch",
    "max_lr",
    "weight_decay",
    "grad_clip",
    "precision",
    "seed",
)
"""TrainConfig fields a resumed run must share with its checkpoint: they fix the model, the
schedule, the data order or the maths of a step, so a different value would not continue the run.
The others (paths, workers, device, compilation, intervals, time bound, progress) may change on resume."""


@dataclass
class TrainConfig:
    """Everything a ``polarbev train`` run needs.

    Attributes:
        dataroot: a nuScenes-format dataset folder (real or synthetic).
        version: the dataset version folder, e.g. ``v1.0-trainval`` or ``v1.0-mini``.
        train_split / val_split: split names of ``nuscenes.utils.splits``.
        output_dir: where checkpoints, the metrics log and the curve plot go.
        preset: a :data:`polarbev.config.PRESETS` name; ``overrides`` patches its sections,
            e.g. ``{"model": {"num_iterations": 3}}``.
        steps: optimiser steps (the one-cycle schedule spans them).
        batch_size: samples per process and forward pass.
        global_batch: samples per optimiser step over all processes (gradient accumulation
            makes up the difference); None = ``batch_size * world_size``.
        precision: autocast dtype; fp16 uses a gradient scaler.
        num_workers: DataLoader worker processes; by default sized from this process's CPU cores
            (:func:`polarbev.runtime.default_loader_workers`).
        max_minutes: stop (and save) after this wall time, None = no bound.
        resume: a checkpoint to continue from exactly (model, optimiser, schedule, scaler,
            step, data position, random state).
        overwrite: replace the run already in ``output_dir`` (its checkpoint, metrics log and curves)
            instead of refusing to start (:func:`polarbev.training.run_folder.check_run_folder`).
        compile: run the step's forward and loss through ``torch.compile``
            (:class:`polarbev.training.step.TrainingStep`); None: on CUDA devices, not on the CPU.
            A resume may change it.
    """

    dataroot: str
    output_dir: str
    version: str = "v1.0-trainval"
    train_split: str = "train"
    val_split: str = "val"
    preset: str = "default"
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    visibility: VisibilityMode = "mask"
    steps: int = 30_000
    batch_size: int = 2
    global_batch: int | None = 16
    max_lr: float = 4e-3
    weight_decay: float = 1e-7
    grad_clip: float = 5.0
    precision: Precision = "fp32"
    num_workers: int = field(default_factory=default_loader_workers)
    log_every: int = 10
    val_every: int = 1000
    checkpoint_every: int = 1000
    max_minutes: float | None = None
    max_val_samples: int | None = None
    seed: int = 0
    resume: str | None = None
    overwrite: bool = False
    device: str = "auto"
    compile: bool | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        """Check every field: its type, its range (:data:`RANGES`), the preset and its overrides, the device.

        Raises:
            OptionError: a field of the wrong type or out of its range; the message names ``TrainConfig.FIELD``.
        """
        check_fields(self)
        for name, number in RANGES.items():
            value = getattr(self, name)
            if value is not None:
                number.check(f"TrainConfig.{name}", value)
        for name in ("dataroot", "output_dir", "version", "train_split", "val_split"):
            if not getattr(self, name):
                raise OptionError(f"TrainConfig.{name}: expected a non-empty string, got ''")
        if self.global_batch is not None and self.global_batch % self.batch_size:
            raise OptionError(
                f"TrainConfig.global_batch: expected a multiple of batch_size {self.batch_size}, "
                f"got {self.global_batch}"
            )
        try:
            check_device_name(self.device)
        except ValueError as error:
            raise OptionError(f"TrainConfig.device: {error}") from None
        if self.preset not in PRESETS:
            raise OptionError(f"TrainConfig.preset: {unknown_name('preset', self.preset, PRESETS)}")
        apply_overrides(preset(self.preset), self.overrides)

    def accumulation_steps(self, world_size: int) -> int:
        """Forward/backward passes per optimiser step so that one step sees ``global_batch`` samples."""
        per_pass = self.batch_size * world_size
        if self.global_batch is None:
            return 1
        if self.global_batch % per_pass:
            raise ValueError(
                f"global_batch {self.global_batch} is not a multiple of batch_size x processes = {per_pass}"
            )
        return self.global_batch // per_pass

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


RANGES = {
    "steps": POSITIVE_INT,
    "batch_size": POSITIVE_INT,
    "global_batch": POSITIVE_INT,
    "max_lr": POSITIVE_FLOAT,
    "weight_decay": NON_NEGATIVE_FLOAT,
    "grad_clip": POSITIVE_FLOAT,
    "num_workers": NON_NEGATIVE_INT,
    "log_every": POSITIVE_INT,
    "val_every": POSITIVE_INT,
    "checkpoint_every": POSITIVE_INT,
    "max_minutes": NON_NEGATIVE_FLOAT,
    "max_val_samples": POSITIVE_INT,
    "seed": SEED,
}
"""The range of each numeric TrainConfig field (None, where a field may be None, means no value and is not checked).
``max_minutes`` 0 stops a run at its first step (what a resumed ablation row has left of a spent time bound)."""
