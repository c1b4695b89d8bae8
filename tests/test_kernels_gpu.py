"""The Triton kernels on the GPU at the model's shapes equal the float64 reference (``-m gpu``).

Shapes: B in {1, 4}, 6 cameras, 64 channels, 400 x 100 polar cells (40 000 points), features
28 x 60 for 224 x 480 inputs and 56 x 120 for 448 x 960; ``polar_to_cartesian`` from a
400 x 100 polar map to the 200 x 200 Cartesian grid.
"""

import re

import pytest
import torch

from polarbev import ops, reference
from polarbev.ops.testing import (
    bad_polar_sample_calls,
    bad_polar_to_cartesian_calls,
    check_deterministic_polar_sample,
    fresh_generator,
    polar_sample_case,
    polar_sample_outputs,
    polar_to_cartesian_case,
    polar_to_cartesian_outputs,
    relative_error,
)

pytestmark = pytest.mark.gpu

TOLERANCE = {torch.float32: 1e-5, torch.float16: 1e-2, torch.bfloat16: 1e-2}
SHAPES = {"224x480": ((28, 60), (224, 480)), "448x960": ((56, 120), (448, 960))}


@pytest.fixture(autouse=True)
def kernels_and_poison(monkeypatch):
    monkeypatch.setenv("POLARBEV_BACKEND", "triton")
    monkeypatch.setenv("POLARBEV_POISON_OUTPUTS", "1")
    ops.set_deterministic(False)
    yield
    ops.set_deterministic(None)


def sample_problem(batch: int, shape: str, dtype: torch.dtype):
    feature_size, image_size = SHAPES[shape]
    generator, seed = fresh_generator()
    case = polar_sample_case(
        batch, 6, feature_size, 64, 40_000, image_size, dtype=dtype, generator=generator, device="cuda"
    )
    grad_out = torch.randn(batch, 40_000, 64, generator=generator).to(device="cuda", dtype=dtype)
    return case, grad_out, seed


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("shape", list(SHAPES))
@pytest.mark.parametrize("batch", [1, 4])
def test_polar_sample_matches_float64_reference(batch, shape, dtype):
    case, grad_out, seed = sample_problem(batch, shape, dtype)
    kernel = polar_sample_outputs(ops.polar_sample, case, grad_out)
    expected = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float64)
    for key, value in kernel.items():
        assert value.is_cuda and not value.isnan().any(), key
        assert relative_error(value, expected[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_polar_sample_deterministic_mode_is_bitwise_repeatable(dtype):
    case, grad_out, seed = sample_problem(4, "224x480", dtype)
    check_deterministic_polar_sample(case, grad_out, TOLERANCE[dtype], seed)


@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
@pytest.mark.parametrize("batch", [1, 4])
def test_polar_to_cartesian_matches_float64_reference(batch, dtype, deterministic):
    generator, seed = fresh_generator()
    polar, indices = polar_to_cartesian_case(batch, 64, (400, 100), (200, 200), dtype=dtype, generator=generator)
    polar, indices = polar.cuda(), indices.cuda()
    grad_out = torch.randn(batch, 64, 200, 200, generator=generator).to(device="cuda", dtype=dtype)
    ops.set_deterministic(deterministic)
    kernel = polar_to_cartesian_outputs(ops.polar_to_cartesian, polar, indices, grad_out)
    expected = polar_to_cartesian_outputs(reference.polar_to_cartesian, polar, indices, grad_out, torch.float64)
    for key, value in kernel.items():
        assert relative_error(value, expected[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"


def test_inductor_compiles_around_the_ops():
    case, _, seed = sample_problem(1, "224x480", torch.float32)
    polar, indices = polar_to_cartesian_case(1, 64, (400, 100), (200, 200), device="cuda")

    def head(features, lidar2img, cells, heights, weights, *, image_size):
        sampled = ops.polar_sample(features, lidar2img, cells, heights, weights, image_size=image_size)
        bev = ops.polar_to_cartesian(sampled.transpose(1, 2).reshape(1, 64, 400, 100), indices)
        return torch.relu(bev).sum(dim=(2, 3), keepdim=True) * polar.mean()

    compiled = torch.compile(head, fullgraph=True)
    grad = torch.randn(1, 64, 1, 1, device="cuda")
    got = polar_sample_outputs(compiled, case, grad)
    expected = polar_sample_outputs(head, case, grad)
    for key in expected:
        assert relative_error(got[key], expected[key]) <= 1e-5, f"{key} seed={seed}"


@pytest.mark.parametrize("name", list(bad_polar_sample_calls()))
def test_polar_sample_kernel_path_names_the_wrong_argument(name):
    call, message = bad_polar_sample_calls("cuda")[name]
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        call(ops.polar_sample)


@pytest.mark.parametrize("name", list(bad_polar_to_cartesian_calls()))
def test_polar_to_cartesian_kernel_path_names_the_wrong_argument(name):
    call, message = bad_polar_to_cartesian_calls("cuda")[name]
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        call(ops.polar_to_cartesian)
