"""The C++ oracle (csrc_ref/) agrees with the pure-torch references in float64, forward and backward."""

import itertools
import shutil

import pytest
import torch

from polarbev import reference
from polarbev.ops.oracle import load_oracle
from polarbev.ops.testing import (
    fresh_generator,
    polar_sample_case,
    polar_sample_outputs,
    polar_to_cartesian_case,
    polar_to_cartesian_outputs,
    relative_error,
)

pytestmark = pytest.mark.skipif(
    shutil.which("ninja") is None or shutil.which("c++") is None, reason="building the oracle needs ninja and c++"
)


@pytest.fixture(scope="module")
def oracle():
    return load_oracle()


@pytest.mark.parametrize("weights", [True, False], ids=["weights", "no_weights"])
def test_polar_sample_oracle_equals_reference(oracle, weights):
    case = polar_sample_case(2, 3, (5, 7), 6, 29, (24, 40), weights=weights, generator=torch.Generator().manual_seed(3))
    grad_out = torch.randn(2, 29, 6, dtype=torch.float64)
    expected = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float64)
    empty = torch.empty(0)
    cw = case.camera_weights if weights else empty
    out = oracle.polar_sample_forward(case.features, case.lidar2img, case.cells, case.heights, cw, *case.image_size)
    grads = oracle.polar_sample_backward(
        grad_out, case.features, case.lidar2img, case.cells, case.heights, cw, *case.image_size
    )
    assert relative_error(out, expected["out"]) < 1e-12
    assert expected["out"].abs().sum() > 0
    for name, grad in zip(("grad_features", "grad_heights", "grad_camera_weights"), grads, strict=True):
        if name in expected:
            assert relative_error(grad, expected[name]) < 1e-12, name


def test_polar_to_cartesian_oracle_equals_reference(oracle):
    polar, indices = polar_to_cartesian_case(2, 3, (9, 5), (7, 6), generator=torch.Generator().manual_seed(4))
    grad_out = torch.randn(2, 3, 7, 6, dtype=torch.float64)
    expected = polar_to_cartesian_outputs(reference.polar_to_cartesian, polar, indices, grad_out, torch.float64)
    out = oracle.polar_to_cartesian_forward(polar, indices)
    grad = oracle.polar_to_cartesian_backward(grad_out, indices, 9, 5)
    assert relative_error(out, expected["out"]) < 1e-12
    assert relative_error(grad, expected["grad_polar"]) < 1e-12


# Every epilogue (bias, residual, relu) on or off; each case loops over all eight.
EPILOGUES = list(itertools.product([False, True], repeat=3))


@pytest.mark.parametrize("circular", [True, False], ids=["circular", "zeros"])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("kernel", [(1, 1), (3, 3), (7, 7), (3, 5), (5, 3)], ids=lambda k: f"{k[0]}x{k[1]}")
@pytest.mark.parametrize("size", [(9, 7), (4, 7)], ids=lambda s: f"A{s[0]}xR{s[1]}")
def test_ring_conv2d_oracle_equals_reference(oracle, size, kernel, stride, circular):
    # A = 4 with a 7x7 kernel: the angular axis is shorter than the kernel but still >= its padding of 3.
    generator, seed = fresh_generator()
    batch, in_channels, out_channels = 2, 5, 6
    angular, radial = size
    out_size = ((angular - 1) // stride + 1, (radial - 1) // stride + 1)
    x = torch.randn(batch, in_channels, angular, radial, dtype=torch.float64, generator=generator)
    weight = torch.randn(out_channels, in_channels, *kernel, dtype=torch.float64, generator=generator)
    bias = torch.randn(out_channels, dtype=torch.float64, generator=generator)
    residual = torch.randn(batch, out_channels, *out_size, dtype=torch.float64, generator=generator)
    empty = torch.empty(0)
    for with_bias, with_residual, relu in EPILOGUES:
        b = bias if with_bias else None
        res = residual if with_residual else None
        expected = reference.ring_conv2d(x, weight, b, stride=stride, residual=res, relu=relu, circular=circular)
        out = oracle.ring_conv2d_forward(
            x, weight, empty if b is None else b, empty if res is None else res, stride, relu, circular
        )
        label = f"bias={with_bias} residual={with_residual} relu={relu} seed={seed}"
        assert out.dtype == torch.float64 and out.shape == (batch, out_channels, *out_size), label
        assert (out - expected).abs().max() < 1e-10, label


def test_ring_conv2d_oracle_wraps_the_angular_axis(oracle):
    # A 3x1 kernel [1, 0, 0] reads row i - 1: row 0 reads row A - 1 (circular) or the zero padding.
    x = torch.arange(1.0, 13.0, dtype=torch.float64).reshape(1, 1, 4, 3)
    weight = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 1, 3, 1)
    empty = torch.empty(0)
    wrapped = torch.tensor([[10.0, 11.0, 12.0], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    zeros = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    for circular, expected in [(True, wrapped), (False, zeros)]:
        out = oracle.ring_conv2d_forward(x, weight, empty, empty, 1, False, circular)
        assert torch.equal(out[0, 0], expected.double()), circular
        assert torch.equal(reference.ring_conv2d(x, weight, circular=circular)[0, 0], expected.double()), circular


def test_ring_conv2d_oracle_checks_its_inputs(oracle):
    x, empty = torch.randn(1, 2, 5, 4), torch.empty(0)
    with pytest.raises(RuntimeError, match="weight has C_in = 3 but x has C_in = 2"):
        oracle.ring_conv2d_forward(x, torch.randn(4, 3, 3, 3), empty, empty, 1, False, True)
    with pytest.raises(RuntimeError, match="odd kernel sizes"):
        oracle.ring_conv2d_forward(x, torch.randn(4, 2, 2, 3), empty, empty, 1, False, True)
    with pytest.raises(RuntimeError, match="residual must be"):
        oracle.ring_conv2d_forward(x, torch.randn(4, 2, 3, 3), empty, torch.randn(1, 4, 5, 5), 1, False, True)
