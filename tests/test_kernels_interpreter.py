"""The Triton kernels, run on the CPU by the Triton interpreter, equal the reference and the C++ oracle.

Triton decides at kernel-definition time whether to interpret, so the kernels must be imported
with ``TRITON_INTERPRET=1`` already set. This module therefore runs itself in a fresh
``python -m pytest`` subprocess with that variable (and ``POLARBEV_POISON_OUTPUTS=1``: every
kernel output starts as NaN) set; the parent process only launches it and checks the outcome.
Small shapes, float32 and float16 (the interpreter has no bf16 maths and no fp16 atomics).
"""

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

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

    from polarbev import ops, reference
    from polarbev.ops.oracle import load_oracle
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
        kernels = (sample_kernels._polar_sample_fwd_kernel, resample_kernels._polar_to_cartesian_fwd_kernel)
        for kernel in kernels:
            while type(kernel).__name__ in ("Autotuner", "Heuristics"):
                kernel = kernel.fn
            assert type(kernel).__name__ == "InterpretedFunction"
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
        for name, grad_first, grad_second in zip(("features", "heights", "camera_weights"), first, second, strict=True):
            for grad in (grad_first, grad_second):
                assert relative_error(grad, expected[f"grad_{name}"]) <= TOLERANCE[torch.float32], f"{name} {seed=}"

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
        for key, value in kernel.items():
            assert value.dtype == input_of.get(key, case.features).dtype, key
            assert relative_error(value, expected[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"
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
        for key, value in kernel.items():
            assert relative_error(value, expected[key]) <= TOLERANCE[torch.float32], f"{key} seed={seed}"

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
        for key, value in kernel.items():
            assert value.dtype == dtype, key
            assert relative_error(value, expected[key]) <= TOLERANCE[dtype], f"{key} seed={seed}"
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
