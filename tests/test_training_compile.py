"""The compiled training step: the model's forward traces whole, a compiled run learns as an eager
one does, resumes bit-exactly, and says that it compiles.

On the CPU the step compiles with AOTAutograd and no code generation (``aot_eager``, see
:data:`polarbev.training.step.CPU_COMPILE_BACKEND`); the ``gpu`` tests compile with inductor."""

import copy
import logging
import os
import signal
import statistics

import pytest
import torch
from test_training import TINY_CAMERA_SIZE, assert_same_weights, final_weights, losses_by_step, tiny_config

from polarbev import PolarBEV, preset
from polarbev.losses import PolarBEVLoss
from polarbev.ops.testing import fresh_generator
from polarbev.runtime import set_deterministic
from polarbev.training import train
from polarbev.training.step import compile_backend, compile_by_default

pytestmark = pytest.mark.slow

CUDA = pytest.param(
    "cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]
)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    from polarbev.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("synthetic")
    return write_synthetic_dataset(
        root, num_scenes=10, samples_per_scene=6, seed=1, image_size=TINY_CAMERA_SIZE, workers=2, progress=False
    )


def random_batch(config, batch: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    from polarbev.geometry import ring_rig_lidar2img

    image = config.image
    images = torch.randint(0, 256, (batch, config.model.num_cameras, 3, image.height, image.width), generator=generator)
    lidar2img = ring_rig_lidar2img(config.model.num_cameras, (image.height, image.width)).expand(batch, -1, -1, -1)
    return images.to(torch.uint8), lidar2img.contiguous()


def random_targets(config, batch: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Targets of the loss on the Cartesian grid: 5 % vehicle cells, their centerness and offsets."""
    x, y = config.bev.shape
    segmentation = (torch.rand(batch, x, y, generator=generator) < 0.05).long()
    offset = torch.randn(batch, 2, x, y, generator=generator)
    return {
        "segmentation": segmentation,
        "centerness": torch.rand(batch, 1, x, y, generator=generator),
        "offset": torch.where(segmentation.unsqueeze(1).bool(), offset, torch.tensor(255.0)),
    }


def test_compile_is_the_default_on_cuda_only():
    assert compile_by_default(torch.device("cuda")) and not compile_by_default(torch.device("cpu"))
    assert compile_backend(torch.device("cuda")) == "inductor"


def test_the_training_forward_compiles_as_one_graph_and_matches_eager():
    """``fullgraph=True`` fails on any graph break; the compiled forward gives the eager outputs and
    its backward the eager gradients (same weights, same random draws of drop-connect)."""
    torch._dynamo.reset()
    config = preset("tiny")
    generator, seed = fresh_generator()
    torch.manual_seed(seed)
    eager = PolarBEV(config).train()
    compiled_model = copy.deepcopy(eager)
    images, lidar2img = random_batch(config, 2, generator)
    targets, criterion = random_targets(config, 2, generator), PolarBEVLoss()
    compiled = torch.compile(compiled_model, fullgraph=True, backend=compile_backend(torch.device("cpu")))
    results = []
    for forward, model in ((eager, eager), (compiled, compiled_model)):
        torch.manual_seed(seed)
        outputs = forward(images, lidar2img)
        loss, _ = criterion(outputs, targets)
        loss.backward()
        results.append((outputs, {name: p.grad for name, p in model.named_parameters() if p.grad is not None}))
    (expected, expected_grads), (actual, actual_grads) = results
    for key in ("segmentation", "centerness", "offset"):
        torch.testing.assert_close(actual[key], expected[key], rtol=1e-4, atol=1e-5, msg=f"{key} (seed {seed})")
    assert actual_grads.keys() == expected_grads.keys() and len(expected_grads) > 100
    # over all parameters: the image side's gradients pass through sampling positions (bilinear
    # cells, visibility) that last-bit differences may move, which sends a gradient to a neighbouring
    # pixel (seen: up to 1.1 % of the gradient norm); a wrong backward formula errs by far more
    actual_all = torch.cat([actual_grads[name].flatten() for name in expected_grads])
    expected_all = torch.cat([grad.flatten() for grad in expected_grads.values()])
    error = (actual_all - expected_all).norm() / expected_all.norm()
    assert error < 0.05, f"the gradients differ by {error:.3%} of their norm (seed {seed})"


def interrupt_at_clipping(monkeypatch, step: int) -> None:
    """Deliver a real SIGINT inside optimiser step ``step``, between its backward and its clipping."""
    clip, calls = torch.nn.utils.clip_grad_norm_, iter(range(1, 1000))

    def clipping(*args, **kwargs):
        if next(calls) == step:
            os.kill(os.getpid(), signal.SIGINT)
        return clip(*args, **kwargs)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clipping)


@pytest.fixture
def bit_exact(monkeypatch):
    """Deterministic algorithms (atomic-free kernel backward passes, inductor's and PyTorch's
    deterministic scatters, fixed cuDNN algorithms), so that two CUDA runs can be bit-identical."""
    set_deterministic(True)
    monkeypatch.setattr(torch.backends.cudnn, "deterministic", True)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    torch.use_deterministic_algorithms(True, warn_only=True)
    yield
    torch.use_deterministic_algorithms(False)
    set_deterministic(None)


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_a_compiled_run_resumed_after_ctrl_c_is_bit_exact(dataroot, tmp_path, monkeypatch, caplog, bit_exact, device):
    changes = dict(steps=4, global_batch=4, compile=True, device=device)  # two passes per step
    full, interrupted = tmp_path / "full", tmp_path / "interrupted"
    with caplog.at_level(logging.INFO, logger="polarbev.training.step"):
        train(tiny_config(dataroot, full, **changes))
    assert "compiling the training step" in caplog.text
    expected = losses_by_step(full)
    assert sorted(expected) == [1, 2, 3, 4]

    with monkeypatch.context() as patch:
        interrupt_at_clipping(patch, 2)
        result = train(tiny_config(dataroot, interrupted, **changes))
    assert result["stopped"] == "interrupted" and sorted(losses_by_step(interrupted)) == [1, 2]
    train(tiny_config(dataroot, interrupted, **changes, resume=str(interrupted / "last.pt")))
    assert losses_by_step(interrupted) == expected
    assert_same_weights(final_weights(interrupted / "last.pt"), final_weights(full / "last.pt"))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_compiled_and_eager_runs_learn_the_same(dataroot, tmp_path):
    """300 steps of the tiny preset, bf16, batch 4: the compiled run's final loss (mean of the last 50
    steps) lies within the spread of eager runs of two seeds (the run-to-run noise), and its
    validation IoU within 0.05 of the eager one's."""
    changes = dict(steps=300, batch_size=4, precision="bf16", log_every=1, val_every=300, device="cuda")
    finals, ious = {}, {}
    for name, seed, compile in (("eager", 0, False), ("eager seed 1", 1, False), ("compiled", 0, True)):
        result = train(tiny_config(dataroot, tmp_path / name, seed=seed, compile=compile, **changes))
        losses = losses_by_step(tmp_path / name)
        finals[name] = statistics.mean(losses[step] for step in range(251, 301))
        ious[name] = result["validation"]["model/mask"]["iou"]
    noise = abs(finals["eager seed 1"] - finals["eager"])
    difference = abs(finals["compiled"] - finals["eager"])
    first = statistics.mean(losses_by_step(tmp_path / "compiled")[step] for step in range(1, 11))
    print(f"final losses {finals}, IoU {ious}; run-to-run noise {noise:.4f}, compiled - eager {difference:.4f}")
    assert finals["compiled"] < 0.8 * first, "the compiled run learns"
    assert difference <= max(2 * noise, 0.02 * finals["eager"]), f"{finals}, noise {noise:.4f}"
    assert abs(ious["compiled"] - ious["eager"]) <= 0.05, ious


def test_loss_module_compiles_as_one_graph():
    torch._dynamo.reset()
    config = preset("tiny")
    model = PolarBEV(config).train()
    images, lidar2img = random_batch(config, 1, torch.Generator().manual_seed(0))
    outputs = model(images, lidar2img)
    targets = random_targets(config, 1, torch.Generator().manual_seed(1))
    criterion = PolarBEVLoss()
    expected, _ = criterion(outputs, targets)
    actual, _ = torch.compile(criterion, fullgraph=True, backend=compile_backend(torch.device("cpu")))(outputs, targets)
    torch.testing.assert_close(actual, expected)
