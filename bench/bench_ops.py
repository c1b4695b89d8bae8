"""GPU benchmark of the fused ops against the pure-torch reference, in one run.

Times (median of CUDA-event timings, ``triton.testing.do_bench``) forward and forward+backward of
``polar_sample`` and ``polar_to_cartesian`` for the reference, the Triton kernels with atomic
backward, and the kernels in deterministic mode; fp32 and bf16; B = 1 and 4; at the model's
default shape (6 cameras, 28 x 60 x 64 features, 400 x 100 polar cells, 224 x 480 input; the
200 x 200 Cartesian grid). Inputs rotate among several sets so that the timings do not run
from L2. The ideal forward time is the bytes of its inputs read once plus its output written
once, at the device-to-device copy bandwidth measured in the same run.

    python bench/bench_ops.py --json bench.json --markdown RESULTS.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import subprocess
import sys
from collections.abc import Callable
from itertools import cycle

import torch
import triton
from triton.testing import do_bench

from polarbev import ops, reference
from polarbev.config import BEVGridConfig
from polarbev.geometry import cartesian_to_polar_indices, polar_cell_centres
from polarbev.ops.testing import polar_sample_case, polar_to_cartesian_case

CAMERAS, CHANNELS, FEATURES, IMAGE, POLAR, CARTESIAN = 6, 64, (28, 60), (224, 480), (400, 100), (200, 200)
ROTATION = 4
"""Input sets cycled through while timing (each batch-4 set is ~56 MB at fp32, L2 is 50 MB)."""


def median_ms(fn: Callable[[], object]) -> float:
    return float(do_bench(fn, warmup=25, rep=150, return_mode="median"))


def copy_bandwidth() -> float:
    """Device-to-device copy bandwidth in bytes/s (bytes read + bytes written), 1 GiB buffers."""
    src = torch.empty(2**28, dtype=torch.float32, device="cuda").uniform_()
    dst = torch.empty_like(src)
    return 2 * src.numel() * 4 / (median_ms(lambda: dst.copy_(src)) * 1e-3)


def sample_inputs(batch: int, dtype: torch.dtype) -> list[dict]:
    """``ROTATION`` sets of polar_sample inputs on the real 400 x 100 polar grid."""
    cells = polar_cell_centres(*POLAR, 50 * math.sqrt(2)).cuda()
    sets = []
    for seed in range(ROTATION):
        case = polar_sample_case(
            batch, CAMERAS, FEATURES, CHANNELS, cells.shape[0], IMAGE, dtype=dtype, hard_cases=False,
            generator=torch.Generator().manual_seed(seed), device="cuda",
        )  # fmt: skip
        sets.append(
            {
                "features": case.features.requires_grad_(),
                "lidar2img": case.lidar2img,
                "cells": cells,
                "heights": (case.heights / 3).requires_grad_(),
                "camera_weights": case.camera_weights.requires_grad_(),
                "grad": torch.randn(batch, cells.shape[0], CHANNELS, device="cuda", dtype=dtype),
            }
        )
    return sets


def forward_bytes(inputs: dict) -> int:
    """Bytes of polar_sample's inputs read once and its output written once."""
    read = sum(inputs[key].numel() * inputs[key].element_size() for key in ("features", "lidar2img", "cells"))
    read += sum(inputs[key].numel() * inputs[key].element_size() for key in ("heights", "camera_weights"))
    return read + inputs["grad"].numel() * inputs["grad"].element_size()


def time_sample(function: Callable, sets: list[dict], backward: bool) -> float:
    rotation = cycle(sets)

    def step() -> None:
        inputs = next(rotation)
        args = (inputs["features"], inputs["lidar2img"], inputs["cells"], inputs["heights"], inputs["camera_weights"])
        if backward:
            out = function(*args, image_size=IMAGE)
            torch.autograd.grad(out, (args[0], args[3], args[4]), inputs["grad"])
        else:
            with torch.no_grad():
                function(*args, image_size=IMAGE)

    return median_ms(step)


def time_resample(function: Callable, sets: list[tuple], backward: bool) -> float:
    rotation = cycle(sets)

    def step() -> None:
        polar, indices, grad = next(rotation)
        if backward:
            torch.autograd.grad(function(polar, indices), (polar,), grad)
        else:
            with torch.no_grad():
                function(polar, indices)

    return median_ms(step)


def resample_inputs(batch: int, dtype: torch.dtype) -> list[tuple]:
    indices = cartesian_to_polar_indices(BEVGridConfig(), *POLAR, 50 * math.sqrt(2)).cuda()
    sets = []
    for seed in range(ROTATION):
        polar, _ = polar_to_cartesian_case(
            batch, CHANNELS, POLAR, CARTESIAN, dtype=dtype, generator=torch.Generator().manual_seed(seed)
        )
        grad = torch.randn(batch, CHANNELS, *CARTESIAN, device="cuda", dtype=dtype)
        sets.append((polar.cuda().requires_grad_(), indices, grad))
    return sets


def run_variants(timer: Callable, function: Callable, sets: list, backward: bool) -> dict[str, float]:
    """Times of the reference, the kernels (atomic backward) and, with a backward, deterministic mode."""
    times = {"reference_ms": timer(function["reference"], sets, backward)}
    ops.set_deterministic(False)
    times["triton_ms"] = timer(function["triton"], sets, backward)
    if backward:
        ops.set_deterministic(True)
        times["triton_deterministic_ms"] = timer(function["triton"], sets, backward)
        ops.set_deterministic(False)
    return times


def environment() -> dict[str, str]:
    driver = subprocess.run(
        ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"], capture_output=True, text=True
    ).stdout.strip()
    return {
        "gpu": torch.cuda.get_device_name(),
        "driver": driver,
        "cuda": str(torch.version.cuda),
        "torch": torch.__version__,
        "triton": triton.__version__,
        "python": platform.python_version(),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": " ".join([sys.executable.rsplit("/", 1)[-1], *sys.argv]),
    }


def markdown(results: dict) -> str:
    env = results["environment"]
    lines = [
        f"GPU: {env['gpu']} (driver {env['driver']}, CUDA {env['cuda']}); torch {env['torch']}, "
        f"triton {env['triton']}, Python {env['python']}; {env['date']}.",
        f"Copy bandwidth (read + write, 1 GiB device-to-device): {results['copy_bandwidth_gbs']:.0f} GB/s.",
        "",
        "| op | dtype | B | pass | reference ms | triton ms | speed-up | deterministic ms | ideal ms | x ideal |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in results["rows"]:
        det, ideal, triton_ms = row.get("triton_deterministic_ms"), row.get("ideal_ms"), row["triton_ms"]
        cells = [row["op"], row["dtype"], str(row["batch"]), row["pass"], f"{row['reference_ms']:.3f}"]
        cells += [f"{triton_ms:.3f}", f"{row['reference_ms'] / triton_ms:.1f}x", "" if det is None else f"{det:.3f}"]
        cells += ["", ""] if ideal is None else [f"{ideal:.4f}", f"{triton_ms / ideal:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="bench_ops.json")
    parser.add_argument("--markdown", default="bench_ops.md")
    args = parser.parse_args()
    assert torch.cuda.is_available(), "the benchmark needs a CUDA device"
    bandwidth = copy_bandwidth()
    results = {"environment": environment(), "copy_bandwidth_gbs": bandwidth / 1e9, "rows": []}
    sample = {"reference": reference.polar_sample, "triton": ops.polar_sample}
    resample = {"reference": reference.polar_to_cartesian, "triton": ops.polar_to_cartesian}
    for dtype in (torch.float32, torch.bfloat16):
        for batch in (1, 4):
            sets = sample_inputs(batch, dtype)
            for backward in (False, True):
                row = {"op": "polar_sample", "dtype": str(dtype).split(".")[-1], "batch": batch}
                row["pass"] = "fwd+bwd" if backward else "fwd"
                row.update(run_variants(time_sample, sample, sets, backward))
                if not backward:
                    row["ideal_ms"] = forward_bytes(sets[0]) / bandwidth * 1e3
                results["rows"].append(row)
                print(row, flush=True)
            del sets
            sets = resample_inputs(batch, dtype)
            for backward in (False, True):
                row = {"op": "polar_to_cartesian", "dtype": str(dtype).split(".")[-1], "batch": batch}
                row["pass"] = "fwd+bwd" if backward else "fwd"
                row.update(run_variants(time_resample, resample, sets, backward))
                results["rows"].append(row)
                print(row, flush=True)
    with open(args.json, "w") as handle:
        json.dump(results, handle, indent=2)
    table = markdown(results)
    with open(args.markdown, "w") as handle:
        handle.write(table)
    print(table)


if __name__ == "__main__":
    main()
