"""GPU benchmark of one eager training step of the default model: what a training loop sees.

The step and its timing are :mod:`polarbev.benchmark.training`'s: ``zero_grad``, the forward under
autocast, FIERY's loss, the backward, gradient clipping at 5 and an AdamW step, on a random batch
already on the GPU (B = 8 by default, 224 x 480, six cameras, T = 2; ``--preset`` and ``--device``
choose another model and device, e.g. ``--preset tiny --device cpu``). After ``--warmup`` steps
(autotuning, cuDNN's algorithm search), ``--steps`` steps run back to back between two
synchronisations; a row holds the time per step of that one window.

``--data-loader`` also times the step fed by the data loader (``--workers`` processes) over a
synthetic nuScenes-format dataset written once to the cache (``--cache-dir``; cameras of
``--camera-size``, e.g. 1600x900 as nuScenes'), large enough that the timed steps run within one
epoch; each row then adds the loader's rate and the share of the GPU-only rate it loses (``data_bound_fraction``).

The script imports ``polarbev.benchmark.training``, so it runs only on checkouts that have that module.

    python bench/bench_train_step.py --json step.json [--batch 8] [--precision bf16 fp32] [--data-loader]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import torch

import polarbev
from polarbev.atomic import atomic_write_text
from polarbev.benchmark.training import (
    PRECISIONS,
    TrainingStep,
    device_name,
    gpu_only_rate,
    synthetic_dataset,
    training_rates,
)
from polarbev.data.nuscenes_dataset import split_scene_names
from polarbev.data.synthetic import scene_names
from polarbev.demo import VERSION, cache_root
from polarbev.runtime import available_cpus, default_loader_workers

SCENES = 10
"""Scenes of the synthetic dataset (the most it can have)."""
TRAIN_SCENES = len(split_scene_names(VERSION, "train") & set(scene_names(SCENES)))
"""Those of them in the "train" split (the devkit's mini splits decide)."""


def camera_size(text: str) -> tuple[int, int]:
    """``"1600x900"`` -> (1600, 900)."""
    width, _, height = text.partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1600x900, got {text!r}")
    return int(width), int(height)


def gpu_only_row(config: polarbev.PolarBEVConfig, args: argparse.Namespace, precision: str) -> dict[str, Any]:
    """One precision's row: the step on a random batch already on the GPU."""
    step = TrainingStep(config, precision, args.device)
    rate = gpu_only_rate(step, config, args.batch, args.steps, args.warmup)
    return {"precision": precision, "step_ms": rate["step_ms"], "samples_per_s": rate["samples_per_s"]}


def loader_row(
    config: polarbev.PolarBEVConfig, args: argparse.Namespace, precision: str, dataroot: Path
) -> dict[str, Any]:
    """One precision's row: the GPU-only step, the step fed by the loader and the share it loses."""
    rates = training_rates(
        config, dataroot, VERSION, "train", args.batch, precision, args.workers, args.steps, args.warmup, args.device
    )
    gpu_only = rates["gpu_only"]
    return {
        "precision": precision,
        "step_ms": gpu_only["step_ms"],
        "samples_per_s": gpu_only["samples_per_s"],
        "data_loader": rates["data_loader"],
        "data_bound_fraction": rates["data_bound_fraction"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where the results go (written atomically)")
    parser.add_argument("--batch", type=int, default=8, help="samples per step")
    parser.add_argument("--precision", nargs="+", choices=PRECISIONS, default=list(PRECISIONS))
    parser.add_argument("--steps", type=int, default=45, help="timed steps per precision")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    parser.add_argument("--data-loader", action="store_true", help="also time the step fed by the data loader")
    parser.add_argument(
        "--workers",
        type=int,
        default=default_loader_workers(),
        help="loader processes (default: %(default)s, from the usable CPUs)",
    )
    parser.add_argument("--cache-dir", help="cache root of the synthetic dataset (default: $POLARBEV_CACHE)")
    parser.add_argument(
        "--camera-size",
        type=camera_size,
        help="WIDTHxHEIGHT of the synthetic dataset's cameras, e.g. 1600x900 as nuScenes' "
        "(default: the smallest the input takes without upscaling)",
    )
    parser.add_argument("--preset", default="default", help="the model (default: %(default)s)")
    parser.add_argument("--device", default="cuda", help="cuda, cuda:1, cpu, ... (default: %(default)s)")
    args = parser.parse_args()
    config = polarbev.preset(args.preset)
    results = {
        "device": device_name(torch.device(args.device)),
        "torch": torch.__version__,
        "polarbev": str(Path(polarbev.__file__).resolve().parents[1]),
        "batch": args.batch,
        "rows": [],
    }
    dataroot = None
    if args.data_loader:
        samples_per_scene = math.ceil(args.batch * (args.warmup + args.steps) / TRAIN_SCENES)
        root = cache_root(args.cache_dir)
        dataroot = synthetic_dataset(config, root, SCENES, samples_per_scene, available_cpus(), args.camera_size)
        results.update(workers=args.workers, dataroot=str(dataroot))
    for precision in args.precision:
        row = (
            gpu_only_row(config, args, precision) if dataroot is None else loader_row(config, args, precision, dataroot)
        )
        results["rows"].append(row)
        print(json.dumps(row), flush=True)
    atomic_write_text(args.json, json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
