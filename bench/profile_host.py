"""Where the time of one eager ``polar_sample`` step goes: host (Python, launch) against device.

For each piece of the fused op's call path (the Triton launchers called directly, the
``torch.library`` ops, the autograd step) it prints the host time per call (calls issued
back to back, then one synchronisation; the GPU work of each call is far shorter than
its launch work, so this is what the host spends) and the device time (CUDA events).
Then a ``cProfile`` of the backward launcher and a ``torch.profiler`` table of whole steps.

    python bench/profile_host.py [--batch 1] [--dtype float32] [--only TEXT ...]
"""

from __future__ import annotations

import argparse
import cProfile
import math
import pstats
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from bench_ops import backward_on_calling_thread
from polarbev.kernels import polar_sample as sample_kernels
from polarbev.kernels.polar_sample import polar_sample_backward, polar_sample_forward
from torch.autograd.function import FunctionCtx

from polarbev import ops, reference
from polarbev.geometry import polar_cell_centres
from polarbev.ops.testing import polar_sample_case

IMAGE = (224, 480)
CALLS = 300


def host_and_device_us(step: Callable[[], object]) -> tuple[float, float]:
    """(host µs per call with calls issued back to back, device µs per call by CUDA events)."""
    for _ in range(20):
        step()
    torch.cuda.synchronize()
    start_event, end_event = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start = time.perf_counter()
    start_event.record()
    for _ in range(CALLS):
        step()
    end_event.record()
    host = (time.perf_counter() - start) / CALLS * 1e6
    torch.cuda.synchronize()
    return host, start_event.elapsed_time(end_event) / CALLS * 1e3


def print_cprofile(step: Callable[[], object], what: str, sort: str, rows: int) -> None:
    """Print a cProfile of ``CALLS`` calls of ``step`` (of this thread only), sorted by ``sort``."""
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(CALLS):
        step()
    profiler.disable()
    torch.cuda.synchronize()
    print(f"\ncProfile of {CALLS} {what} (by {sort}):")
    pstats.Stats(profiler).sort_stats(sort).print_stats(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument(
        "--only", action="append", default=[], metavar="TEXT",
        help="time only the pieces whose name contains TEXT (repeatable); skips the profiles",
    )  # fmt: skip
    args = parser.parse_args()
    dtype = getattr(torch, args.dtype)
    cells = polar_cell_centres(400, 100, 50 * math.sqrt(2)).cuda()
    case = polar_sample_case(
        args.batch, 6, (28, 60), 64, cells.shape[0], IMAGE, dtype=dtype, hard_cases=False,
        generator=torch.Generator().manual_seed(0), device="cuda",
    )  # fmt: skip
    features = case.features.requires_grad_()
    heights = (case.heights / 3).requires_grad_()
    weights = case.camera_weights.requires_grad_()
    grad = torch.randn(args.batch, cells.shape[0], 64, device="cuda", dtype=dtype)
    inputs = (features, case.lidar2img, cells, heights, weights)

    def autograd_step(function: Callable) -> Callable[[], object]:
        def step() -> object:
            out = function(*inputs, image_size=IMAGE)
            return torch.autograd.grad(out, (features, heights, weights), grad)

        return step

    def no_grad(function: Callable[[], object]) -> Callable[[], object]:
        def step() -> object:
            with torch.no_grad():
                return function()

        return step

    def partial_function(forward: str, backward: str) -> Callable:
        """polar_sample as an autograd function whose forward and backward each launch the Triton
        kernel ("triton"), one fill kernel in the output's place ("aten"), or nothing (they only
        allocate their outputs: "none"), to see which half costs what on the engine's thread."""

        def allocate(like: torch.Tensor, shape: torch.Size, fill: bool) -> torch.Tensor:
            return like.new_zeros(shape) if fill else like.new_empty(shape)

        class Partial(torch.autograd.Function):
            @staticmethod
            def forward(ctx: FunctionCtx, *tensors_and_size: Any) -> torch.Tensor:
                """polar_sample's arguments: the five input tensors, then the image size."""
                tensors = tensors_and_size[:5]
                ctx.save_for_backward(*tensors)
                if forward == "triton":
                    return polar_sample_forward(*tensors_and_size)
                return allocate(tensors[0], grad.shape, forward == "aten")

            @staticmethod
            def backward(ctx: FunctionCtx, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
                features, lidar2img, cells, heights, camera_weights = ctx.saved_tensors
                if backward == "triton":
                    grads = polar_sample_backward(grad_out, features, lidar2img, cells, heights, camera_weights, IMAGE)
                else:
                    fill = backward == "aten"
                    grads = tuple(allocate(t, t.shape, fill) for t in (features, heights, camera_weights))
                return grads[0], None, None, grads[1], grads[2], None

        return lambda *tensors, image_size: Partial.apply(*tensors, image_size)

    def short_switch_interval(step: Callable[[], object]) -> Callable[[], object]:
        def run() -> object:
            interval = sys.getswitchinterval()
            sys.setswitchinterval(1e-6)
            try:
                return step()
            finally:
                sys.setswitchinterval(interval)

        return run

    def through_the_jit(step: Callable[[], object]) -> Callable[[], object]:
        """``step`` with the tuned launchers' direct launch off: every launch goes through Triton's JIT."""
        launchers = (sample_kernels._launch_forward, sample_kernels._launch_backward)

        def run() -> object:
            direct = [launcher.direct for launcher in launchers]
            for launcher in launchers:
                launcher.direct = False
            try:
                return step()
            finally:
                for launcher, was_direct in zip(launchers, direct, strict=True):
                    launcher.direct = was_direct

        return run

    def autotuned_forward() -> object:
        sample_kernels._launch_forward._chosen.clear()  # the launcher then goes through the autotuner
        return polar_sample_forward(*inputs, IMAGE)

    worker = ThreadPoolExecutor(max_workers=1)  # like the autograd engine's device thread
    cheap = torch.randn(16, device="cuda", requires_grad=True)
    eager_step = autograd_step(ops.polar_sample)
    pieces: dict[str, Callable[[], object]] = {
        "launcher forward": no_grad(lambda: polar_sample_forward(*inputs, IMAGE)),
        "launcher forward through the JIT": through_the_jit(no_grad(lambda: polar_sample_forward(*inputs, IMAGE))),
        "launcher forward through the autotuner": no_grad(autotuned_forward),
        "launcher backward (atomic)": no_grad(lambda: polar_sample_backward(grad, *inputs, IMAGE)),
        "launcher backward through the JIT": through_the_jit(
            no_grad(lambda: polar_sample_backward(grad, *inputs, IMAGE))
        ),
        "torch.ops forward (no grad)": no_grad(lambda: torch.ops.polarbev.polar_sample(*inputs, list(IMAGE))),
        "torch.ops backward op": no_grad(
            lambda: torch.ops.polarbev.polar_sample_backward(grad, *inputs, list(IMAGE), False)
        ),
        "ops.polar_sample fwd+bwd (eager function)": eager_step,
        "ops.polar_sample fwd only (grad on)": lambda: ops.polar_sample(*inputs, image_size=IMAGE),
        "ops.polar_sample fwd+bwd, launches through the JIT": through_the_jit(eager_step),
        "ops.polar_sample fwd+bwd, backward on this thread": backward_on_calling_thread(eager_step),
        "autograd function fwd+bwd, nothing launched (floor)": autograd_step(partial_function("none", "none")),
        "autograd function fwd+bwd, forward launched only": autograd_step(partial_function("triton", "none")),
        "autograd function fwd+bwd, backward launched only": autograd_step(partial_function("none", "triton")),
        "autograd function fwd+bwd, both launched": autograd_step(partial_function("triton", "triton")),
        "autograd function fwd+bwd, aten fills both ways": autograd_step(partial_function("aten", "aten")),
        "ops.polar_sample fwd+bwd, switch interval 1 us": short_switch_interval(eager_step),
        "torch.ops fwd+bwd (custom op autograd)": autograd_step(
            lambda *tensors, image_size: torch.ops.polarbev.polar_sample(*tensors, list(image_size))
        ),
        "reference fwd (no grad)": no_grad(lambda: reference.polar_sample(*inputs, image_size=IMAGE)),
        "reference fwd+bwd": autograd_step(reference.polar_sample),
        "launcher backward, in a worker thread": lambda: worker.submit(
            polar_sample_backward, grad, *inputs, IMAGE
        ).result(),
        "empty call in a worker thread (floor)": lambda: worker.submit(int).result(),
        "torch.zeros of the feature gradient": lambda: torch.zeros(features.numel(), device="cuda"),
        "torch.zeros of the feature gradient, in a worker thread": lambda: worker.submit(
            torch.zeros, features.numel(), device="cuda"
        ).result(),
        "autograd.grad of x * 2 (floor)": lambda: torch.autograd.grad(cheap * 2, (cheap,), torch.ones_like(cheap)),
    }
    print(f"{'piece':52s} {'host us':>10s} {'device us':>10s}")
    for name, step in pieces.items():
        if args.only and not any(text in name for text in args.only):
            continue
        host, device = host_and_device_us(step)
        print(f"{name:52s} {host:10.1f} {device:10.1f}", flush=True)
    if args.only:
        return

    for kernel in (sample_kernels._forward_kernel, sample_kernels._backward_kernel):
        print(f"autotuner's choice for {kernel.base_fn.__name__}: {kernel.best_config}")

    print_cprofile(pieces["launcher backward (atomic)"], "backward launcher calls", "tottime", 25)
    print_cprofile(
        pieces["ops.polar_sample fwd+bwd, backward on this thread"],
        "eager forward+backward steps, backward on this thread",
        "cumtime",
        45,
    )

    step = pieces["ops.polar_sample fwd+bwd (eager function)"]
    with torch.profiler.profile(
        activities=[torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA],
        schedule=torch.profiler.schedule(wait=2, warmup=3, active=20),  # the profiler's own start-up left out
    ) as prof:
        for _ in range(25):
            step()
            torch.cuda.synchronize()
            prof.step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


if __name__ == "__main__":
    main()
