"""Training on a freshly generated synthetic dataset: learning, exact resume, DDP on gloo."""

import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import polarbev
from polarbev import PolarBEV
from polarbev.filelock import LockedError, file_lock
from polarbev.losses import PolarBEVLoss
from polarbev.ops.testing import fresh_generator
from polarbev.training import TrainConfig, Trainer, build_model_config, load_checkpoint, load_model, train
from polarbev.training.distributed import init_distributed
from polarbev.training.evaluation import evaluate, evaluation_label_sets
from polarbev.training.loop import LOCK_NAME, training_batches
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


def final_weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    state = load_checkpoint(checkpoint)
    return {**state["model"], **{f"criterion.{k}": v for k, v in state["criterion"].items()}}


def assert_same_weights(actual: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> None:
    assert actual.keys() == expected.keys()
    differing = [name for name in expected if not torch.equal(actual[name], expected[name])]
    assert not differing, f"{len(differing)} tensors differ after resume, e.g. {differing[:3]}"


def test_ctrl_c_inside_a_step_finishes_it_saves_and_resume_is_bit_exact(dataroot, tmp_path, monkeypatch):
    """A real SIGINT, delivered in the middle of an optimiser step (inside a forward, at a random
    call of the loss): the step completes, the checkpoint is saved, and resuming gives the same
    losses and bit-identical weights as a run never interrupted."""
    full = tmp_path / "full"
    train(tiny_config(dataroot, full, steps=5, global_batch=4))  # two forward/backward passes per step
    expected = losses_by_step(full)
    assert sorted(expected) == [1, 2, 3, 4, 5]

    interrupted = tmp_path / "interrupted"
    generator, seed = fresh_generator()
    interrupt_at = int(torch.randint(3, 8, (1,), generator=generator))  # a pass of step 2, 3 or 4
    forward, calls = PolarBEVLoss.forward, itertools.count(1)

    def interrupting_forward(self, outputs, targets):
        if next(calls) == interrupt_at:
            os.kill(os.getpid(), signal.SIGINT)
        return forward(self, outputs, targets)

    monkeypatch.setattr(PolarBEVLoss, "forward", interrupting_forward)
    result = train(tiny_config(dataroot, interrupted, steps=5, global_batch=4))
    monkeypatch.undo()
    stopped_after = (interrupt_at + 1) // 2
    assert result["stopped"] == "interrupted"
    saved = load_checkpoint(interrupted / "last.pt")["step"]
    assert saved == stopped_after, f"the step in flight must finish (SIGINT in pass {interrupt_at}, seed {seed})"
    assert sorted(losses_by_step(interrupted)) == list(range(1, stopped_after + 1))

    train(tiny_config(dataroot, interrupted, steps=5, global_batch=4, resume=str(interrupted / "last.pt")))
    assert losses_by_step(interrupted) == expected
    assert_same_weights(final_weights(interrupted / "last.pt"), final_weights(full / "last.pt"))


def train_arguments(dataroot: Path, output_dir: Path, steps: int, *extra: str) -> list[str]:
    """The arguments of ``polarbev train`` with the options of :func:`tiny_config`, two loader workers,
    a loss row every step, for :func:`polarbev.cli.main`."""
    return [
        *("train", "--dataroot", str(dataroot), "--version", "v1.0-mini", "--output-dir", str(output_dir)),
        *("--preset", "tiny", "--steps", str(steps), "--batch-size", "2", "--global-batch", "0", "--workers", "2"),
        *("--log-every", "1", "--val-every", "1000", "--checkpoint-every", "1000", "--max-val-samples", "4"),
        *("--no-progress", *extra),
    ]


def train_command(dataroot: Path, output_dir: Path, steps: int, *extra: str) -> list[str]:
    """:func:`train_arguments` as the command line of a process of its own."""
    return [sys.executable, "-m", "polarbev", *train_arguments(dataroot, output_dir, steps, *extra)]


def wait_for_logged_steps(process: subprocess.Popen, log: Path, steps: int, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while len(losses_by_step(log.parent)) < steps:
        assert process.poll() is None, f"training exited early: {process.communicate()[0]}"
        assert time.monotonic() < deadline, f"no {steps} steps logged in {timeout} s"
        time.sleep(0.05)


def test_resume_with_a_different_recipe_is_an_error_naming_the_fields(dataroot, tmp_path):
    run = tmp_path / "run"
    train(tiny_config(dataroot, run, steps=1))
    with pytest.raises(ValueError, match=r"batch_size=2, max_lr=0\.004; this run has batch_size=4, max_lr=0\.001"):
        train(tiny_config(dataroot, run, steps=1, batch_size=4, max_lr=1e-3, resume=str(run / "last.pt")))


def test_a_second_run_into_the_same_output_folder_is_refused_and_stale_temporaries_are_removed(dataroot, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    stale = run / ".last.pt.k1ll3d.tmp"
    stale.write_bytes(b"half a checkpoint")
    refused = pytest.raises(LockedError, match=re.escape(f"{run} is in use by another training run"))
    with file_lock(run / LOCK_NAME, wait=False), refused:
        train(tiny_config(dataroot, run, steps=1))
    assert stale.exists(), "a refused run must not touch the folder"
    train(tiny_config(dataroot, run, steps=1))
    assert not stale.exists()
    assert sorted(path.name for path in run.glob(".last.pt*")) == []


def test_validation_runs_once_at_the_end_and_files_get_the_umask(dataroot, tmp_path):
    previous = os.umask(0o022)
    try:
        result = train(tiny_config(dataroot, tmp_path / "run", steps=3, val_every=2))
    finally:
        os.umask(previous)
    validated = [
        row["step"] for row in MetricsLog(tmp_path / "run" / "metrics.jsonl").rows() if "val/model/mask/iou" in row
    ]
    assert validated == [2, 3]
    for path in (result["checkpoint"], result["plot"]):
        assert Path(path).stat().st_mode & 0o777 == 0o644, path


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


CPU_ONLY_READS = ("model/validation.py",)
"""Files whose value reads run only for CPU tensors (the input check's non-finite calibration test),
so they are no device sync on an accelerator."""


def count_host_reads(monkeypatch, folders: tuple[str, ...]) -> list[str]:
    """Record ``file:line`` of every tensor value read (a device sync on an accelerator) made by code
    in these polarbev sub-packages, but for :data:`CPU_ONLY_READS`."""
    root = Path(polarbev.__file__).parent
    prefixes = tuple(str(root / folder) for folder in folders)
    skipped = tuple(str(root / file) for file in CPU_ONLY_READS)
    reads: list[str] = []
    for name in ("item", "tolist", "__bool__", "__float__", "__int__"):
        original = getattr(torch.Tensor, name)

        def counted(tensor, *args, _original=original, **kwargs):
            caller = sys._getframe(1)
            filename = caller.f_code.co_filename
            if filename.startswith(prefixes) and not filename.startswith(skipped):
                reads.append(f"{filename}:{caller.f_lineno}")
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
