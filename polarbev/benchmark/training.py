"""The trainer's own step, timed: eager and compiled, GPU-only and fed by the data loader.

Every figure times :meth:`polarbev.training.Trainer.optimiser_step` of a :class:`~polarbev.training.Trainer`
built as ``polarbev train`` builds it (its loader, fused AdamW on CUDA, the one-cycle schedule, the
gradient scaler under fp16, the losses kept on the device and read every :data:`LOG_EVERY` steps),
over a synthetic nuScenes-format dataset, in two modes:

1. GPU-only: one batch of the loader, already on the device, fed again and again;
2. loader-fed: the trainer's own loader (its sampler, workers and page-locked memory), each batch
   moved to the device inside the step; a step's time includes its wait for the batch.

``data_bound_fraction`` = 1 - (loader rate) / (GPU-only rate) is the share of the GPU-only rate the
loader loses: near 0 (or below, within the noise) the step is compute-bound; near 1 it waits for
data. Each measurement also gives the first step's time (with ``compile``, the compilation) and the
peak GPU memory per sample. :func:`synthetic_dataset` writes the dataset, whose cameras are by
default the smallest render the input takes without upscaling (:func:`camera_size_for`);
``camera_size`` chooses others, e.g. nuScenes' 1600 x 900.

    python -m polarbev.benchmark.training --json training.json [--camera-size 1600x900] [--case fast_224x480]
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from polarbev.atomic import atomic_write_text
from polarbev.benchmark.timing import synchronize
from polarbev.config import ImageConfig, PolarBEVConfig, preset
from polarbev.data.synthetic.writer import VERSION
from polarbev.options import NON_NEGATIVE_INT, OUTPUT_PATH, POSITIVE_INT, Number
from polarbev.runtime import available_cpus, default_loader_workers
from polarbev.training.config import TrainConfig
from polarbev.training.distributed import init_distributed
from polarbev.training.evaluation import move_batch
from polarbev.training.loop import Trainer, training_batches

TRAINING_CASES = ("fast_224x480", "large_448x960")
"""Presets whose training step ``polarbev bench`` times (the default model at both input sizes, T = 2)."""
ITERATIONS = 2
LOG_EVERY = 10
"""Steps between the host reads of the losses in the timed steps: :class:`TrainConfig`'s default, as in a run."""
SCHEDULE_STEPS = 30_000
"""The one-cycle schedule's length: the paper's recipe (the learning rate of a step does not change its time)."""
SCENES = 10
SAMPLES_PER_SCENE = 12
"""The synthetic dataset: 10 scenes (8 in the train split) of 12 keyframes, 12 batches of 8 per epoch
(the trainer's loader workers persist over the epochs)."""

Batch = dict[str, Any]


def camera_size_for(image: ImageConfig) -> tuple[int, int]:
    """(width, height) pixels of the smallest camera render that ``image``'s resize/crop takes without upscaling.

    That is the config's resized image, ``image.width`` x ``image.resized_height`` (the aspect of
    ``image.original_width`` x ``original_height``, 16:9 for nuScenes): the dataset then resizes by
    1 and crops the top ``image.crop_top`` rows, the crop a full-size image gets. The default
    224 x 480 input gives 480 x 270 (1600 x 900 scaled by 0.3); the tiny preset's 64 x 128 gives
    128 x 72, the same 8-row crop as the demo's 256 x 144 render at scale 0.5.
    """
    return image.width, image.resized_height


def synthetic_dataset(
    config: PolarBEVConfig,
    root: str | Path,
    scenes: int,
    samples_per_scene: int,
    workers: int,
    camera_size: tuple[int, int] | None = None,
) -> Path:
    """The dataroot of a synthetic :data:`polarbev.demo.VERSION` dataset for ``config``'s input size,
    written by ``workers`` processes under ``root/synthetic-demo/`` unless a complete copy is there
    (:func:`polarbev.demo.ensure_dataset`); its "train" and "val" splits hold the scenes the
    devkit's mini splits name (``scenes`` >= 2 gives both). Cameras are ``camera_size`` (width,
    height) pixels, by default the smallest the input takes without upscaling
    (:func:`camera_size_for`); nuScenes' own are 1600x900."""
    from polarbev.demo import DatasetSpec, ensure_dataset

    camera_size = camera_size or camera_size_for(config.image)
    spec = DatasetSpec(scenes=scenes, samples_per_scene=samples_per_scene, camera_size=camera_size)
    return ensure_dataset(Path(root), spec, workers, progress=False)


def benchmark_config(
    name: str,
    dataroot: str | Path,
    output_dir: str | Path,
    batch: int,
    precision: str,
    compile: bool,
    workers: int,
    device: str,
) -> TrainConfig:
    """The :class:`TrainConfig` of a benchmarked step: preset ``name`` at T = :data:`ITERATIONS` on the
    synthetic dataset ``dataroot``, ``batch`` samples per step (no accumulation), the paper's schedule
    length; ``output_dir`` receives nothing but the trainer's empty metrics log."""
    return TrainConfig(
        dataroot=str(dataroot),
        output_dir=str(output_dir),
        version=VERSION,
        preset=name,
        overrides={"model": {"num_iterations": ITERATIONS}},
        steps=SCHEDULE_STEPS,
        batch_size=batch,
        global_batch=None,
        precision=precision,
        num_workers=workers,
        log_every=LOG_EVERY,
        compile=compile,
        device=device,
        progress=False,
    )


def timed_steps(trainer: Trainer, batches: Iterator[Batch], steps: int, warmup: int) -> dict[str, float | int]:
    """Time ``steps`` optimiser steps of ``trainer`` on ``batches`` after ``warmup`` untimed ones.

    The timed steps run back to back between two synchronisations, the losses read every
    :data:`LOG_EVERY` steps as a run reads them, so the time covers their device work, the reads and
    whatever fetching the next batch costs. Returns ``step_ms``, ``samples_per_s``, ``steps``,
    ``batch``, and on CUDA ``peak_memory_mib`` (the most allocated during the timed steps: weights,
    gradients, optimiser state and activations) and ``peak_memory_per_sample_mib`` (that over ``batch``).

    Raises:
        ValueError: ``steps`` < 1 or ``warmup`` < 0.
    """
    if steps < 1 or warmup < 0:
        raise ValueError(f"steps must be >= 1 and warmup >= 0, got {steps} and {warmup}")
    device, batch = trainer.device, trainer.cfg.batch_size
    for _ in range(warmup):
        trainer.optimiser_step(batches)
    trainer.pending.read()
    synchronize(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    for step in range(1, steps + 1):
        trainer.optimiser_step(batches)
        if step % LOG_EVERY == 0 or step == steps:
            trainer.pending.read()
    synchronize(device)
    seconds = time.perf_counter() - start
    rate: dict[str, float | int] = {
        "step_ms": seconds / steps * 1e3,
        "samples_per_s": batch * steps / seconds,
        "steps": steps,
        "batch": batch,
    }
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**20
        rate |= {"peak_memory_mib": peak, "peak_memory_per_sample_mib": peak / batch}
    return rate


def first_step_seconds(trainer: Trainer, batches: Iterator[Batch]) -> float:
    """Seconds of ``trainer``'s first optimiser step on ``batches``, synchronised: with compilation
    on, the compiling of its forward, loss and backward; else the kernels' first launches."""
    synchronize(trainer.device)
    start = time.perf_counter()
    trainer.optimiser_step(batches)
    trainer.pending.read()
    synchronize(trainer.device)
    return time.perf_counter() - start


def step_rates(cfg: TrainConfig, steps: int, warmup: int) -> dict[str, Any]:
    """The trainer of ``cfg`` timed: its first step, then GPU-only and loader-fed (:func:`timed_steps`
    each, with its own ``warmup``).

    Returns ``first_step_s``, ``gpu_only``, ``data_loader``, ``data_bound_fraction`` and ``compiled``
    (whether the step ran through ``torch.compile``).

    Raises:
        ValueError: the training split has fewer samples than one batch (from the trainer).
    """
    trainer = Trainer(cfg, init_distributed(cfg.device))
    batches = training_batches(trainer.loader, trainer.sampler, trainer.position)
    try:
        first = first_step_seconds(trainer, batches)
        resident = move_batch(next(batches), trainer.device)
        gpu_only = timed_steps(trainer, itertools.repeat(resident), steps, warmup)
        del resident
        fed = timed_steps(trainer, batches, steps, warmup)
    finally:
        batches.close()
    return {
        "first_step_s": first,
        "gpu_only": gpu_only,
        "data_loader": fed,
        "data_bound_fraction": 1.0 - fed["samples_per_s"] / gpu_only["samples_per_s"],
        "compiled": trainer.step.compiled,
    }


def device_name(device: torch.device) -> str:
    """The GPU's name for a CUDA device, else the device type (``cpu``)."""
    return torch.cuda.get_device_name(device) if device.type == "cuda" else device.type


def training_rows(
    device: torch.device,
    cache_dir: str | Path,
    names: tuple[str, ...] = TRAINING_CASES,
    batch: int = 8,
    precision: str = "bf16",
    modes: tuple[bool, ...] = (False, True),
    steps: int = 30,
    warmup: int = 5,
    camera_size: tuple[int, int] | None = None,
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """One row per preset of ``names`` and compile mode of ``modes`` (False: eager, True: compiled).

    Each row is :func:`step_rates` of the trainer on a synthetic dataset under ``cache_dir`` rendered
    for the preset's input (``camera_size``: the cameras' (width, height), default
    :func:`camera_size_for`), read by ``workers`` loader processes (default: the trainer's), with the
    case, mode, image size, batch, precision, workers, camera size and device named.
    """
    workers = default_loader_workers() if workers is None else workers
    rows = []
    for name in names:
        config = preset(name)
        cameras = camera_size or camera_size_for(config.image)
        dataroot = synthetic_dataset(config, cache_dir, SCENES, SAMPLES_PER_SCENE, available_cpus(), cameras)
        for compile in modes:
            with tempfile.TemporaryDirectory(prefix="polarbev-train-bench-") as output:
                cfg = benchmark_config(name, dataroot, output, batch, precision, compile, workers, str(device))
                rates = step_rates(cfg, steps, warmup)
            rows.append(
                {
                    "case": f"{name} T={ITERATIONS} B={batch}",
                    "image": f"{config.image.height}x{config.image.width}",
                    "mode": "compiled" if rates["compiled"] else "eager",
                    **rates,
                    "batch": batch,
                    "precision": precision,
                    "workers": workers,
                    "camera_size": f"{cameras[0]}x{cameras[1]}",
                    "device": device_name(device),
                }
            )
            print(format_training_row(rows[-1]), flush=True)
    return rows


def format_training_row(row: dict[str, Any]) -> str:
    """One line of progress output for a training row."""
    gpu, fed = row["gpu_only"], row["data_loader"]
    memory = gpu.get("peak_memory_per_sample_mib")
    memory_text = "" if memory is None else f", {memory:.0f} MiB/sample"
    return (
        f"train {row['case']:<26} {row['mode']:<8} GPU-only {gpu['samples_per_s']:7.1f} /s "
        f"({gpu['step_ms']:.1f} ms), loader {fed['samples_per_s']:7.1f} /s, first step {row['first_step_s']:.1f} s"
        f"{memory_text}"
    )


CAMERA_PIXELS = Number(int, low=16)
"""Camera image widths and heights the synthetic writer renders."""


def camera_size_argument(text: str) -> tuple[int, int]:
    """``1600x900`` -> (1600, 900), each side at least 16 pixels."""
    width, separator, height = text.partition("x")
    try:
        if not separator:
            raise ValueError
        return CAMERA_PIXELS.parse(width), CAMERA_PIXELS.parse(height)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT, each {CAMERA_PIXELS.expected} (pixels), e.g. 1600x900, got {text!r}"
        ) from None


def main(argv: list[str] | None = None) -> int:
    """The training rows on the default device, written as JSON."""
    from polarbev.demo import cache_root, pick_device

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, type=OUTPUT_PATH, help="write the rows here (atomically)")
    parser.add_argument("--camera-size", type=camera_size_argument, default=None, help="e.g. 1600x900")
    parser.add_argument(
        "--case", action="append", choices=TRAINING_CASES, help="a preset to time (repeatable; default: both)"
    )
    parser.add_argument("--steps", type=POSITIVE_INT, default=30, help="timed steps per mode (default: %(default)s)")
    parser.add_argument("--eager-only", action="store_true", help="skip the compiled step")
    parser.add_argument(
        "--workers", type=NON_NEGATIVE_INT, default=None, help="loader processes (default: the trainer's)"
    )
    parser.add_argument("--cache-dir", type=OUTPUT_PATH, default=None, help="where the synthetic dataset goes")
    args = parser.parse_args(argv)
    rows = training_rows(
        pick_device("auto"),
        cache_root(args.cache_dir),
        names=tuple(args.case or TRAINING_CASES),
        modes=(False,) if args.eager_only else (False, True),
        steps=args.steps,
        camera_size=args.camera_size,
        workers=args.workers,
    )
    atomic_write_text(Path(args.json), json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
