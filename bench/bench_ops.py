"""GPU benchmark of the fused ops against the pure-torch reference, in one run.

Times (medians of CUDA-event timings) forward and forward+backward of
``polar_sample`` and ``polar_to_cartesian`` for the reference, the Triton kernels with atomic
backward, and the kernels in deterministic mode; fp32 and bf16; B = 1 and 4; at the model's
default shape (6 cameras, 28 x 60 x 64 features, 400 x 100 polar cells, 224 x 480 input; the
200 x 200 Cartesian grid). Inputs rotate among several sets so that the timings do not run
from L2. Each case is timed eagerly (the latency of one step started on an idle GPU: what a Python
loop sees, host launch work included) and as replays of a CUDA graph of the same steps (device
time only, ``triton.testing.do_bench``); forward+backward also eagerly with
the autograd engine running the backward on the calling thread rather than on its CUDA device
thread (which saves the hand-off between the two threads). The ideal forward time is the
bytes of its inputs read once plus its output written once, at the device-to-device copy
bandwidth measured in the same run.

    python bench/bench_ops.py --json bench.json --markdown RESULTS.md [--graph-only]

``--graph-only`` times the CUDA-graph replays alone (device time; a minute). The script uses
only ``polarbev``'s public ops and test helpers, so it also measures an older checkout put on
``PYTHONPATH`` (how ``bench/device_run.sh`` compares a change with its parent commit).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import math
import platform
import statistics
import subprocess
import sys
from collections.abc import Callable
from itertools import cycle
from pathlib import Path

import torch
import triton
from triton.runtime.autotuner import Autotuner
from triton.testing import do_bench

import polarbev
from polarbev import ops, reference
from polarbev.atomic import atomic_write_text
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


def sample_step(function: Callable, inputs: dict, backward: bool) -> Callable[[], None]:
    """One polar_sample call (and its backward) on one input set."""
    args = (inputs["features"], inputs["lidar2img"], inputs["cells"], inputs["heights"], inputs["camera_weights"])

    def step() -> None:
        if backward:
            out = function(*args, image_size=IMAGE)
            torch.autograd.grad(out, (args[0], args[3], args[4]), inputs["grad"])
        else:
            with torch.no_grad():
                function(*args, image_size=IMAGE)

    return step


def resample_step(function: Callable, inputs: tuple, backward: bool) -> Callable[[], None]:
    """One polar_to_cartesian call (and its backward) on one input set."""
    polar, indices, grad = inputs

    def step() -> None:
        if backward:
            torch.autograd.grad(function(polar, indices), (polar,), grad)
        else:
            with torch.no_grad():
                function(polar, indices)

    return step


def eager_latencies_ms(steps: list[Callable[[], None]], budget_s: float = 0.15) -> list[float]:
    """Latencies in ms of single steps (at least 20, for about ``budget_s`` seconds of steps),
    cycling through the input sets. Each runs from a CUDA event recorded on an idle GPU with a
    flushed L2 to one recorded after the step's last kernel, so the host's launch work is all
    inside. (``do_bench`` starts each step while the GPU still flushes L2, which hides up to that
    flush's duration of a host-bound step's launch work.)"""
    rotation = cycle(steps)
    for _ in range(2 * len(steps)):
        next(rotation)()
    flush = torch.empty(2**26, dtype=torch.int32, device="cuda")
    times: list[float] = []
    elapsed = 0.0
    while len(times) < 20 or (elapsed < budget_s * 1e3 and len(times) < 1000):
        flush.zero_()
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        torch.cuda.synchronize()
        start.record()
        next(rotation)()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
        elapsed += times[-1]
    return times


def backward_on_calling_thread(step: Callable[[], None]) -> Callable[[], None]:
    """``step`` with the autograd engine running the backward on the calling thread
    (``torch.autograd.set_multithreading_enabled(False)``) instead of its CUDA device thread."""

    def run() -> None:
        with torch.autograd.set_multithreading_enabled(False):
            step()

    return run


def graph_ms(steps: list[Callable[[], None]]) -> float | None:
    """Median device time of one step with every step replayed from one CUDA graph, so the host's
    launch work is out of the number; None (with a note) when the step cannot be captured."""
    try:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):
                for step in steps:
                    step()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            for step in steps:
                step()
        return median_ms(graph.replay) / len(steps)
    except RuntimeError as error:
        print(f"graph capture failed: {error}", flush=True)
        return None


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


def run_variants(
    make_step: Callable, function: dict, sets: list, backward: bool, graph_only: bool
) -> dict[str, float | None]:
    """Eager and graph-replayed times of the reference, the kernels (atomic backward) and, with a
    backward, deterministic mode, and both eager with the backward on the calling thread
    (``graph_only``: the graph replays alone)."""
    times: dict[str, float | None] = {}
    variants = [("reference", function["reference"], False), ("triton", function["triton"], False)]
    if backward:
        variants.append(("triton_deterministic", function["triton"], True))
    for name, implementation, deterministic in variants:
        ops.set_deterministic(deterministic)
        steps = [make_step(implementation, inputs, backward) for inputs in sets]
        times[f"{name}_graph_ms"] = graph_ms(steps)
        if graph_only:
            continue
        eager = eager_latencies_ms(steps)
        times[f"{name}_ms"], times[f"{name}_mean_ms"] = statistics.median(eager), statistics.fmean(eager)
        if backward and not deterministic:
            calling_thread = [backward_on_calling_thread(step) for step in steps]
            times[f"{name}_calling_thread_ms"] = statistics.median(eager_latencies_ms(calling_thread))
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
        "polarbev": str(Path(polarbev.__file__).resolve().parents[1]),
    }


def _ms(value: float | None) -> str:
    return "" if value is None else f"{value:.3f}"


def _ratio(numerator: float | None, denominator: float | None) -> str:
    return "" if numerator is None or denominator is None else f"{numerator / denominator:.1f}x"


def _pair_cells(row: dict, suffix: str) -> list[str]:
    """The "reference / triton ms" cell of a timing both were measured with, and the speed-up."""
    reference_ms, triton_ms = row.get(f"reference_{suffix}"), row.get(f"triton_{suffix}")
    pair = "" if reference_ms is None or triton_ms is None else f"{reference_ms:.3f} / {triton_ms:.3f}"
    return [pair, _ratio(reference_ms, triton_ms)]


def markdown(results: dict) -> str:
    """The results as a markdown table: eager times (host launch work included) and CUDA-graph
    replays (device time only), speed-ups over the reference, deterministic mode, the ideal."""
    env = results["environment"]
    lines = [
        f"GPU: {env['gpu']} (driver {env['driver']}, CUDA {env['cuda']}); torch {env['torch']}, "
        f"triton {env['triton']}, Python {env['python']}; {env['date']}.",
        f"Copy bandwidth (read + write, 1 GiB device-to-device): {results['copy_bandwidth_gbs']:.0f} GB/s.",
        "",
        "| op | dtype | B | pass | reference ms | triton ms | speed-up | reference graph ms | triton graph ms "
        "| graph speed-up | deterministic ms (graph) | ideal ms | graph x ideal "
        "| calling-thread backward: reference / triton ms | speed-up | eager mean: reference / triton ms | speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in results["rows"]:
        deterministic = [row.get("triton_deterministic_ms"), row.get("triton_deterministic_graph_ms")]
        deterministic_cell = (
            "" if deterministic == [None, None] else f"{_ms(deterministic[0])} ({_ms(deterministic[1])})"
        )
        ideal, graph = row.get("ideal_ms"), row.get("triton_graph_ms")
        cells = [row["op"], row["dtype"], str(row["batch"]), row["pass"]]
        cells += [_ms(row.get("reference_ms")), _ms(row.get("triton_ms"))]
        cells += [_ratio(row.get("reference_ms"), row.get("triton_ms"))]
        cells += [_ms(row.get("reference_graph_ms")), _ms(graph), _ratio(row.get("reference_graph_ms"), graph)]
        cells += [deterministic_cell, "" if ideal is None else f"{ideal:.4f}", _ratio(graph, ideal)]
        cells += _pair_cells(row, "calling_thread_ms") + _pair_cells(row, "mean_ms")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def tuned_configs() -> dict[str, dict[str, dict]]:
    """The config the autotuner chose for each autotuned kernel and key used in this run."""
    chosen = {}
    for module_name in ("polarbev.kernels.polar_sample", "polarbev.kernels.polar_to_cartesian"):
        for name, kernel in vars(importlib.import_module(module_name)).items():
            if isinstance(kernel, Autotuner):
                chosen[name] = {str(key): config.all_kwargs() for key, config in kernel.cache.items()}
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="bench_ops.json")
    parser.add_argument("--markdown", default="bench_ops.md")
    parser.add_argument("--graph-only", action="store_true", help="time the CUDA-graph replays alone")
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
                row.update(run_variants(sample_step, sample, sets, backward, args.graph_only))
                if not backward:
                    row["ideal_ms"] = forward_bytes(sets[0]) / bandwidth * 1e3
                results["rows"].append(row)
                print(row, flush=True)
            del sets
            sets = resample_inputs(batch, dtype)
            for backward in (False, True):
                row = {"op": "polar_to_cartesian", "dtype": str(dtype).split(".")[-1], "batch": batch}
                row["pass"] = "fwd+bwd" if backward else "fwd"
                row.update(run_variants(resample_step, resample, sets, backward, args.graph_only))
                results["rows"].append(row)
                print(row, flush=True)
    results["tuned_configs"] = tuned_configs()
    atomic_write_text(args.json, json.dumps(results, indent=2))
    table = markdown(results)
    atomic_write_text(args.markdown, table)
    print(table)


if __name__ == "__main__":
    main()
