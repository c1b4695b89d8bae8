"""The elementwise bound of the kernel tests (polarbev.ops.tolerance) has the power the norm bound lacks:
a corrupted row of a realistic half-precision ``polar_sample`` output fails it while passing
``relative_error <= 1e-2`` (the kernel tests' norm bound at float16 and bfloat16), and a correct
half-precision output passes it."""

import re
from dataclasses import replace

import pytest
import torch

from polarbev import reference
from polarbev.ops.testing import (
    fresh_generator,
    polar_sample_case,
    polar_sample_outputs,
    polar_sample_tolerances,
    relative_error,
)
from polarbev.ops.tolerance import (
    UNIT_ROUNDOFF,
    Tolerance,
    assert_elementwise_close,
    elementwise_excess,
    rounding_tolerance,
    unit_roundoff,
)

NORM_TOLERANCE = 1e-2
"""The norm-relative bound of the kernel tests at float16 and bfloat16."""
HALF_DTYPES = [torch.float16, torch.bfloat16]
POINTS, CHANNELS = 20_000, 16


def test_unit_roundoffs_are_half_the_machine_epsilon():
    for dtype, roundoff in UNIT_ROUNDOFF.items():
        assert roundoff == torch.finfo(dtype).eps / 2, dtype
    assert (unit_roundoff(torch.float16), unit_roundoff(torch.bfloat16)) == (2.0**-11, 2.0**-8)
    with pytest.raises(ValueError, match=r"unit_roundoff: dtype must be one of .* got torch\.int32"):
        unit_roundoff(torch.int32)


def test_rounding_tolerance_follows_the_model():
    """rtol = roundings u_out; atol = u_c (terms magnitude + G s) + u_out smallest_normal."""
    tolerance = rounding_tolerance(torch.bfloat16, terms=10, magnitude=3.0, amplification=4.0, scale=2.0, roundings=2)
    assert tolerance.rtol == 2 * 2.0**-8
    assert tolerance.atol == 2.0**-24 * (10 * 3.0 + 4.0 * 2.0) + 2.0**-8 * torch.finfo(torch.bfloat16).smallest_normal
    per_element = rounding_tolerance(torch.float16, terms=torch.tensor([1.0, 5.0]), magnitude=torch.tensor([2.0, 1.0]))
    subnormal = 2.0**-11 * 2.0**-14
    assert torch.equal(per_element.atol, torch.tensor([2.0, 5.0], dtype=torch.float64) * 2.0**-24 + subnormal)


def test_the_worst_element_and_the_count_are_named():
    ref = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    out = ref.clone()
    out[0, 1] += 0.5  # exceeds by 0.4
    out[1, 2] = float("nan")  # exceeds any bound: the worst
    tolerance = Tolerance(rtol=0.0, atol=0.1)
    excess = elementwise_excess(out, ref, tolerance)
    assert (excess.count, excess.total, excess.index, excess.ref) == (2, 6, (1, 2), 6.0)
    message = "grad: 2 of 6 elements exceed |out - ref| <= atol + rtol |ref|; worst at (1, 2): out=nan ref=6"
    with pytest.raises(AssertionError, match="^" + re.escape(message)):
        assert_elementwise_close(out, ref, tolerance, "grad")
    assert elementwise_excess(ref + 0.125, ref, Tolerance(rtol=0.0, atol=0.125)) is None  # on the bound: inside
    with pytest.raises(ValueError, match=r"one shape, got \(2, 3\) and \(3, 2\)"):
        elementwise_excess(out, ref.T, tolerance)


@pytest.fixture(scope="module")
def realistic_case():
    """A ``polar_sample`` problem at the model's feature size (6 cameras of 28 x 60 for 224 x 480
    inputs, 20 000 polar cells), its output gradient and seed."""
    generator, seed = fresh_generator()
    case = polar_sample_case(1, 6, (28, 60), CHANNELS, POINTS, (224, 480), generator=generator)
    return case, torch.randn(1, POINTS, CHANNELS, generator=generator), seed


@pytest.fixture(scope="module", params=HALF_DTYPES, ids=str)
def half_precision(realistic_case, request):
    """A correct half-precision output of the kernels' kind (the reference computed in float32 from the
    rounded features, each output rounded once into the dtype), the float64 reference of the same
    inputs, the bounds and the seed."""
    dtype = request.param
    case, grad_out, seed = realistic_case
    case, grad_out = replace(case, features=case.features.to(dtype)), grad_out.to(dtype)
    expected = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float64)
    computed = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float32)
    got = {key: value.to(expected_dtype) for (key, value), expected_dtype in zip(
        computed.items(), (dtype, dtype, torch.float32, torch.float32), strict=True)}  # fmt: skip
    return got, expected, polar_sample_tolerances(case, grad_out, expected), seed


def test_a_correct_half_precision_output_passes(half_precision):
    got, expected, tolerances, seed = half_precision
    for key, value in got.items():
        assert_elementwise_close(value, expected[key], tolerances[key], f"{key} seed={seed}")


def typical_row(out: torch.Tensor) -> int:
    """The point whose output row has the median norm among the nonzero rows of a (1, P, C) output."""
    norms = out[0].double().norm(dim=1)
    rows = torch.nonzero(norms > 0).flatten()
    return int(rows[norms[rows].argsort()[rows.numel() // 2]])


@pytest.mark.parametrize("corruption", ["zeroed", "off_by_16_roundoffs"])
def test_a_corrupted_row_passes_the_norm_bound_and_fails_the_elementwise_one(half_precision, corruption):
    got, expected, tolerances, seed = half_precision
    dtype = got["out"].dtype
    out, row = got["out"].clone(), typical_row(got["out"])
    if corruption == "zeroed":
        out[0, row] = 0
    else:  # each element moved by 16 u |out| (8 units in the last place at most): 16 times the bound's rtol
        out[0, row] = (out[0, row].double() * (1 + 16 * unit_roundoff(dtype))).to(dtype)
    assert relative_error(out, expected["out"]) <= NORM_TOLERANCE, f"seed={seed}"
    excess = elementwise_excess(out, expected["out"], tolerances["out"])
    assert excess is not None, f"seed={seed}"
    assert excess.index[:2] == (0, row) and excess.count > CHANNELS // 2, f"{excess} seed={seed}"
    with pytest.raises(AssertionError, match=rf"^out: {excess.count} of {POINTS * CHANNELS} elements exceed"):
        assert_elementwise_close(out, expected["out"], tolerances["out"], "out")
