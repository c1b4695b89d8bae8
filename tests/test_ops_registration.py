"""Backend selection, the deterministic switch and the torch.library registration (CPU, reference impls)."""

import pytest
import torch

from polarbev import ops, reference, runtime
from polarbev.ops.testing import (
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
    out = ops.polar_sample(*sample_case.args(), image_size=IMAGE)
    assert out.grad_fn is None or "Custom" not in type(out.grad_fn).__name__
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
