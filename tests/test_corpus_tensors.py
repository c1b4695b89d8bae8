"""A generated corpus of bad tensor arguments: every public op of ``polarbev.ops``, the model, the
inference engine, the ONNX runner and the exported-program runner.

The cases are derived from the code: from each op's signature and a valid call, every tensor
argument is given the wrong rank, each dimension one size short, the wrong dtype, another device
(``meta``), and NaN / inf values; every op is called on an empty batch; every runner's inputs are
derived from its input shapes likewise. The contract of each case: a ``ValueError`` / ``TypeError`` of
the package (:class:`polarbev.errors.PolarBEVError`) in one line naming the argument; or, where the
generated input is legal (a free dimension, an empty batch of an op, a documented non-finite value),
a result that is what the documentation says, never a silent one. Inputs a runner refuses never
reach its native runtime (onnxruntime is watched). The kernels' memory safety on NaN / inf
coordinates and on a corrupt interval index is checked once under the Triton interpreter, in a
subprocess (a wild read there would be a signal, not an exception).
"""

from __future__ import annotations

import inspect
import math
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from polarbev import ops
from polarbev.config import preset
from polarbev.errors import PolarBEVError
from polarbev.export import OnnxPolarBEV, ProgramPolarBEV, example_inputs, export_onnx, export_program
from polarbev.inference import optimize
from polarbev.model import PolarBEV
from polarbev.ops.testing import depth_splat_case, polar_sample_case, polar_to_cartesian_case

ROOT = Path(__file__).resolve().parents[1]
FEW = settings(max_examples=8, deadline=None, derandomize=True)


def expect_named_error(call: Callable[[], object], *names: str) -> PolarBEVError:
    """``call()`` raises the package's ValueError / TypeError in one line naming one of ``names``."""
    with pytest.raises((ValueError, TypeError)) as info:
        call()
    error = info.value
    message = str(error)
    assert isinstance(error, PolarBEVError), f"{type(error).__name__} is not the package's: {message}"
    assert "\n" not in message, message
    assert any(name in message for name in names), f"none of {names} in {message!r}"
    return error


# ---------------------------------------------------------------------------------------
# The ops: valid calls, from which every bad one is generated
# ---------------------------------------------------------------------------------------


def valid_calls() -> dict[str, dict[str, object]]:
    """A valid call of every public op of ``polarbev.ops`` that takes tensors, by keyword."""
    sample = polar_sample_case(2, 3, (4, 5), 6, 7, (24, 40), hard_cases=False)
    polar, indices = polar_to_cartesian_case(2, 3, (8, 5), (6, 4))
    splat = depth_splat_case(2, 3, 5, (4, 6), 7, (5, 4))
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(2, 4, 6, 5, generator=generator)
    return {
        "polar_sample": {
            "features": sample.features,
            "lidar2img": sample.lidar2img,
            "cells": sample.cells,
            "heights": sample.heights,
            "camera_weights": sample.camera_weights,
            "image_size": sample.image_size,
        },
        "polar_to_cartesian": {"polar": polar, "sample_indices": indices},
        "depth_splat": {
            "depth": splat.depth,
            "features": splat.features,
            "point_cells": splat.point_cells,
            "intervals": splat.intervals,
            "grid_shape": splat.grid_shape,
        },
        "ring_conv2d": {
            "x": x,
            "weight": torch.randn(3, 4, 3, 3, generator=generator),
            "bias": torch.randn(3, generator=generator),
            "residual": torch.randn(2, 3, 6, 5, generator=generator),
        },
        "splat_intervals": {"point_cells": splat.point_cells, "num_cells": 20},
    }


VALID = valid_calls()


def test_every_public_op_that_takes_tensors_is_in_the_corpus():
    takes_tensors = set()
    for name in ops.__all__:
        function = getattr(ops, name)
        if inspect.isfunction(function) and any(
            "Tensor" in str(parameter.annotation) for parameter in inspect.signature(function).parameters.values()
        ):
            takes_tensors.add(name)
    assert takes_tensors == set(VALID)


def tensor_arguments(call: dict[str, object]) -> dict[str, torch.Tensor]:
    """The call's tensors by the name the checks give them (``intervals.order``, ``intervals.cell_starts``)."""
    tensors = {}
    for name, value in call.items():
        if isinstance(value, torch.Tensor):
            tensors[name] = value
        elif isinstance(value, ops.SplatIntervals):
            tensors.update({f"{name}.{field}": getattr(value, field) for field in value._fields})
    return tensors


def with_tensor(call: dict[str, object], name: str, tensor: torch.Tensor) -> dict[str, object]:
    """``call`` with tensor ``name`` (``intervals.order`` included) replaced."""
    changed = dict(call)
    if "." in name:
        parent, field = name.split(".")
        changed[parent] = changed[parent]._replace(**{field: tensor})
    else:
        changed[name] = tensor
    return changed


def structural_faults(tensor: torch.Tensor) -> dict[str, torch.Tensor]:
    """Wrong rank (one more, one less), each dimension one short, the wrong dtype, the meta device."""
    faults = {"rank_plus_1": tensor.unsqueeze(0), "rank_minus_1": tensor[0]}
    for dim, size in enumerate(tensor.shape):
        if size >= 2:
            faults[f"dim{dim}_short"] = tensor.narrow(dim, 0, size - 1)
    faults["dtype"] = tensor.to(torch.int64) if tensor.is_floating_point() else tensor.float()
    faults["meta"] = tensor.to("meta")
    return faults


FREE = {
    # sizes the op learns from the argument (no other argument shares them): any size is legal
    ("polar_sample", "features", "dim2_short"),
    ("polar_sample", "features", "dim3_short"),
    ("polar_sample", "features", "dim4_short"),
    *(("polar_to_cartesian", "polar", f"dim{dim}_short") for dim in range(4)),
    ("polar_to_cartesian", "sample_indices", "dim0_short"),
    ("polar_to_cartesian", "sample_indices", "dim1_short"),
    ("depth_splat", "features", "dim4_short"),
    *(("splat_intervals", "point_cells", f"dim{dim}_short") for dim in range(5)),
    ("splat_intervals", "point_cells", "meta"),  # one tensor: on meta the op runs shapes only
}

STRUCTURAL_CASES = [
    (op, name, fault)
    for op, call in VALID.items()
    for name, tensor in tensor_arguments(call).items()
    for fault in structural_faults(tensor)
]


@pytest.mark.parametrize(("op", "name", "fault"), STRUCTURAL_CASES, ids=["-".join(case) for case in STRUCTURAL_CASES])
def test_a_structurally_wrong_argument_is_named_or_legal(op, name, fault):
    call = with_tensor(VALID[op], name, structural_faults(tensor_arguments(VALID[op])[name])[fault])
    function = getattr(ops, op)
    if (op, name, fault) in FREE:
        result = function(**call)
        assert isinstance(result, torch.Tensor | tuple), f"{op} returned {type(result).__name__}"
        return
    arguments = [*tensor_arguments(VALID[op]), *VALID[op]]
    error = expect_named_error(lambda: function(**call), *arguments)
    assert str(error).startswith(f"{op}: "), str(error)


def empty_batch(op: str) -> dict[str, object]:
    """The op's valid call with B = 0 in every batched argument."""
    call = dict(VALID[op])
    if op == "polar_sample":
        call.update({name: call[name][:0] for name in ("features", "lidar2img", "heights", "camera_weights")})
    elif op == "polar_to_cartesian":
        call["polar"] = call["polar"][:0]
    elif op in ("depth_splat", "splat_intervals"):
        call.update({name: call[name][:0] for name in ("depth", "features", "point_cells") if name in call})
        if op == "depth_splat":
            num_angular, num_radial = call["grid_shape"]
            call["intervals"] = ops.splat_intervals(call["point_cells"], num_angular * num_radial)
    else:
        call.update({name: call[name][:0] for name in ("x", "residual")})
    return call


@pytest.mark.parametrize("op", [op for op in VALID if op != "splat_intervals"])
def test_an_empty_batch_gives_an_empty_result(op):
    result = getattr(ops, op)(**empty_batch(op))
    assert result.shape[0] == 0, tuple(result.shape)


def filled(tensor: torch.Tensor, value: float) -> torch.Tensor:
    return torch.full_like(tensor, value)


GEOMETRY = {"polar_sample": ("lidar2img", "cells", "heights"), "polar_to_cartesian": ("sample_indices",)}
"""Coordinates: a non-finite one puts the point outside the image (polar_sample) or gives the cell zero."""
VALUES = {
    "polar_sample": ("features", "camera_weights"),
    "polar_to_cartesian": ("polar",),
    "depth_splat": ("depth", "features"),
    "ring_conv2d": ("x", "weight", "bias", "residual"),
}
"""Values: a non-finite one reaches the output (it is not hidden)."""
NON_FINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}

GEOMETRY_CASES = [(op, name, value) for op, names in GEOMETRY.items() for name in names for value in NON_FINITE]
VALUE_CASES = [(op, name, value) for op, names in VALUES.items() for name in names for value in NON_FINITE]


@pytest.mark.parametrize(("op", "name", "value"), GEOMETRY_CASES)
def test_non_finite_coordinates_read_nothing_and_give_zeros(op, name, value):
    call = dict(VALID[op])
    call[name] = filled(call[name], NON_FINITE[value])
    result = getattr(ops, op)(**call)
    assert torch.equal(result, torch.zeros_like(result)), f"{op}: {name} = {value} must give zeros"


@pytest.mark.parametrize(("op", "name", "value"), VALUE_CASES)
def test_non_finite_values_reach_the_output(op, name, value):
    call = dict(VALID[op])
    call[name] = filled(call[name], NON_FINITE[value])
    result = getattr(ops, op)(**call)
    assert not torch.isfinite(result).all(), f"{op}: {name} = {value} vanished from the output"


@FEW
@given(
    cell=st.tuples(st.integers(0, 5), st.integers(0, 3)),
    axis=st.integers(0, 1),
    value=st.sampled_from(list(NON_FINITE.values())),
)
def test_one_non_finite_index_zeroes_its_cell_only(cell, axis, value):
    polar, indices = VALID["polar_to_cartesian"]["polar"], VALID["polar_to_cartesian"]["sample_indices"].clone()
    expected = ops.polar_to_cartesian(polar, indices)
    indices[cell[0], cell[1], axis] = value
    got = ops.polar_to_cartesian(polar, indices)
    expected[:, :, cell[0], cell[1]] = 0.0
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


@pytest.mark.parametrize("cell", [-7, -1, 20, 2**30])
def test_point_cells_outside_the_grid_are_dropped(cell):
    """Indices: a point whose cell lies outside [0, A*R) adds nothing, as one marked -1 (-1 is the convention)."""
    call = dict(VALID["depth_splat"])
    cells = call["point_cells"].clone()
    cells.view(-1)[::3] = cell
    dropped = cells.clone()
    dropped.view(-1)[::3] = -1
    num_angular, num_radial = call["grid_shape"]
    got = ops.depth_splat(
        **{**call, "point_cells": cells, "intervals": ops.splat_intervals(cells, num_angular * num_radial)}
    )
    expected = ops.depth_splat(
        **{**call, "point_cells": dropped, "intervals": ops.splat_intervals(dropped, num_angular * num_radial)}
    )
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------
# The kernels under the Triton interpreter: memory-safe on non-finite coordinates and bad intervals
# ---------------------------------------------------------------------------------------

KERNEL_SCRIPT = r"""
import math, torch
from polarbev import ops
from polarbev.ops.testing import depth_splat_case, polar_sample_case, polar_to_cartesian_case
from polarbev.reference import polar_to_cartesian as reference_resample

polar, indices = polar_to_cartesian_case(2, 3, (8, 5), (6, 4))
indices[0, 0, 1], indices[1, 2, 0], indices[3, 3, 0], indices[5, 1, 1] = math.nan, math.inf, -math.inf, math.nan
polar.requires_grad_()
with ops.set_backend("triton"):
    got = ops.polar_to_cartesian(polar, indices)
    got.sum().backward()
expected = reference_resample(polar.detach(), indices)
assert torch.equal(got.detach(), expected) or (got.detach() - expected).abs().max() < 1e-5, "resample"
assert bool((got[:, :, 0, 0] == 0).all()) and torch.isfinite(polar.grad).all(), "resample zeros, grads"
with ops.set_backend("triton"):
    ops.set_deterministic(True)
    polar.grad = None
    ops.polar_to_cartesian(polar, indices).sum().backward()
    assert torch.isfinite(polar.grad).all(), "deterministic backward"

case = polar_sample_case(2, 3, (4, 5), 6, 7, (24, 40), hard_cases=False)
for name in ("lidar2img", "cells", "heights"):
    for value in (math.nan, math.inf):
        args = dict(zip(("features", "lidar2img", "cells", "heights", "camera_weights"), case.args()))
        args[name] = torch.full_like(args[name], value)
        with ops.set_backend("triton"):
            out = ops.polar_sample(*args.values(), image_size=case.image_size)
        assert torch.equal(out, torch.zeros_like(out)), (name, value)

splat = depth_splat_case(2, 3, 5, (4, 6), 7, (5, 4))
order, starts = splat.intervals
wild = ops.SplatIntervals(torch.full_like(order, 2**30), torch.flip(starts, [0]) * 7 - 3)
with ops.set_backend("triton"):
    out = ops.depth_splat(splat.depth, splat.features, splat.point_cells, wild, splat.grid_shape)
assert torch.isfinite(out).all() and out.abs().max() == 0, "no point index is in range: nothing is read"
print("KERNELS MEMORY-SAFE")
"""


def test_the_kernels_are_memory_safe_on_non_finite_coordinates_and_bad_intervals():
    pytest.importorskip("triton")
    env = {**os.environ, "TRITON_INTERPRET": "1", "POLARBEV_POISON_OUTPUTS": "1"}
    env.pop("POLARBEV_DEBUG", None)  # the kernels themselves, not the debug value checks
    proc = subprocess.run(
        [sys.executable, "-c", KERNEL_SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, f"status {proc.returncode} (a negative one is a signal)\n{proc.stderr[-4000:]}"
    assert "KERNELS MEMORY-SAFE" in proc.stdout


# ---------------------------------------------------------------------------------------
# The runners: the model, the engine, the ONNX runner, the exported program (built once each)
# ---------------------------------------------------------------------------------------


@dataclass
class Runner:
    call: Callable[[object, object], dict]
    takes_half_images: bool  # the engine converts any floating dtype
    native_calls: Callable[[], int] = lambda: 0


class WatchedSession:
    """An onnxruntime session that counts its runs (an input the runner refuses must never get there)."""

    def __init__(self, session: object) -> None:
        self.session, self.runs = session, 0

    def run(self, *args: object, **kwargs: object) -> object:
        self.runs += 1
        return self.session.run(*args, **kwargs)

    def __getattr__(self, name: str) -> object:
        return getattr(self.session, name)


@pytest.fixture(scope="module")
def model() -> PolarBEV:
    torch.manual_seed(0)
    return PolarBEV(preset("tiny")).eval()


@pytest.fixture(scope="module")
def runners(model, tmp_path_factory) -> dict[str, Runner]:
    images, lidar2img = example_inputs(model.config, batch=2)
    onnx = OnnxPolarBEV(export_onnx(model, tmp_path_factory.mktemp("corpus") / "tiny.onnx", exporter="torchscript"))
    onnx.session = WatchedSession(onnx.session)
    engine = optimize(model, images[:1], lidar2img[:1])

    def eager(images, lidar2img):
        with torch.no_grad():
            return model(images, lidar2img)

    return {
        "model": Runner(eager, False),
        "engine": Runner(engine, True),
        "onnx": Runner(onnx, False, lambda: onnx.session.runs),
        "program": Runner(ProgramPolarBEV(export_program(model, (images, lidar2img))), False),
    }


Fault = tuple[Callable[[tuple[torch.Tensor, torch.Tensor]], tuple[object, object]], tuple[str, ...]]
"""A function of the valid (images, lidar2img) giving the bad pair, and the texts its error may name it by."""


def one_argument(index: int, change: Callable[[torch.Tensor], object]) -> Callable:
    """The pair with argument ``index`` (0: images, 1: lidar2img) replaced by ``change`` of it."""

    def apply(pair: tuple[torch.Tensor, torch.Tensor]) -> tuple[object, object]:
        changed = list(pair)
        changed[index] = change(pair[index])
        return tuple(changed)

    return apply


def with_calibration_entry(value: float) -> Callable:
    """The pair with the matrix of (batch 1, camera 4) all ``value``."""

    def apply(pair: tuple[torch.Tensor, torch.Tensor]) -> tuple[object, object]:
        lidar2img = pair[1].clone()
        lidar2img[1, 4] = value
        return pair[0], lidar2img

    return apply


def runner_faults() -> dict[str, Fault]:
    """Every generated fault of the runners' inputs, derived from the valid pair's shapes."""
    valid = example_inputs(preset("tiny"), batch=2)
    extra_dtypes = {"images": (torch.int32, torch.bool, torch.float16), "lidar2img": (torch.float16, torch.uint8)}
    faults: dict[str, Fault] = {}
    for index, name in enumerate(("images", "lidar2img")):
        for fault in structural_faults(valid[index]):
            change = lambda tensor, fault=fault: structural_faults(tensor)[fault]  # noqa: E731
            faults[f"{name}-{fault}"] = (one_argument(index, change), (name, "camera/batch mismatch"))
        faults[f"{name}-list"] = (one_argument(index, lambda tensor: tensor.tolist()), (name,))
        faults[f"{name}-none"] = (one_argument(index, lambda tensor: None), (name,))
        for dtype in extra_dtypes[name]:
            change = lambda tensor, dtype=dtype: tensor.to(dtype)  # noqa: E731
            faults[f"{name}-{str(dtype).removeprefix('torch.')}"] = (one_argument(index, change), (name,))
    faults["batch_0"] = (lambda pair: (pair[0][:0], pair[1][:0]), ("images must have at least one sample",))
    faults["cameras_5"] = (lambda pair: (pair[0][:, :5], pair[1][:, :5]), ("images must be (B, 6, 3, 64, 128)",))
    for value in NON_FINITE:
        names = ("lidar2img has non-finite entries at (batch, camera) [[1, 4]]",)
        faults[f"lidar2img-{value}"] = (with_calibration_entry(NON_FINITE[value]), names)
    return faults


RUNNER_FAULTS = runner_faults()
RUNNER_CASES = [(runner, fault) for runner in ("model", "engine", "onnx", "program") for fault in RUNNER_FAULTS]


@pytest.mark.parametrize(("runner", "fault"), RUNNER_CASES, ids=["-".join(case) for case in RUNNER_CASES])
def test_a_runner_names_the_wrong_input_before_running(runners, model, runner, fault):
    make, names = RUNNER_FAULTS[fault]
    images, lidar2img = make(example_inputs(model.config, batch=2))
    chosen = runners[runner]
    before = chosen.native_calls()
    if fault == "images-float16" and chosen.takes_half_images:
        outputs = chosen.call(images, lidar2img)
        assert torch.isfinite(outputs["segmentation"].float()).all()
        return
    expect_named_error(lambda: chosen.call(images, lidar2img), *names)
    assert chosen.native_calls() == before, "a refused input reached onnxruntime"


@pytest.mark.parametrize("runner", ["model", "engine", "onnx", "program"])
def test_non_finite_images_reach_the_output(runners, model, runner):
    """Images are not value-checked (that would read every pixel): a NaN pixel shows in the output."""
    images, lidar2img = example_inputs(model.config, batch=1)
    images[0, 2, :, 10:20, 30:40] = math.nan
    segmentation = torch.as_tensor(runners[runner].call(images, lidar2img)["segmentation"])
    assert not torch.isfinite(segmentation).all()


@FEW
@given(
    position=st.tuples(st.integers(0, 1), st.integers(0, 5), st.integers(0, 3), st.integers(0, 3)),
    value=st.sampled_from(list(NON_FINITE.values())),
    runner=st.sampled_from(["model", "engine", "onnx", "program"]),
)
def test_any_non_finite_calibration_entry_is_named(runners, model, position, value, runner):
    images, lidar2img = example_inputs(model.config, batch=2)
    lidar2img[position] = value
    error = expect_named_error(lambda: runners[runner].call(images, lidar2img), "lidar2img has non-finite entries")
    assert f"[[{position[0]}, {position[1]}]]" in str(error)
