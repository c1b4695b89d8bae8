"""Training on a freshly generated synthetic dataset: learning, exact resume, DDP on gloo."""

import itertools
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import polarbev
from polarbev import PolarBEV
from polarbev.losses import PolarBEVLoss
from polarbev.training import TrainConfig, Trainer, build_model_config, load_checkpoint, load_model, train
from polarbev.training.distributed import init_distributed
from polarbev.training.evaluation import evaluate, evaluation_label_sets
from polarbev.training.loop import training_batches
from polarbev.training.metrics_log import MetricsLog

pytestmark = pytest.mark.slow

TINY_CAMERA_SIZE = (256, 144)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    from polarbev.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("synthetic")
    return write_synthetic_dataset(
        root, num_scenes=10, samples_per_scene=6, seed=1, image_size=TINY_CAMERA_SIZE, workers=2, progress=False
    )


def tiny_config(dataroot: Path, output_dir: Path, **changes) -> TrainConfig:
    values = dict(
        dataroot=str(dataroot),
        output_dir=str(output_dir),
        version="v1.0-mini",
        preset="tiny",
        steps=4,
        batch_size=2,
        global_batch=None,
        num_workers=0,
        log_every=1,
        val_every=1000,
        checkpoint_every=1000,
        max_val_samples=4,
        progress=False,
    )
    values.update(changes)
    return TrainConfig(**values)


def losses_by_step(output_dir: Path) -> dict[int, float]:
    return {row["step"]: row["total"] for row in MetricsLog(output_dir / "metrics.jsonl").rows() if "total" in row}


def validation_iou(model, dataroot: Path) -> float:
    from polarbev.data import NuScenesBEV, collate

    label_sets = {"model/mask": evaluation_label_sets(model.config)["model/mask"]}
    dataset = NuScenesBEV(str(dataroot), "v1.0-mini", "val", image=model.config.image, label_sets=label_sets)
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, collate_fn=collate)
    return evaluate(model, loader, label_sets, torch.device("cpu"))["model/mask"]["iou"]


def test_tiny_model_learns_the_synthetic_scenes(dataroot, tmp_path):
    cfg = tiny_config(
        dataroot, tmp_path / "run", steps=500, batch_size=4, log_every=10, val_every=500, max_val_samples=None
    )
    torch.manual_seed(cfg.seed)
    untrained_iou = validation_iou(PolarBEV(build_model_config(cfg)).eval(), dataroot)
    result = train(cfg)
    trained_iou = validation_iou(load_model(result["checkpoint"]), dataroot)
    losses = losses_by_step(tmp_path / "run")
    first = sum(losses[s] for s in (10, 20, 30)) / 3
    last = sum(losses[s] for s in (480, 490, 500)) / 3
    print(f"loss {first:.3f} -> {last:.3f}; val IoU untrained {untrained_iou:.3f} -> trained {trained_iou:.3f}")
    assert last < 0.8 * first
    assert trained_iou > untrained_iou + 0.1
    assert result["validation"]["model/mask"]["iou"] == pytest.approx(trained_iou)
    assert Path(result["plot"]).stat().st_size > 0


def test_ctrl_c_saves_and_resume_reproduces_the_next_steps(dataroot, tmp_path, monkeypatch):
    full = tmp_path / "full"
    train(tiny_config(dataroot, full))
    expected = losses_by_step(full)
    assert sorted(expected) == [1, 2, 3, 4]

    interrupted = tmp_path / "interrupted"
    original_step = Trainer.optimiser_step

    def step_until_ctrl_c(self, batches):
        if self.position.step == 2:
            raise KeyboardInterrupt
        return original_step(self, batches)

    monkeypatch.setattr(Trainer, "optimiser_step", step_until_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_config(dataroot, interrupted))
    monkeypatch.undo()
    assert load_checkpoint(interrupted / "last.pt")["step"] == 2, "Ctrl-C must save before exiting"

    train(tiny_config(dataroot, interrupted, resume=str(interrupted / "last.pt")))
    assert losses_by_step(interrupted) == expected


def test_time_limit_stops_and_saves(dataroot, tmp_path):
    result = train(tiny_config(dataroot, tmp_path / "bounded", max_minutes=0.0))
    assert result["stopped"] == "time limit"
    assert load_checkpoint(result["checkpoint"])["step"] == 0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_process_gloo_training_and_reduced_metrics_equal_one_process(dataroot, tmp_path):
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = tmp_path / "ddp"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}"]
    common = ["--dataroot", str(dataroot), "--version", "v1.0-mini", "--batch-size", "1", "--workers", "0"]
    subprocess.run(
        [
            *command,
            "-m",
            "polarbev",
            "train",
            *common,
            "--output-dir",
            str(run),
            "--preset",
            "tiny",
            "--steps",
            "3",
            "--global-batch",
            "2",
            "--no-progress",
        ],
        check=True,
        env=environment,
        timeout=600,
    )
    checkpoint = run / "last.pt"
    assert load_checkpoint(checkpoint)["step"] == 3
    two = tmp_path / "two.json"
    one = tmp_path / "one.json"
    evaluate_args = ["eval", *common, "--checkpoint", str(checkpoint), "--split", "val"]
    subprocess.run(
        [*command, "-m", "polarbev", *evaluate_args, "--output", str(two)], check=True, env=environment, timeout=600
    )
    subprocess.run(
        [sys.executable, "-m", "polarbev", *evaluate_args, "--output", str(one)],
        check=True,
        env=environment,
        timeout=600,
    )
    two_results, one_results = json.loads(two.read_text())["results"], json.loads(one.read_text())["results"]
    assert two_results == one_results
    assert one_results["model/mask"]["pixels_tp"] + one_results["model/mask"]["pixels_fn"] > 0


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_steps_stay_finite(dataroot, tmp_path, precision):
    result = train(tiny_config(dataroot, tmp_path / precision, steps=2, precision=precision))
    losses = losses_by_step(tmp_path / precision)
    assert sorted(losses) == [1, 2]
    assert all(math.isfinite(value) for value in losses.values())
    state = load_checkpoint(result["checkpoint"])
    assert (state["scaler"] != {}) == (precision == "fp16"), "only fp16 scales the loss"


def poison_loss_at_call(monkeypatch, at_call: int) -> None:
    """Make the criterion's loss, and its "total" and "offset" parts, NaN at its ``at_call``-th call."""
    forward = PolarBEVLoss.forward
    calls = itertools.count(1)

    def poisoned(self, outputs, targets):
        loss, parts = forward(self, outputs, targets)
        if next(calls) == at_call:
            nan = torch.tensor(float("nan"))
            loss = loss * nan
            parts = {**parts, "total": parts["total"] * nan, "offset": parts["offset"] * nan}
        return loss, parts

    monkeypatch.setattr(PolarBEVLoss, "forward", poisoned)


@pytest.mark.parametrize(
    ("changes", "saved_step"),
    [(dict(steps=4, log_every=2), None), (dict(steps=6, log_every=6, checkpoint_every=2), 2)],
    ids=["read-at-log", "read-before-checkpoint"],
)
def test_a_non_finite_loss_stops_training_and_is_never_saved(dataroot, tmp_path, monkeypatch, changes, saved_step):
    poison_loss_at_call(monkeypatch, 4)
    run = tmp_path / "nan"
    with pytest.raises(FloatingPointError, match=r"non-finite loss \(total, offset\) at one of steps 3-4"):
        train(tiny_config(dataroot, run, **changes))
    assert 4 not in losses_by_step(run)
    checkpoint = run / "last.pt"
    assert (load_checkpoint(checkpoint)["step"] if checkpoint.exists() else None) == saved_step


def count_host_reads(monkeypatch, folders: tuple[str, ...]) -> list[str]:
    """Record ``file:line`` of every tensor value read (a device sync on an accelerator) made by code
    in these polarbev sub-packages."""
    root = Path(polarbev.__file__).parent
    prefixes = tuple(str(root / folder) for folder in folders)
    reads: list[str] = []
    for name in ("item", "tolist", "__bool__", "__float__", "__int__"):
        original = getattr(torch.Tensor, name)

        def counted(tensor, *args, _original=original, **kwargs):
            caller = sys._getframe(1)
            if caller.f_code.co_filename.startswith(prefixes):
                reads.append(f"{caller.f_code.co_filename}:{caller.f_lineno}")
            return _original(tensor, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)
    return reads


def test_the_loop_and_model_read_the_device_once_per_log_interval(dataroot, tmp_path, monkeypatch):
    steps = 3
    trainer = Trainer(tiny_config(dataroot, tmp_path / "reads", steps=steps), init_distributed("cpu"))
    batches = list(itertools.islice(training_batches(trainer.loader, trainer.sampler, trainer.position), steps))
    reads = count_host_reads(monkeypatch, ("training", "model"))
    for batch in batches:
        trainer.optimiser_step(iter([batch]))
    logged = trainer.pending.read()
    assert len(reads) == 1, f"{steps} steps and one log read the device {len(reads)} times: {reads}"
    assert set(logged) >= {"total", "segmentation", "centerness", "offset", "grad_norm"}
    assert all(math.isfinite(value) for value in logged.values())
