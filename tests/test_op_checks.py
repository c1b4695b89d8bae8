"""Every wrong argument of every fused op raises one ValueError naming it, on every CPU path.

Paths: the reference, ``polarbev.ops`` (auto backend), the registered op (``torch.ops.polarbev.*``,
whose CPU implementation checks before it runs) and its fake implementation (meta tensors, what
``torch.compile`` traces). The kernel path is checked in the interpreter tests and the GPU tests
with the same cases.
"""

import re

import pytest
import torch

from polarbev import ops, reference
from polarbev.ops.testing import bad_polar_sample_calls, bad_polar_to_cartesian_calls, polar_sample_case


def registered_polar_sample(features, lidar2img, cells, heights, camera_weights, *, image_size):
    return torch.ops.polarbev.polar_sample(features, lidar2img, cells, heights, camera_weights, list(image_size))


def meta(function):
    """``function`` on meta copies of its tensor arguments (the fake implementation of a registered op)."""

    def on_meta(*args, **kwargs):
        moved = [a.to("meta") if isinstance(a, torch.Tensor) and a.device.type != "meta" else a for a in args]
        return function(*moved, **kwargs)

    return on_meta


SAMPLE_PATHS = {
    "reference": reference.polar_sample,
    "ops": ops.polar_sample,
    "registered": registered_polar_sample,
}
RESAMPLE_PATHS = {
    "reference": reference.polar_to_cartesian,
    "ops": ops.polar_to_cartesian,
    "registered": torch.ops.polarbev.polar_to_cartesian,
}
SAMPLE_CASES = bad_polar_sample_calls()
RESAMPLE_CASES = bad_polar_to_cartesian_calls()
DEVICE_CASES = {"cells_device", "indices_device"}  # on meta every tensor is on one device


def path_cases(cases: dict, paths: dict) -> list[tuple[str, str]]:
    """(case, path) pairs: every case on every path, and on the fake implementation all but the device cases."""
    pairs = [(name, path) for name in cases for path in paths]
    return pairs + [(name, "fake") for name in cases if name not in DEVICE_CASES]


@pytest.mark.parametrize(("name", "path"), path_cases(SAMPLE_CASES, SAMPLE_PATHS))
def test_polar_sample_names_the_wrong_argument(name, path):
    call, message = SAMPLE_CASES[name]
    function = meta(registered_polar_sample) if path == "fake" else SAMPLE_PATHS[path]
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        call(function)


@pytest.mark.parametrize(("name", "path"), path_cases(RESAMPLE_CASES, RESAMPLE_PATHS))
def test_polar_to_cartesian_names_the_wrong_argument(name, path):
    call, message = RESAMPLE_CASES[name]
    function = meta(torch.ops.polarbev.polar_to_cartesian) if path == "fake" else RESAMPLE_PATHS[path]
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        call(function)


@pytest.mark.parametrize("path", ["reference", "ops"])
def test_a_non_tensor_argument_is_named(path):
    """The registered op's schema refuses non-tensors itself; the Python entry points name the argument."""
    case = polar_sample_case(1, 2, (4, 5), 3, 7, (24, 40))
    with pytest.raises(ValueError, match=re.escape("polar_sample: features must be a tensor, got list")):
        SAMPLE_PATHS[path]([[0.0]], *case.args()[1:], image_size=case.image_size)


def test_the_silent_broadcast_of_heights_is_an_error():
    """heights (1, P) at B = 2: the reference used to broadcast it and the kernel read past its end."""
    call, _ = SAMPLE_CASES["heights_batch"]
    for function in SAMPLE_PATHS.values():
        with pytest.raises(ValueError, match=re.escape("heights must be (B, P) = (2, 7), got (1, 7)")):
            call(function)


X, W = (2, 3, 8, 5), (4, 3, 3, 3)
RING_CASES = {
    # name: (x shape, weight shape, bias shape or None, stride, residual shape or None, message)
    "x_3d": ((3, 8, 5), W, None, 1, None, "x must be (B, C_in, A, R), got (3, 8, 5)"),
    "weight_channels": (X, (4, 2, 3, 3), None, 1, None, "weight must be (C_out, C_in, kh, kw) = (?, 3, ?, ?)"),
    "weight_even": (X, (4, 3, 2, 3), None, 1, None, "weight must have odd kernel sizes, got 2x3"),
    "bias": (X, W, (5,), 1, None, "bias must be (C_out) = (4), got (5,)"),
    "stride": (X, W, None, 0, None, "stride must be a positive integer, got 0"),
    "residual": (X, W, None, 2, (2, 4, 8, 5), "residual must be (B, C_out, A_out, R_out) = (2, 4, 4, 3)"),
}


@pytest.mark.parametrize("name", list(RING_CASES))
def test_ring_conv2d_names_the_wrong_argument(name):
    x_shape, weight_shape, bias_shape, stride, residual_shape, message = RING_CASES[name]
    bias = None if bias_shape is None else torch.randn(bias_shape)
    residual = None if residual_shape is None else torch.randn(residual_shape)
    with pytest.raises(ValueError, match="^" + re.escape("ring_conv2d: " + message)):
        ops.ring_conv2d(torch.randn(x_shape), torch.randn(weight_shape), bias, stride=stride, residual=residual)
