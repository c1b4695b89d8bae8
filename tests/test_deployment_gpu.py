"""Deployment on the GPU: compiled code launches the fused kernels itself, the float16 AOTInductor
package agrees with the engine inside its CUDA graph, and a second process reuses the first one's
compile. (The CPU side of each is in ``tests/test_aoti_package.py`` and ``tests/test_compile_cache.py``.)"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import pytest
import torch

from polarbev import PolarBEV, ops, preset
from polarbev.errors import InputTypeError
from polarbev.export import example_inputs
from polarbev.inference import agreement, load_package, optimize, package_engine
from polarbev.ops.testing import polar_sample_case, polar_to_cartesian_case

pytestmark = pytest.mark.gpu


def op_calls() -> dict[str, tuple]:
    """Op name -> (its call on fresh CUDA inputs as a function of no arguments, the kernels module
    and launcher function the op's implementation calls)."""
    generator = torch.Generator().manual_seed(int.from_bytes(os.urandom(4), "little"))
    sample = polar_sample_case(1, 6, (28, 60), 64, 20_000, (224, 480), dtype=torch.float16, generator=generator,
                               device="cuda")  # fmt: skip
    polar, indices = polar_to_cartesian_case(1, 8, (400, 100), (200, 200), dtype=torch.float16, device="cuda")
    x = torch.randn(1, 64, 50, 13, generator=generator).to("cuda", torch.float16, memory_format=torch.channels_last)
    weight = torch.randn(64, 64, 3, 3, generator=generator).to("cuda", torch.float16)
    return {
        "polar_sample": (lambda: sample.call(ops.polar_sample), "polar_sample", "polar_sample_forward"),
        "polar_to_cartesian": (
            lambda: ops.polar_to_cartesian(polar, indices),
            "polar_to_cartesian",
            "polar_to_cartesian_forward",
        ),
        "ring_conv2d": (
            lambda: ops.ring_conv2d(x, weight, None, 1, None, True, True),
            "ring_conv2d",
            "ring_conv2d_forward",
        ),
    }


OPS = ("polar_sample", "polar_to_cartesian", "ring_conv2d")


@pytest.mark.parametrize("name", OPS)
def test_compiled_code_launches_the_kernels_without_calling_back_into_python(name, monkeypatch):
    call, module_name, launcher = op_calls()[name]
    kernels = importlib.import_module(f"polarbev.kernels.{module_name}")
    torch.compiler.reset()
    compiled = torch.compile(call, fullgraph=True)
    with torch.inference_mode():
        expected = call()
        first = compiled()
        calls = []
        original = getattr(kernels, launcher)
        monkeypatch.setattr(kernels, launcher, lambda *a, **k: calls.append(1) or original(*a, **k))
        eager = call()  # the eager op goes through the launcher...
        second = compiled()  # ...the compiled code launches the kernel itself
    assert len(calls) == 1, f"{name}: the compiled call ran the Python launcher"
    torch.testing.assert_close(first, expected, rtol=0, atol=0)
    torch.testing.assert_close(second, eager, rtol=0, atol=0)


@pytest.fixture(scope="module")
def tiny_package(tmp_path_factory):
    torch.manual_seed(0)
    model = PolarBEV(preset("tiny")).eval().cuda()
    images, lidar2img = example_inputs(model.config, batch=1, seed=2)
    pixels = ((images * 0.25 + 0.5).clamp(0, 1) * 255).to(torch.uint8)
    path = tmp_path_factory.mktemp("package") / "engine.pt2"
    package_engine(model, pixels, lidar2img, path, dtype=torch.float16)
    engine = optimize(model, pixels.cuda(), lidar2img.cuda(), dtype=torch.float16)
    return path, pixels, lidar2img, engine(pixels, lidar2img)


def test_the_float16_package_agrees_with_the_engine_inside_its_cuda_graph(tiny_package):
    path, pixels, lidar2img, expected = tiny_package
    engine = load_package(path)
    assert engine.cuda_graph and engine.spec.dtype == "float16"
    from_host = engine(pixels.pin_memory(), lidar2img)
    from_device = engine(pixels.cuda(), lidar2img.cuda())
    torch.testing.assert_close(from_host["segmentation"], from_device["segmentation"], rtol=0, atol=0)
    scores = agreement(expected, from_host)
    assert scores["max_logit_difference"] < 5e-2, scores
    assert scores["vehicle_iou"] is None or scores["vehicle_iou"] >= 0.99, scores
    if torch.cuda.device_count() > 1:
        with pytest.raises(InputTypeError, match="must be on cuda:0 or in host memory"):
            engine(pixels.to("cuda:1"), lidar2img)


SECOND_PROCESS = """
import logging, sys, torch
logging.basicConfig(level=logging.INFO, format="%(message)s")
from polarbev import PolarBEV, preset
from polarbev.export import example_inputs
from polarbev.inference import optimize
torch.manual_seed(0)
model = PolarBEV(preset("tiny")).eval().cuda()
images, lidar2img = example_inputs(model.config, batch=1, seed=2)
engine = optimize(model, images.cuda(), lidar2img.cuda(), dtype=torch.float16, compile=True)
torch.save(engine(images, lidar2img)["segmentation"].cpu(), sys.argv[1])
"""


def test_a_second_process_reuses_the_compiled_engine(tmp_path):
    outputs = []
    logs = []
    for index in range(2):
        environment = {**os.environ, "POLARBEV_CACHE": str(tmp_path / "cache"),
                       "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / f"inductor-{index}")}  # fmt: skip
        target = tmp_path / f"out-{index}.pt"
        result = subprocess.run(
            [sys.executable, "-c", SECOND_PROCESS, str(target)], env=environment, capture_output=True, text=True
        )
        assert result.returncode == 0, result.stderr[-3000:]
        logs.append(result.stderr)
        outputs.append(torch.load(target))
    assert "compiling from scratch" in logs[0] and "saved" in logs[0]
    assert "reusing the artefacts" in logs[1]
    torch.testing.assert_close(outputs[1], outputs[0], rtol=0, atol=0)


def test_opcheck_passes_for_the_triton_op_forwards_on_cuda():
    generator = torch.Generator().manual_seed(int.from_bytes(os.urandom(4), "little"))
    sample = polar_sample_case(1, 6, (28, 60), 32, 4_000, (224, 480), generator=generator, device="cuda")
    polar, indices = polar_to_cartesian_case(1, 4, (64, 24), (40, 40), device="cuda")
    x = torch.randn(1, 16, 32, 8, generator=generator).to("cuda", memory_format=torch.channels_last)
    weight = torch.randn(16, 16, 3, 3, generator=generator).cuda()
    calls = [
        (torch.ops.polarbev.polar_sample, (*sample.args(), list(sample.image_size))),
        (torch.ops.polarbev.polar_to_cartesian, (polar, indices)),
        (torch.ops.polarbev.ring_conv2d, (x, weight, None, 1, None, True, True)),
    ]
    for op, args in calls:
        torch.library.opcheck(op, args)
