"""End-to-end forward latency under pytest-benchmark: each round is one forward at batch 1 (or 8)
between two device synchronisations; warm-up calls (autotuning, graph capture) are not timed.

    pytest bench/ --benchmark-json bench.json

The same cases and variants as ``polarbev bench`` (:mod:`polarbev.benchmark.end_to_end`); the
GPU cases are skipped without CUDA, the CPU case (the tiny preset) always runs.
"""

from __future__ import annotations

import functools
import itertools

import pytest
import torch

from polarbev.benchmark.end_to_end import (
    CPU_CASES,
    CPU_VARIANTS,
    FPS_CASES,
    GPU_VARIANTS,
    THROUGHPUT_CASES,
    Case,
    input_sets,
    random_model,
    variant_call,
)
from polarbev.benchmark.timing import synchronize

WARMUP_CALLS = 10


@functools.cache
def case_inputs(case: Case, device_type: str):
    device = torch.device(device_type)
    return random_model(case, device), input_sets(case, device)


def run_benchmark(benchmark, case: Case, variant: str, device_type: str, rounds: int) -> None:
    model, inputs = case_inputs(case, device_type)
    device = inputs[0][0].device
    call = variant_call(variant, model, inputs)
    for index in range(WARMUP_CALLS):
        call(index)
    counter = itertools.count()

    def one_forward() -> None:
        call(next(counter))
        synchronize(device)

    synchronize(device)
    benchmark.pedantic(one_forward, rounds=rounds, iterations=1, warmup_rounds=2)
    benchmark.extra_info.update(case=case.label, variant=variant, batch=case.batch)
    if device.type == "cuda":
        benchmark.extra_info["gpu"] = torch.cuda.get_device_name(device)


@pytest.mark.gpu
@pytest.mark.parametrize("variant", GPU_VARIANTS)
@pytest.mark.parametrize("case", FPS_CASES + THROUGHPUT_CASES, ids=lambda case: case.label)
def test_gpu_forward(benchmark, case, variant):
    run_benchmark(benchmark, case, variant, "cuda", rounds=50)


@pytest.mark.parametrize("variant", CPU_VARIANTS)
def test_cpu_forward(benchmark, variant):
    run_benchmark(benchmark, CPU_CASES[0], variant, "cpu", rounds=5)
