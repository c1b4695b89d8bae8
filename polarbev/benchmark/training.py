"""The training-step rate, GPU-only and fed by the real data loader: is training data-bound?

Both modes time the same eager step (:class:`TrainingStep`: ``zero_grad``, the forward under
autocast, :class:`~polarbev.losses.PolarBEVLoss`, the backward, gradient clipping at 5 and an
AdamW step):

1. GPU-only: one random batch, already on the device, fed again and again;
2. with the data loader: batches of :class:`~polarbev.data.NuScenesBEV` through
   :func:`~polarbev.data.make_dataloader`, moved to the device as the trainer moves them; the time
   of a step includes the wait for its batch.

``data_bound_fraction`` = 1 - (loader rate) / (GPU-only rate) is the share of the GPU-only rate the
loader loses: near 0 (or below, within the noise) the step is compute-bound; near 1 the model waits
for data. :func:`synthetic_dataset` writes a nuScenes-format dataset whose camera images need no
resize for the model's input (:func:`camera_size_for`), to measure without the nuScenes download.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from polarbev.benchmark.timing import synchronize
from polarbev.config import ImageConfig, PolarBEVConfig
from polarbev.demo import pick_device
from polarbev.geometry import ring_rig_lidar2img
from polarbev.losses import PolarBEVLoss
from polarbev.model import PolarBEV
from polarbev.runtime import default_loader_workers
from polarbev.training.evaluation import autocast, move_batch

PRECISIONS = ("bf16", "fp32")
"""Precisions of the step: bf16 autocast, or none (fp16 would need the trainer's gradient scaler)."""
LABEL_SET = "train"
"""The label set of a batch's ``targets`` that the loss reads (the trainer's name)."""
LEARNING_RATE = 1e-4
WEIGHT_DECAY = 1e-7
GRAD_CLIP = 5.0
"""Largest gradient norm over the model's and the loss's parameters after clipping."""

Batch = dict[str, Any]


def camera_size_for(image: ImageConfig) -> tuple[int, int]:
    """(width, height) pixels of the smallest camera render that ``image``'s resize/crop takes without upscaling.

    That is the config's resized image, ``image.width`` x ``image.resized_height`` (the aspect of
    ``image.original_width`` x ``original_height``, 16:9 for nuScenes): the dataset then resizes by
    1 and crops the top ``image.crop_top`` rows, the crop a full-size image gets. The default
    224 x 480 input gives 480 x 270 (1600 x 900 scaled by 0.3); the tiny preset's 64 x 128 gives
    128 x 72, the same 8-row crop as the demo's 256 x 144 render at scale 0.5.
    """
    return image.width, image.resized_height


def synthetic_dataset(
    config: PolarBEVConfig,
    root: str | Path,
    scenes: int,
    samples_per_scene: int,
    workers: int,
    camera_size: tuple[int, int] | None = None,
) -> Path:
    """The dataroot of a synthetic :data:`polarbev.demo.VERSION` dataset for ``config``'s input size,
    written by ``workers`` processes under ``root/synthetic-demo/`` unless a complete copy is there
    (:func:`polarbev.demo.ensure_dataset`); its "train" and "val" splits hold the scenes the
    devkit's mini splits name (``scenes`` >= 2 gives both). Cameras are ``camera_size`` (width,
    height) pixels, by default the smallest the input takes without upscaling
    (:func:`camera_size_for`); nuScenes' own are 1600x900."""
    from polarbev.demo import DatasetSpec, ensure_dataset

    camera_size = camera_size or camera_size_for(config.image)
    spec = DatasetSpec(scenes=scenes, samples_per_scene=samples_per_scene, camera_size=camera_size)
    return ensure_dataset(Path(root), spec, workers, progress=False)


def random_training_batch(
    config: PolarBEVConfig, batch: int, generator: torch.Generator, device: torch.device | str
) -> Batch:
    """A batch of random inputs and targets on ``device``, in the layout the trainer's step reads.

    ``images`` (B, N, 3, H, W) uint8 uniform in 0..255; ``lidar2img`` (B, N, 4, 4), the ring rig of
    :func:`polarbev.geometry.ring_rig_lidar2img` for every sample; ``targets[LABEL_SET]`` on the
    Cartesian grid (X, Y): ``segmentation`` (B, X, Y) int64 (5 % vehicle cells), ``centerness``
    (B, 1, X, Y) in [0, 1), ``offset`` (B, 2, X, Y) cells, 255 outside vehicle cells.
    """
    cameras, height, width = config.model.num_cameras, config.image.height, config.image.width
    size_x, size_y = config.bev.shape
    images = torch.randint(0, 256, (batch, cameras, 3, height, width), generator=generator, dtype=torch.uint8)
    lidar2img = ring_rig_lidar2img(cameras, (height, width)).expand(batch, -1, -1, -1).contiguous()
    segmentation = (torch.rand(batch, size_x, size_y, generator=generator) < 0.05).long()
    centerness = torch.rand(batch, 1, size_x, size_y, generator=generator)
    offset = torch.randn(batch, 2, size_x, size_y, generator=generator)
    offset = torch.where(segmentation.unsqueeze(1).bool(), offset, torch.tensor(255.0))
    targets = {"segmentation": segmentation, "centerness": centerness, "offset": offset}
    return move_batch({"images": images, "lidar2img": lidar2img, "targets": {LABEL_SET: targets}}, torch.device(device))


class TrainingStep:
    """A fresh model of ``config`` on ``device`` with its loss and AdamW, stepped one batch per call.

    The step is the trainer's without gradient accumulation, the LR schedule or the gradient scaler:
    ``zero_grad``, the forward under ``precision``'s autocast, the loss on ``targets[LABEL_SET]``,
    the backward, clipping at :data:`GRAD_CLIP`, an AdamW step (lr 1e-4, weight decay 1e-7). The
    weights are drawn from ``seed`` without touching the caller's random state.
    """

    def __init__(self, config: PolarBEVConfig, precision: str, device: torch.device | str, seed: int = 0) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.model = PolarBEV(config).to(self.device).train()
        self.criterion = PolarBEVLoss().to(self.device)
        self.parameters = [*self.model.parameters(), *self.criterion.parameters()]
        self.optimizer = torch.optim.AdamW(self.parameters, lr=LEARNING_RATE, weight_decay=WEIGHT_DECAY)

    def __call__(self, batch: Batch) -> torch.Tensor:
        """One optimiser step on ``batch`` (on the device); returns the 0-dim loss, detached, unread."""
        self.optimizer.zero_grad(set_to_none=True)
        with autocast(self.device, self.precision):
            outputs = self.model(batch["images"], batch["lidar2img"])
        loss, _ = self.criterion(outputs, batch["targets"][LABEL_SET])
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.parameters, GRAD_CLIP)
        self.optimizer.step()
        return loss.detach()


def measure_step_rate(
    step: Callable[[Batch], Any], batches: Iterator[Batch], steps: int, warmup: int, device: torch.device | str
) -> dict[str, float | int]:
    """Time ``steps`` calls of ``step``, each on the next of ``batches``, after ``warmup`` untimed ones.

    The timed steps run back to back between two synchronisations of ``device``, so the time
    covers their device work and whatever fetching the next batch costs.

    Returns ``step_ms`` (milliseconds per step), ``samples_per_s``, ``steps`` and ``batch`` (samples
    per timed batch, the size of ``images``' first dimension).

    Raises:
        ValueError: ``steps`` < 1, ``warmup`` < 0, or timed batches of different sizes.
    """
    if steps < 1 or warmup < 0:
        raise ValueError(f"steps must be >= 1 and warmup >= 0, got {steps} and {warmup}")
    device = torch.device(device)
    for _ in range(warmup):
        step(next(batches))
    sizes = set()
    synchronize(device)
    start = time.perf_counter()
    for _ in range(steps):
        batch = next(batches)
        sizes.add(batch["images"].shape[0])
        step(batch)
    synchronize(device)
    seconds = time.perf_counter() - start
    if len(sizes) != 1:
        raise ValueError(f"the timed batches have different sizes {sorted(sizes)}")
    (size,) = sizes
    return {"step_ms": seconds / steps * 1e3, "samples_per_s": size * steps / seconds, "steps": steps, "batch": size}


def gpu_only_rate(
    step: TrainingStep, config: PolarBEVConfig, batch: int, steps: int, warmup: int, seed: int = 0
) -> dict[str, float | int]:
    """:func:`measure_step_rate` of ``step`` on one random batch of ``batch`` samples (drawn from
    ``seed``) already on the step's device: the rate with no data loading."""
    generator = torch.Generator().manual_seed(seed)
    batches = itertools.repeat(random_training_batch(config, batch, generator, step.device))
    return measure_step_rate(step, batches, steps, warmup, step.device)


def training_loader(
    config: PolarBEVConfig,
    dataroot: str | Path,
    version: str,
    split: str,
    batch: int,
    workers: int,
    pin_memory: bool = False,
) -> DataLoader:
    """The shuffled loader of full batches of ``split`` with the trainer's targets (``config``'s grid,
    invisible vehicles masked), read by ``workers`` processes (0: in this process), in page-locked
    memory with ``pin_memory`` (as the trainer's loader on a GPU).

    Raises:
        ValueError: the split has fewer samples than one batch (the last incomplete batch is dropped).
    """
    from polarbev.data import NuScenesBEV, make_dataloader

    dataset = NuScenesBEV(dataroot, version, split, image=config.image, label_sets={LABEL_SET: (config.bev, "mask")})
    if len(dataset) < batch:
        raise ValueError(
            f"split {split!r} of {dataroot} ({version}) has {len(dataset)} samples, fewer than one batch of {batch} "
            "(incomplete batches are dropped)"
        )
    return make_dataloader(dataset, batch, shuffle=True, num_workers=workers, drop_last=True, pin_memory=pin_memory)


def device_batches(loader: DataLoader, device: torch.device) -> Iterator[Batch]:
    """Endless batches of ``loader``, epoch after epoch, each moved to ``device`` as the trainer moves them."""
    while True:
        for batch in loader:
            yield move_batch(batch, device)


def data_loader_rate(step: TrainingStep, loader: DataLoader, steps: int, warmup: int) -> dict[str, float | int]:
    """:func:`measure_step_rate` of ``step`` fed by ``loader`` (cycled when it has fewer batches than
    ``warmup + steps``); each step's time includes its wait for the batch and the copy to the device."""
    batches = device_batches(loader, step.device)
    try:
        return measure_step_rate(step, batches, steps, warmup, step.device)
    finally:
        batches.close()


def device_name(device: torch.device) -> str:
    """The GPU's name for a CUDA device, else the device type (``cpu``)."""
    return torch.cuda.get_device_name(device) if device.type == "cuda" else device.type


def training_rates(
    config: PolarBEVConfig,
    dataroot: str | Path,
    version: str,
    split: str,
    batch: int = 8,
    precision: str = "bf16",
    workers: int | None = None,
    steps: int = 20,
    warmup: int = 5,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """The training-step rate of a fresh ``config`` model GPU-only and fed by the data loader of ``split``.

    One :class:`TrainingStep` serves both measurements, GPU-only first; each has its own ``warmup``.

    Args:
        config: the model (and its input size and grid).
        dataroot, version, split: the nuScenes-format data of the loader.
        batch: samples per step.
        precision: ``bf16`` (autocast) or ``fp32``.
        workers: loader processes; None: :func:`polarbev.runtime.default_loader_workers`.
        steps, warmup: timed and untimed steps of each measurement.
        device: default CUDA when available, else the CPU.

    Returns:
        ``gpu_only`` and ``data_loader`` (each :func:`measure_step_rate`'s dict),
        ``data_bound_fraction`` (1 - loader rate / GPU-only rate), and the settings ``batch``,
        ``precision``, ``workers``, ``device`` and ``device_name``.

    Raises:
        ValueError: ``split`` has fewer samples than one batch (checked before anything is timed),
            or an unknown ``precision``.
    """
    device = pick_device("auto") if device is None else torch.device(device)
    workers = default_loader_workers() if workers is None else workers
    loader = training_loader(config, dataroot, version, split, batch, workers, pin_memory=device.type == "cuda")
    step = TrainingStep(config, precision, device)
    gpu_only = gpu_only_rate(step, config, batch, steps, warmup)
    with_loader = data_loader_rate(step, loader, steps, warmup)
    return {
        "gpu_only": gpu_only,
        "data_loader": with_loader,
        "data_bound_fraction": 1.0 - with_loader["samples_per_s"] / gpu_only["samples_per_s"],
        "batch": batch,
        "precision": precision,
        "workers": workers,
        "device": str(device),
        "device_name": device_name(device),
    }
