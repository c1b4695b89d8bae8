"""The Triton kernels, run on the CPU by the Triton interpreter, equal the reference and the C++ oracle.

Triton decides at kernel-definition time whether to interpret, so the kernels must be imported
with ``TRITON_INTERPRET=1`` already set. This module therefore runs itself in a fresh
``python -m pytest`` subprocess with that variable (and ``POLARBEV_POISON_OUTPUTS=1``: every
kernel output starts as NaN) set; the parent process only launches it and checks the outcome.
Small shapes, float32 and float16 (the interpreter has no bf16 maths and no fp16 atomics).
"""

import itertools
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from kernel_helpers import is_interpreted

INTERPRETING = os.environ.get("TRITON_INTERPRET") == "1"
ROOT = Path(__file__).resolve().parents[1]

if not INTERPRETING:

    def test_kernels_under_the_triton_interpreter():
        pytest.importorskip("triton")
        env = {**os.environ, "TRITON_INTERPRET": "1", "POLARBEV_POISON_OUTPUTS": "1", "POLARBEV_BACKEND": "triton"}
        command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "ignore", __file__]
        proc = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
        report = proc.stdout[-20000:] + proc.stderr[-5000:]
        assert proc.returncode == 0, report
        assert " passed" in proc.stdout and "skipped" not in proc.stdout, report

else:
    from polarbev.kernels import polar_sample as sample_kernels
    from polarbev.kernels import polar_to_cartesian as resample_kernels
    from polarbev.kernels import ring_conv2d as ring_kernels

    from polarbev import ops, reference
    from polarbev.ops.oracle import load_oracle
    from polarbev.ops.testing import (
        away_from_the_relu_kink,
        bad_polar_sample_calls,
        bad_polar_to_cartesian_calls,
        check_deterministic_polar_sample,
        fresh_generator,
        polar_sample_case,
        polar_sample_outputs,
        polar_sample_tolerances,
        polar_to_cartesian_case,
        polar_to_cartesian_outputs,
        polar_to_cartesian_tolerances,
        relative_error,
        ring_conv2d_tolerances,
    )
    from polarbev.ops.tolerance import assert_elementwise_close

    TOLERANCE = {torch.float32: 1e-5, torch.float16: 1e-2}
    IMAGE = (24, 40)

    @pytest.fixture(scope="module")
    def oracle():
        return load_oracle()

    @pytest.fixture(autouse=True)
    def atomic_mode():
        ops.set_deterministic(False)
        yield
        ops.set_deterministic(None)

    def test_kernels_are_interpreted_and_outputs_poisoned():
        kernels = (
            sample_kernels._polar_sample_fwd_kernel,
            resample_kernels._polar_to_cartesian_fwd_kernel,
            ring_kernels._ring_conv2d_fwd_kernel,
        )
        for kernel in kernels:
            assert is_interpreted(kernel)
        assert os.environ["POLARBEV_POISON_OUTPUTS"] == "1"

    def test_ops_call_the_kernels(monkeypatch):
        calls = []
        launcher = sample_kernels.polar_sample_forward

        def spy(*args, **kwargs):
            calls.append(1)
            return launcher(*args, **kwargs)

        monkeypatch.setattr(sample_kernels, "polar_sample_forward", spy)
        case = polar_sample_case(1, 2, (4, 5), 3, 9, IMAGE)
        ops.polar_sample(*case.args(), image_size=case.image_size)
        assert calls == [1]

    def test_a_second_backward_through_the_graph_writes_fresh_gradients():
        """A second backward through the same graph (retain_graph) gets its own gradients, not
        the first one's added into."""
        generator, seed = fresh_generator()
        case = polar_sample_case(2, 3, (4, 6), 10, 31, IMAGE, generator=generator)
        grad_out = torch.randn(2, 31, 10, generator=generator)
        expected = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float64)
        inputs = [t.detach().requires_grad_() for t in (case.features, case.heights, case.camera_weights)]
        features, heights, weights = inputs
        out = ops.polar_sample(features, case.lidar2img, case.cells, heights, weights, image_size=case.image_size)
        first = torch.autograd.grad(out, inputs, grad_out, retain_graph=True)
        second = torch.autograd.grad(out, inputs, grad_out)
        tolerances = polar_sample_tolerances(case, grad_out, expected)
        for name, grad_first, grad_second in zip(("features", "heights", "camera_weights"), first, second, strict=True):
            for grad in (grad_first, grad_second):
                assert relative_error(grad, expected[f"grad_{name}"]) <= TOLERANCE[torch.float32], f"{name} {seed=}"
                assert_elementwise_close(grad, expected[f"grad_{name}"], tolerances[f"grad_{name}"], f"{name} {seed=}")

    @pytest.mark.parametrize("name", list(bad_polar_sample_calls()))
    def test_polar_sample_kernel_path_names_the_wrong_argument(name):
        call, message = bad_polar_sample_calls()[name]
        with pytest.raises(ValueError, match="^" + re.escape(message)):
            call(ops.polar_sample)

    @pytest.mark.parametrize("name", list(bad_polar_to_cartesian_calls()))
    def test_polar_to_cartesian_kernel_path_names_the_wrong_argument(name):
        call, message = bad_polar_to_cartesian_calls()[name]
        with pytest.raises(ValueError, match="^" + re.escape(message)):
            call(ops.polar_to_cartesian)

    SAMPLE_CASES = {
        # name: (batch, cameras, (Hf, Wf), C, P, weights, dtype)
        "b2_n6_c60_p53": (2, 6, (5, 7), 60, 53, True, torch.float32),
        "b1_n1_c16_p37_noweights": (1, 1, (6, 10), 16, 37, False, torch.float32),
        "b2_n6_c24_p45_fp16": (2, 6, (6, 10), 24, 45, True, torch.float16),
        "b1_n1_c60_p70_fp16": (1, 1, (5, 7), 60, 70, True, torch.float16),
    }

    @pytest.mark.parametrize("name", list(SAMPLE_CASES))
    def test_polar_sample_equals_reference_and_oracle(name, oracle):
        batch, cameras, feature_size, channels, points, weights, dtype = SAMPLE_CASES[name]
        generator, seed = fresh_generator()
        case = polar_sample_case(
            batch, cameras, feature_size, channels, points, IMAGE, dtype=dtype, weights=weights, generator=generator
        )
        grad_out = torch.randn(batch, points, channels, generator=generator).to(dtype)
        kernel = polar_sample_outputs(ops.polar_sample, case, grad_out)
        expected = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float64)
        cw = torch.empty(0) if case.camera_weights is None else case.camera_weights
        geometry = (case.lidar2img, case.cells, case.heights, cw, *case.image_size)
        oracle_out = oracle.polar_sample_forward(case.features, *geometry)
        oracle_grads = oracle.polar_sample_backward(grad_out, case.features, *geometry)
        from_oracle = dict(zip(("grad_features", "grad_heights", "grad_camera_weights"), oracle_grads, strict=True))
        from_oracle["out"] = oracle_out
        assert expected["out"].abs().sum() > 0 and expected["grad_heights"].abs().sum() > 0
        input_of = {"grad_heights": case.heights, "grad_camera_weights": case.camera_weights}
        tolerances = polar_sample_tolerances(case, grad_out, expected)
        for key, value in kernel.items():
            assert value.dtype == input_of.get(key, case.features).dtype, key
            assert relative_error(value, expected[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"
            assert_elementwise_close(value, expected[key], tolerances[key], f"{key} seed={seed}")
            assert relative_error(value, from_oracle[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"
            assert relative_error(from_oracle[key], expected[key]) <= 1e-12, f"{key} seed={seed}"

    def test_polar_sample_deterministic_backward_is_repeatable_and_equal():
        generator, seed = fresh_generator()
        case = polar_sample_case(2, 6, (5, 7), 20, 41, IMAGE, generator=generator)
        grad_out = torch.randn(2, 41, 20, generator=generator)
        check_deterministic_polar_sample(case, grad_out, 1e-6, seed)

    def test_deterministic_backward_where_cameras_see_no_point_of_a_block():
        """Points on one ray, ordered as the model orders its polar cells: most cameras see no point
        of a block and the kernels skip them, yet in deterministic mode their tap entries (NaN-poisoned)
        must still be written."""
        ops.set_deterministic(True)
        generator, seed = fresh_generator()
        case = polar_sample_case(1, 6, (5, 7), 8, 40, IMAGE, hard_cases=False, generator=generator)
        angle = 2 * math.pi * torch.rand(1, generator=generator)
        radius = torch.linspace(1.0, 30.0, 40)
        case.cells = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], dim=-1)
        case.heights = case.heights / 6
        grad_out = torch.randn(1, 40, 8, generator=generator)
        kernel = polar_sample_outputs(ops.polar_sample, case, grad_out)
        expected = polar_sample_outputs(reference.polar_sample, case, grad_out, torch.float64)
        assert expected["out"].abs().sum() > 0, f"seed={seed}"
        tolerances = polar_sample_tolerances(case, grad_out, expected)
        for key, value in kernel.items():
            assert relative_error(value, expected[key]) <= TOLERANCE[torch.float32], f"{key} seed={seed}"
            assert_elementwise_close(value, expected[key], tolerances[key], f"{key} seed={seed}")

    RESAMPLE_CASES = {
        # name: (batch, C, (A, R), (X, Y), dtype)
        "b2_c5_a13_r7": (2, 5, (13, 7), (11, 9), torch.float32),
        "b1_c60_a16_r2": (1, 60, (16, 2), (7, 5), torch.float32),
        "b1_c3_a5_r1": (1, 3, (5, 1), (6, 4), torch.float32),
        "b2_c6_a12_r9_fp16": (2, 6, (12, 9), (10, 7), torch.float16),
    }

    @pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
    @pytest.mark.parametrize("name", list(RESAMPLE_CASES))
    def test_polar_to_cartesian_equals_reference_and_oracle(name, deterministic, oracle):
        batch, channels, polar_size, output_size, dtype = RESAMPLE_CASES[name]
        generator, seed = fresh_generator()
        polar, indices = polar_to_cartesian_case(
            batch, channels, polar_size, output_size, dtype=dtype, generator=generator
        )
        grad_out = torch.randn(batch, channels, *output_size, generator=generator).to(dtype)
        ops.set_deterministic(deterministic)
        kernel = polar_to_cartesian_outputs(ops.polar_to_cartesian, polar, indices, grad_out)
        expected = polar_to_cartesian_outputs(reference.polar_to_cartesian, polar, indices, grad_out, torch.float64)
        from_oracle = {
            "out": oracle.polar_to_cartesian_forward(polar, indices),
            "grad_polar": oracle.polar_to_cartesian_backward(grad_out, indices, *polar_size),
        }
        tolerances = polar_to_cartesian_tolerances(indices, polar, grad_out, expected)
        for key, value in kernel.items():
            assert value.dtype == dtype, key
            assert relative_error(value, expected[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"
            assert_elementwise_close(value, expected[key], tolerances[key], f"{key} seed={seed}")
            assert relative_error(value, from_oracle[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"

    def test_opcheck_with_the_kernels():
        case = polar_sample_case(1, 2, (4, 5), 6, 13, IMAGE)
        features, heights, weights = (t.requires_grad_() for t in (case.features, case.heights, case.camera_weights))
        args = (features, case.lidar2img, case.cells, heights, weights, list(case.image_size))
        torch.library.opcheck(torch.ops.polarbev.polar_sample, args)
        grad_out = torch.randn(1, 13, 6)
        for deterministic in (False, True):
            tensors = [a.detach() for a in args[:5]]
            torch.library.opcheck(
                torch.ops.polarbev.polar_sample_backward, (grad_out, tensors, list(case.image_size), deterministic)
            )
        polar, indices = polar_to_cartesian_case(1, 3, (6, 4), (5, 4))
        torch.library.opcheck(torch.ops.polarbev.polar_to_cartesian, (polar.requires_grad_(), indices))
        backward_args = (torch.randn(1, 3, 5, 4), indices, [1, 3, 6, 4], torch.float32)
        for deterministic in (False, True):
            torch.library.opcheck(torch.ops.polarbev.polar_to_cartesian_backward, (*backward_args, deterministic))

    # ring_conv2d: the kernel's single interpreter tile is BLOCK_M 128 x BLOCK_N 64 x BLOCK_K 32, so
    # these shapes leave partial blocks everywhere and the last one spans several of each.
    RING_SHAPES = {
        # name: (batch, C_in, C_out, (kh, kw), (A, R))
        "k1_c5_o6": (2, 5, 6, (1, 1), (9, 7)),
        "k3_c20_o33": (2, 20, 33, (3, 3), (9, 7)),
        "k7_c5_o6": (2, 5, 6, (7, 7), (9, 7)),
        "k3x5_c20_o33": (2, 20, 33, (3, 5), (9, 7)),
        "k7_c5_o6_a4": (2, 5, 6, (7, 7), (4, 7)),  # the wrap pad of 3 rows is close to A = 4
        "k7_c5_o6_a3": (1, 5, 6, (7, 7), (3, 5)),  # pad = A: every row is wrapped in on both sides
        "k3_c40_o70_a13_r11": (1, 40, 70, (3, 3), (13, 11)),  # 2 M blocks (at stride 1), 2 N blocks, 2 K chunks
    }
    RING_EPILOGUES = list(itertools.product([False, True], repeat=3))  # (bias, residual, relu)

    def ring_inputs(shape, stride, dtype, generator):
        """x, weight, bias and residual of a ``RING_SHAPES`` entry in ``dtype`` (contiguous)."""
        batch, in_channels, out_channels, kernel, (angular, radial) = shape
        out_size = ((angular - 1) // stride + 1, (radial - 1) // stride + 1)
        scale = 1 / math.sqrt(in_channels * kernel[0] * kernel[1])  # outputs of about unit size
        x = torch.randn(batch, in_channels, angular, radial, generator=generator)
        weight = torch.randn(out_channels, in_channels, *kernel, generator=generator) * scale
        bias = torch.randn(out_channels, generator=generator)
        residual = torch.randn(batch, out_channels, *out_size, generator=generator)
        return tuple(t.to(dtype) for t in (x, weight, bias, residual))

    def check_ring_conv2d(oracle, inputs, stride, epilogue, circular, channels_last, label):
        """``ops.ring_conv2d`` (the kernel) on ``inputs`` against the float64 reference and the oracle."""
        x, weight, bias, residual = inputs
        with_bias, with_residual, relu = epilogue
        if channels_last:
            x, weight, residual = (t.contiguous(memory_format=torch.channels_last) for t in (x, weight, residual))
        bias, residual = (bias if with_bias else None), (residual if with_residual else None)
        out = ops.ring_conv2d(x, weight, bias, stride=stride, residual=residual, relu=relu, circular=circular)
        expected = reference.ring_conv2d(
            x.double(),
            weight.double(),
            None if bias is None else bias.double(),
            stride=stride,
            residual=None if residual is None else residual.double(),
            relu=relu,
            circular=circular,
        )
        empty = torch.empty(0)
        extras = (empty if bias is None else bias, empty if residual is None else residual)
        from_oracle = oracle.ring_conv2d_forward(x, weight, *extras, stride, relu, circular)
        label = f"{label} bias={with_bias} residual={with_residual} relu={relu} channels_last={channels_last}"
        assert out.shape == expected.shape and out.dtype == x.dtype, label
        assert out.is_contiguous(memory_format=torch.channels_last), label  # the layout the fake states
        assert not out.isnan().any(), f"unwritten (poisoned) outputs: {label}"
        assert expected.abs().sum() > 0, label
        tolerance = TOLERANCE[x.dtype]
        assert relative_error(out, expected) <= tolerance, label
        inputs = {"x": x, "weight": weight, "bias": bias, "residual": residual}
        assert_elementwise_close(out, expected, ring_conv2d_tolerances(inputs, stride, circular)["out"], label)
        assert relative_error(out, from_oracle) <= tolerance, label
        assert relative_error(from_oracle, expected) <= 1e-12, label

    RING_FORWARD_CASES = [
        pytest.param(name, stride, circular, dtype, id=f"{name}-s{stride}-{'circular' if circular else 'zeros'}-{tag}")
        for name in RING_SHAPES
        for stride, circular, dtype, tag in [
            (1, True, torch.float32, "fp32"),
            (1, False, torch.float32, "fp32"),
            (2, True, torch.float32, "fp32"),
            (2, False, torch.float32, "fp32"),
            (1, False, torch.float16, "fp16"),  # float16 changes no indexing: half of the grid
            (2, True, torch.float16, "fp16"),
        ]
    ]

    @pytest.mark.parametrize(("name", "stride", "circular", "dtype"), RING_FORWARD_CASES)
    def test_ring_conv2d_equals_reference_and_oracle(name, stride, circular, dtype, oracle):
        """Every shape, stride and padding with the whole epilogue on (channels-last inputs) and off
        (contiguous inputs); float16 against the float64 reference of the same rounded inputs."""
        generator, seed = fresh_generator()
        inputs = ring_inputs(RING_SHAPES[name], stride, dtype, generator)
        for epilogue, channels_last in [((True, True, True), True), ((False, False, False), False)]:
            check_ring_conv2d(oracle, inputs, stride, epilogue, circular, channels_last, f"seed={seed}")

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float16], ids=["fp32", "fp16"])
    @pytest.mark.parametrize("stride", [1, 2])
    def test_ring_conv2d_every_epilogue_equals_reference_and_oracle(stride, dtype, oracle):
        generator, seed = fresh_generator()
        inputs = ring_inputs(RING_SHAPES["k3_c20_o33"], stride, dtype, generator)
        for index, epilogue in enumerate(RING_EPILOGUES):
            channels_last = index % 3 == 0  # so bias, residual and relu each meet both layouts, on and off
            check_ring_conv2d(oracle, inputs, stride, epilogue, True, channels_last, f"seed={seed}")

    def test_ops_ring_conv2d_calls_the_kernel(monkeypatch):
        calls = []
        launcher = ring_kernels.ring_conv2d_forward

        def spy(*args, **kwargs):
            calls.append(kwargs.get("poison"))
            return launcher(*args, **kwargs)

        monkeypatch.setattr(ring_kernels, "ring_conv2d_forward", spy)
        x, weight = torch.randn(1, 3, 6, 5), torch.randn(4, 3, 3, 3)
        ops.ring_conv2d(x, weight)
        ops.ring_conv2d(x.requires_grad_(), weight.requires_grad_(), relu=True)  # backend triton: training too
        assert calls == [True, True]

    @pytest.mark.parametrize("circular", [True, False], ids=["circular", "zeros"])
    @pytest.mark.parametrize("stride", [1, 2])
    @pytest.mark.parametrize("relu", [False, True], ids=["linear", "relu"])
    def test_ring_conv2d_kernel_path_gradients_equal_the_reference(relu, stride, circular):
        generator, seed = fresh_generator()
        inputs = ring_inputs(RING_SHAPES["k3_c20_o33"], stride, torch.float32, generator)
        inputs = (*inputs[:3], away_from_the_relu_kink(*inputs, stride, circular))
        grad_out = torch.randn(inputs[3].shape, generator=generator)

        def outputs(function, dtype):
            leaves = [t.to(dtype).detach().requires_grad_() for t in inputs]
            x, weight, bias, residual = leaves
            out = function(x, weight, bias, stride=stride, residual=residual, relu=relu, circular=circular)
            grads = torch.autograd.grad(out, leaves, grad_out.to(dtype))
            return out, grads

        out, grads = outputs(ops.ring_conv2d, torch.float32)
        assert "polarbev_ring_conv2d" in type(out.grad_fn).__name__, "the registered op must own the graph"
        expected_out, expected_grads = outputs(reference.ring_conv2d, torch.float64)
        tolerances = ring_conv2d_tolerances(dict(zip(("x", "weight", "bias", "residual"), inputs, strict=True)),
                                            stride, circular, grad_out)  # fmt: skip
        assert relative_error(out, expected_out) <= TOLERANCE[torch.float32], f"out seed={seed}"
        assert_elementwise_close(out, expected_out, tolerances["out"], f"out seed={seed}")
        for name, grad, expected in zip(("x", "weight", "bias", "residual"), grads, expected_grads, strict=True):
            assert grad.dtype == torch.float32 and grad.shape == expected.shape, name
            assert relative_error(grad, expected) <= TOLERANCE[torch.float32], f"grad_{name} seed={seed}"
            assert_elementwise_close(grad, expected, tolerances[f"grad_{name}"], f"grad_{name} seed={seed}")

    RING_X, RING_W = (2, 3, 8, 5), (4, 3, 3, 3)
    RING_CASES = {
        # name: (x shape, weight shape, bias shape or None, stride, residual shape or None, circular, message),
        # as in tests/test_op_checks.py, plus the angular axis too short to wrap and the dtypes
        "x_3d": ((3, 8, 5), RING_W, None, 1, None, True, "x must be (B, C_in, A, R), got (3, 8, 5)"),
        "weight_channels": (
            RING_X, (4, 2, 3, 3), None, 1, None, True, "weight must be (C_out, C_in, kh, kw) = (?, 3, ?, ?)"
        ),
        "weight_even": (RING_X, (4, 3, 2, 3), None, 1, None, True, "weight must have odd kernel sizes, got 2x3"),
        "bias": (RING_X, RING_W, (5,), 1, None, True, "bias must be (C_out) = (4), got (5,)"),
        "stride": (RING_X, RING_W, None, 0, None, True, "stride must be a positive integer, got 0"),
        "residual": (
            RING_X, RING_W, None, 2, (2, 4, 8, 5), True, "residual must be (B, C_out, A_out, R_out) = (2, 4, 4, 3)"
        ),
        "pad_over_a": (
            (2, 3, 2, 5), (4, 3, 7, 3), None, 1, None, True,
            "a 7x3 ring convolution wraps 3 rows and needs an angular axis (x's dim -2) of at least 3, got 2",
        ),
    }  # fmt: skip

    @pytest.mark.parametrize("name", list(RING_CASES))
    def test_ring_conv2d_kernel_path_names_the_wrong_argument(name):
        x_shape, weight_shape, bias_shape, stride, residual_shape, circular, message = RING_CASES[name]
        bias = None if bias_shape is None else torch.randn(bias_shape)
        residual = None if residual_shape is None else torch.randn(residual_shape)
        x, weight = torch.randn(x_shape), torch.randn(weight_shape)
        for function in (reference.ring_conv2d, ops.ring_conv2d):
            with pytest.raises(ValueError, match="^" + re.escape("ring_conv2d: " + message)):
                function(x, weight, bias, stride=stride, residual=residual, circular=circular)

    @pytest.mark.parametrize("name", ["weight", "bias", "residual"])
    def test_ring_conv2d_kernel_path_refuses_a_second_dtype(name):
        """The launcher would cast a float16 weight to x's dtype (and read any bias or residual), while
        the reference's conv2d refuses it: both must refuse it by name."""
        generator, _ = fresh_generator()
        x, weight, bias, residual = ring_inputs(RING_SHAPES["k3_c20_o33"], 1, torch.float32, generator)
        arguments = {"weight": weight, "bias": bias, "residual": residual}
        arguments[name] = arguments[name].half()
        message = f"ring_conv2d: {name} must have x's dtype torch.float32, got torch.float16"
        for function in (reference.ring_conv2d, ops.ring_conv2d):
            with pytest.raises(ValueError, match="^" + re.escape(message)):
                function(x, **arguments)

    def test_ring_conv2d_kernel_zero_pads_an_angular_axis_shorter_than_its_padding(oracle):
        """Without the wrap a pad larger than A is plain zero padding, which the kernel takes; with it, a ValueError."""
        generator, seed = fresh_generator()
        x = torch.randn(2, 3, 2, 5, generator=generator)
        weight = torch.randn(4, 3, 7, 3, generator=generator)
        with pytest.raises(ValueError, match=re.escape("of at least 3, got 2")):
            ops.ring_conv2d(x, weight)
        for stride in (1, 2):
            out = ops.ring_conv2d(x, weight, stride=stride, circular=False)
            expected = reference.ring_conv2d(x.double(), weight.double(), stride=stride, circular=False)
            from_oracle = oracle.ring_conv2d_forward(x, weight, torch.empty(0), torch.empty(0), stride, False, False)
            assert not out.isnan().any() and out.shape == expected.shape, f"{stride=}"
            assert relative_error(out, expected) <= TOLERANCE[torch.float32], f"{stride=} seed={seed}"
            assert relative_error(out, from_oracle) <= TOLERANCE[torch.float32], f"{stride=} seed={seed}"

    def test_ring_conv2d_opcheck_with_the_kernel():
        generator, _ = fresh_generator()
        x, weight, bias, residual = (
            t.requires_grad_() for t in ring_inputs((1, 5, 6, (3, 3), (7, 5)), 2, torch.float32, generator)
        )
        torch.library.opcheck(torch.ops.polarbev.ring_conv2d, (x, weight, bias, 2, residual, True, True))
        torch.library.opcheck(torch.ops.polarbev.ring_conv2d, (x, weight, None, 1, None, False, False))
