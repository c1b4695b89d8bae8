"""The C++ oracle (csrc_ref/) agrees with the pure-torch references in float64, forward and backward."""

import shutil

import pytest
import torch

from polarbev import reference
from polarbev.ops.oracle import load_oracle
from polarbev.ops.testing import (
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
