"""Backend selection, the deterministic switch and the torch.library registration (CPU, reference impls)."""

import importlib
import types

import pytest
import torch

from polarbev import ops, reference, runtime
from polarbev.ops.testing import (
    fresh_generator,
    polar_sample_case,
    polar_sample_outputs,
    polar_to_cartesian_case,
    polar_to_cartesian_outputs,
    relative_error,
)

IMAGE = (24, 40)


@pytest.fixture
def sample_case():
    return polar_sample_case(2, 3, (5, 7), 6, 17, IMAGE, generator=torch.Generator().manual_seed(5))


def test_backend_names(monkeypatch):
    monkeypatch.delenv("POLARBEV_BACKEND", raising=False)
    assert ops.backend() == "auto"
    monkeypatch.setenv("POLARBEV_BACKEND", "cuda")
    with pytest.raises(ValueError, match="POLARBEV_BACKEND"):
        ops.backend()


def test_set_backend_overrides_the_environment_and_restores(monkeypatch):
    monkeypatch.setenv("POLARBEV_BACKEND", "triton")
    with ops.set_backend("reference"):
        assert ops.backend() == "reference"
        with ops.set_backend("auto"):
            assert ops.backend() == "auto"
        assert ops.backend() == "reference"
    assert ops.backend() == "triton"
    with pytest.raises(ValueError, match="set_backend"), ops.set_backend("cuda"):
        pass
    with pytest.raises(KeyError), ops.set_backend("reference"):
        raise KeyError("restored on errors too")
    assert ops.backend() == "triton"


@pytest.mark.parametrize("name", ["auto", "reference"])
def test_cpu_tensors_use_the_reference(monkeypatch, sample_case, name):
    monkeypatch.setenv("POLARBEV_BACKEND", name)
    assert not runtime.use_kernels(sample_case.features)
    features = sample_case.features.detach().requires_grad_()
    args = (features, *sample_case.args()[1:])
    out = ops.polar_sample(*args, image_size=IMAGE)
    assert "polarbev" not in type(out.grad_fn).__name__  # the registered op's node is GeneratedBackwardFor_polarbev_*
    torch.testing.assert_close(out, reference.polar_sample(*sample_case.args(), image_size=IMAGE))


def test_forced_triton_refuses_cpu_tensors_outside_the_interpreter(monkeypatch, sample_case):
    monkeypatch.setenv("POLARBEV_BACKEND", "triton")
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        ops.polar_sample(*sample_case.args(), image_size=IMAGE)


def test_float64_never_goes_to_the_kernels(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    assert not runtime.kernels_run_on(torch.zeros(2, dtype=torch.float64))
    assert runtime.kernels_run_on(torch.zeros(2, dtype=torch.float16)) == runtime.TRITON_AVAILABLE


def test_runtime_switches_read_the_environment(monkeypatch, tmp_path):
    for name in ("POLARBEV_DEBUG", "POLARBEV_POISON_OUTPUTS", "POLARBEV_CACHE", "POLARBEV_TEST_SEED"):
        monkeypatch.delenv(name, raising=False)
    assert not runtime.debug_checks() and not runtime.poison_outputs() and runtime.test_seed() is None
    assert runtime.cache_dir().name == "polarbev"
    monkeypatch.setenv("POLARBEV_DEBUG", "1")
    monkeypatch.setenv("POLARBEV_POISON_OUTPUTS", "1")
    monkeypatch.setenv("POLARBEV_CACHE", str(tmp_path))
    monkeypatch.setenv("POLARBEV_TEST_SEED", "1234")
    assert runtime.debug_checks() and runtime.poison_outputs()
    assert runtime.cache_dir() == tmp_path and runtime.test_seed() == 1234
    monkeypatch.setenv("POLARBEV_TEST_SEED", "x")
    with pytest.raises(ValueError, match="POLARBEV_TEST_SEED"):
        runtime.test_seed()


def test_deterministic_switch(monkeypatch):
    monkeypatch.delenv("POLARBEV_DETERMINISTIC", raising=False)
    try:
        assert not ops.deterministic()
        monkeypatch.setenv("POLARBEV_DETERMINISTIC", "1")
        assert ops.deterministic()
        ops.set_deterministic(False)
        assert not ops.deterministic()
        ops.set_deterministic(None)
        monkeypatch.delenv("POLARBEV_DETERMINISTIC")
        torch.use_deterministic_algorithms(True)
        assert ops.deterministic()
    finally:
        torch.use_deterministic_algorithms(False)
        ops.set_deterministic(None)


def test_opcheck_polar_sample(sample_case):
    for weights in (sample_case.camera_weights, None):
        features, heights = sample_case.features.requires_grad_(), sample_case.heights.requires_grad_()
        w = None if weights is None else weights.requires_grad_()
        args = (features, sample_case.lidar2img, sample_case.cells, heights, w, list(IMAGE))
        torch.library.opcheck(torch.ops.polarbev.polar_sample, args)


def test_opcheck_polar_to_cartesian():
    polar, indices = polar_to_cartesian_case(2, 3, (8, 5), (6, 4))
    torch.library.opcheck(torch.ops.polarbev.polar_to_cartesian, (polar.requires_grad_(), indices))


def test_ops_under_torch_compile_match_the_reference(sample_case):
    def sample(*args, image_size):
        out = torch.ops.polarbev.polar_sample(*args, list(image_size))
        return out * 2

    compiled = torch.compile(sample, backend="aot_eager", fullgraph=True)
    grad_out = torch.randn(2, 17, 6, dtype=torch.float64)
    got = polar_sample_outputs(compiled, sample_case, grad_out)
    expected = polar_sample_outputs(lambda *a, image_size: 2 * reference.polar_sample(*a, image_size=image_size),
                                    sample_case, grad_out)  # fmt: skip
    for key in expected:
        assert relative_error(got[key], expected[key]) < 1e-6, key

    polar, indices = polar_to_cartesian_case(1, 2, (7, 4), (5, 3))
    grad_out = torch.randn(1, 2, 5, 3)
    resample = torch.compile(torch.ops.polarbev.polar_to_cartesian, backend="aot_eager", fullgraph=True)
    got = polar_to_cartesian_outputs(resample, polar, indices, grad_out)
    expected = polar_to_cartesian_outputs(reference.polar_to_cartesian, polar, indices, grad_out)
    for key in expected:
        assert relative_error(got[key], expected[key]) < 1e-6, key


def ring_inputs(stride: int, seed: int = 7, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, ...]:
    """x (2, 5, 9, 7), weight (6, 5, 3, 3), bias (6,) and the residual of ``stride``, with requires_grad."""
    generator = torch.Generator().manual_seed(seed)
    out_size = (8 // stride + 1, 6 // stride + 1)
    tensors = (
        torch.randn(2, 5, 9, 7, generator=generator),
        torch.randn(6, 5, 3, 3, generator=generator) / 4,
        torch.randn(6, generator=generator),
        torch.randn(2, 6, *out_size, generator=generator),
    )
    return tuple(t.to(dtype).requires_grad_() for t in tensors)


RING_EPILOGUES = {
    # name: (bias, residual, relu)
    "plain": (False, False, False),
    "relu": (False, False, True),
    "bias_relu": (True, False, True),
    "residual": (False, True, False),
    "all": (True, True, True),
}


@pytest.mark.parametrize(("stride", "circular"), [(1, True), (2, False)], ids=["s1_circular", "s2_zeros"])
@pytest.mark.parametrize("epilogue", list(RING_EPILOGUES))
def test_opcheck_ring_conv2d(epilogue, stride, circular):
    with_bias, with_residual, relu = RING_EPILOGUES[epilogue]
    x, weight, bias, residual = ring_inputs(stride)
    args = (x, weight, bias if with_bias else None, stride, residual if with_residual else None, relu, circular)
    torch.library.opcheck(torch.ops.polarbev.ring_conv2d, args)


def ring_outputs(function, inputs: tuple[torch.Tensor, ...], grad_out: torch.Tensor) -> list[torch.Tensor]:
    """``function(x, weight, bias, residual)``'s output and its gradients for x, weight, bias, residual."""
    leaves = [t.detach().requires_grad_() for t in inputs]
    out = function(*leaves)
    return [out.detach(), *torch.autograd.grad(out, leaves, grad_out)]


@pytest.mark.parametrize("relu", [False, True], ids=["linear", "relu"])
def test_ring_conv2d_under_torch_compile_matches_the_reference(relu):
    def ring(x, weight, bias, residual):
        return torch.ops.polarbev.ring_conv2d(x, weight, bias, 2, residual, relu, True) * 2

    def expected_ring(x, weight, bias, residual):
        return 2 * reference.ring_conv2d(x, weight, bias, stride=2, residual=residual, relu=relu)

    inputs = ring_inputs(2)
    grad_out = torch.randn(inputs[3].shape, generator=torch.Generator().manual_seed(3))
    compiled = torch.compile(ring, backend="aot_eager", fullgraph=True)
    got = ring_outputs(compiled, inputs, grad_out)
    expected = ring_outputs(expected_ring, inputs, grad_out)
    for name, value, reference_value in zip(("out", "x", "weight", "bias", "residual"), got, expected, strict=True):
        assert value.shape == reference_value.shape, name
        assert relative_error(value, reference_value) < 1e-6, name


class RegisteredRingConv(torch.nn.Module):
    """A 3x3 stride-2 ring conv with the whole epilogue, through the registered op."""

    def __init__(self) -> None:
        super().__init__()
        _, weight, bias, _ = ring_inputs(2)
        self.weight = torch.nn.Parameter(weight.detach())
        self.bias = torch.nn.Parameter(bias.detach())

    def forward(self, x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        return torch.ops.polarbev.ring_conv2d(x, self.weight, self.bias, 2, residual, True, True)


def test_torch_export_of_ring_conv2d():
    module = RegisteredRingConv().eval().requires_grad_(False)
    x, _, _, residual = (t.detach() for t in ring_inputs(2, seed=11))
    program = torch.export.export(module, (x, residual))
    targets = [str(node.target) for node in program.graph.nodes if node.op == "call_function"]
    assert any("polarbev.ring_conv2d" in target for target in targets), targets
    out = program.module()(x, residual)
    expected = reference.ring_conv2d(x, module.weight, module.bias, stride=2, residual=residual, relu=True)
    assert out.shape == expected.shape == (2, 6, 5, 4)
    assert relative_error(out, expected) < 1e-6
    x2, _, _, residual2 = (t.detach() for t in ring_inputs(2, seed=12))  # the program is not tied to its example
    expected2 = reference.ring_conv2d(x2, module.weight, module.bias, stride=2, residual=residual2, relu=True)
    assert relative_error(program.module()(x2, residual2), expected2) < 1e-6


def from_registered_op(out: torch.Tensor) -> bool:
    """Whether ``out`` came out of ``torch.ops.polarbev.ring_conv2d`` (its autograd node)."""
    return "polarbev_ring_conv2d" in type(out.grad_fn).__name__


@pytest.fixture
def ring_kernel_spy(monkeypatch):
    """The ring conv's kernel launcher replaced by a spy (that runs the reference), and CPU tensors
    made kernel-eligible as in the interpreter, so that any route to the kernel shows in ``calls``."""
    calls = []

    def launcher(x, weight, bias, stride, residual, relu, circular, *, poison=False):
        calls.append(stride)
        out = reference.ring_conv2d(x, weight, bias, stride=stride, residual=residual, relu=relu, circular=circular)
        return out.contiguous(memory_format=torch.channels_last)

    module = importlib.import_module("polarbev.ops.ring_conv2d")  # polarbev.ops.ring_conv2d is the function
    monkeypatch.setattr(module, "_kernels", lambda: types.SimpleNamespace(ring_conv2d_forward=launcher))
    monkeypatch.setattr(runtime, "TRITON_AVAILABLE", True)
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    monkeypatch.delenv("POLARBEV_BACKEND", raising=False)
    return calls


def test_the_spy_sees_the_kernel_under_backend_triton(ring_kernel_spy):
    """The control of the next two tests: the spy does see a kernel call."""
    x, weight, bias, residual = ring_inputs(1)
    with ops.set_backend("triton"):
        ops.ring_conv2d(x, weight, bias, residual=residual, relu=True)
    assert ring_kernel_spy == [1]


@pytest.mark.parametrize("how", ["environment", "set_backend"])
def test_backend_reference_keeps_ring_conv2d_on_the_reference(monkeypatch, ring_kernel_spy, how):
    x, weight, bias, residual = ring_inputs(2)
    if how == "environment":
        monkeypatch.setenv("POLARBEV_BACKEND", "reference")
        out = ops.ring_conv2d(x, weight, bias, stride=2, residual=residual, relu=True)
    else:
        monkeypatch.setenv("POLARBEV_BACKEND", "triton")  # set_backend overrides the environment
        with ops.set_backend("reference"):
            out = ops.ring_conv2d(x, weight, bias, stride=2, residual=residual, relu=True)
    assert ring_kernel_spy == []
    assert out.grad_fn is not None and not from_registered_op(out)  # the reference's graph
    torch.testing.assert_close(out, reference.ring_conv2d(x, weight, bias, stride=2, residual=residual, relu=True))


@pytest.mark.parametrize("grad", [False, True], ids=["inference", "training"])
def test_backend_auto_runs_the_reference_for_cpu_tensors(ring_kernel_spy, grad):
    x, weight, bias, residual = ring_inputs(1)
    assert ops.backend() == "auto"
    with torch.set_grad_enabled(grad):
        out = ops.ring_conv2d(x, weight, bias, residual=residual, relu=True, circular=False)
    assert ring_kernel_spy == []
    assert (out.grad_fn is not None) == grad
    if grad:
        assert not from_registered_op(out)
    expected = reference.ring_conv2d(x, weight, bias, residual=residual, relu=True, circular=False)
    torch.testing.assert_close(out, expected)


def test_backend_auto_keeps_training_on_the_reference_unless_kernel_in_training(monkeypatch, ring_kernel_spy):
    """Backend auto where the kernels take the tensors (CUDA, faked here): inference runs the kernel,
    a wanted gradient the reference, unless ``KERNEL_IN_TRAINING``."""
    module = importlib.import_module("polarbev.ops.ring_conv2d")
    monkeypatch.setattr(runtime, "use_kernels", lambda tensor: True)
    x, weight, bias, residual = ring_inputs(1)
    with torch.no_grad():
        ops.ring_conv2d(x, weight, bias, residual=residual, relu=True)
    assert ring_kernel_spy == [1]
    monkeypatch.setattr(module, "KERNEL_IN_TRAINING", False)
    out = ops.ring_conv2d(x, weight, bias, residual=residual, relu=True)
    assert ring_kernel_spy == [1] and not from_registered_op(out)
    out = ops.ring_conv2d(x.detach(), weight.detach(), bias.detach(), residual=residual, relu=True)  # residual's
    assert ring_kernel_spy == [1] and out.grad_fn is not None and not from_registered_op(out)
    monkeypatch.setattr(module, "KERNEL_IN_TRAINING", True)
    out = ops.ring_conv2d(x, weight, bias, residual=residual, relu=True)
    assert ring_kernel_spy == [1, 1] and from_registered_op(out)
    with ops.set_backend("triton"):  # backend triton runs the kernel in training whatever KERNEL_IN_TRAINING says
        monkeypatch.setattr(module, "KERNEL_IN_TRAINING", False)
        ops.ring_conv2d(x, weight, bias, residual=residual, relu=True)
    assert ring_kernel_spy == [1, 1, 1]


def test_the_ring_conv2d_wrapper_compiles_without_graph_breaks_and_follows_autocast():
    """``ops.ring_conv2d`` (the model's entry point, with its autocast cast) traces in one graph, so
    a compiled model is not split at every ring conv; under CPU autocast it computes in bfloat16."""
    generator, _ = fresh_generator()
    x, weight = torch.randn(1, 4, 9, 7, generator=generator), torch.randn(5, 4, 3, 3, generator=generator)
    compiled = torch.compile(lambda x, w: ops.ring_conv2d(x, w, relu=True), fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(x, weight), reference.ring_conv2d(x, weight, relu=True))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert compiled(x, weight).dtype == torch.bfloat16
