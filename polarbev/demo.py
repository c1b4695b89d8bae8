"""``polarbev demo``: PolarBEV end to end in one command.

1. A small synthetic nuScenes-format dataset is written to the cache (or reused when a complete
   one with the same settings is there): ``$POLARBEV_CACHE`` or ``~/.cache/polarbev``, folder
   ``synthetic-demo/<settings>``; ``--cache-dir`` replaces the cache root.
2. It is read through nuscenes-devkit by :class:`polarbev.data.NuScenesBEV`.
3. The model is loaded from ``--checkpoint``, or else the ``tiny`` preset is trained on the train
   split by :func:`polarbev.training.train` for a bounded time (``--train-minutes``, 4 by default).
   The number of steps is calibrated from the time of one training step, so that the one-cycle
   schedule completes within the budget (``--steps`` fixes it instead).
4. Val samples spread over the split are predicted and drawn in the layout of the paper's
   qualitative figures (:func:`polarbev.viz.qualitative_figure`); IoU and PQ on those samples and
   the inference frames per second (batch 1, six cameras a frame) are printed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from polarbev import runtime
from polarbev.config import preset
from polarbev.metrics import IoUMetric, PanopticMetric
from polarbev.model import PolarBEV
from polarbev.postprocess import predict_instances

VERSION = "v1.0-mini"
LABEL_SET = "demo"
MAX_STEPS = 600
"""Most training steps of the demo: on a GPU about a minute. The tiny model starts to find the
synthetic vehicles after about 300-400 steps of two samples (val IoU 0.15 at step 400 of 600)."""
COMPLETE_MARKER = "demo-dataset.json"
"""Written into a dataset folder after generation finished; holds the generation settings."""


@dataclass(frozen=True)
class DatasetSpec:
    """The synthetic dataset of the demo; one cache folder per distinct spec.

    ``camera_size`` is (width, height) of the rendered camera images in pixels; the tiny preset's
    64 x 128 inputs are cut from a 256 x 144 render (scale 0.5, top 8 rows cropped).
    """

    scenes: int = 4
    samples_per_scene: int = 10
    camera_size: tuple[int, int] = (256, 144)
    seed: int = 0

    @property
    def key(self) -> str:
        width, height = self.camera_size
        return f"{self.scenes}x{self.samples_per_scene}-{width}x{height}-seed{self.seed}"


def cache_root(override: str | Path | None = None) -> Path:
    """``override``, else ``$POLARBEV_CACHE``, else ``~/.cache/polarbev``."""
    if override is not None:
        return Path(override).expanduser()
    return runtime.cache_dir()


def ensure_dataset(root: Path, spec: DatasetSpec, workers: int, progress: bool = True) -> Path:
    """The dataroot of ``spec`` under ``root/synthetic-demo``, written first unless a complete copy exists.

    A folder without the completion marker (an interrupted run) is deleted and written again.
    """
    from polarbev.data.synthetic import write_synthetic_dataset

    dataroot = root / "synthetic-demo" / spec.key
    marker = dataroot / COMPLETE_MARKER
    settings = json.dumps(asdict(spec))
    if marker.is_file() and marker.read_text() == settings:
        print(f"reusing the synthetic dataset in {dataroot}")
        return dataroot
    if dataroot.exists():
        shutil.rmtree(dataroot)
    print(
        f"writing a synthetic nuScenes-format dataset ({spec.scenes} scenes x {spec.samples_per_scene}) to {dataroot}"
    )
    write_synthetic_dataset(
        dataroot,
        num_scenes=spec.scenes,
        samples_per_scene=spec.samples_per_scene,
        seed=spec.seed,
        image_size=spec.camera_size,
        workers=workers,
        progress=progress,
    )
    marker.write_text(settings)
    return dataroot


def pick_device(name: str) -> torch.device:
    """``auto``: CUDA when available, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def seconds_per_step(config: Any, batch: dict[str, Any], device: torch.device) -> float:
    """Wall time of one training forward + backward of a fresh model on ``batch`` (after a warm-up)."""
    from polarbev.losses import PolarBEVLoss

    model = PolarBEV(config).to(device).train()
    loss_fn = PolarBEVLoss().to(device)
    images, lidar2img = batch["images"].to(device), batch["lidar2img"].to(device)
    targets = {key: value.to(device) for key, value in batch["targets"][LABEL_SET].items()}
    timings = []
    for _ in range(2):
        start = time.perf_counter()
        loss_fn(model(images, lidar2img), targets)[0].backward()
        synchronize(device)
        timings.append(time.perf_counter() - start)
    return timings[-1]


def train_demo_model(
    dataroot: Path, output_dir: Path, device: torch.device, minutes: float, steps: int | None, probe: dict[str, Any]
) -> Path:
    """Train the tiny preset on the train split; returns the checkpoint path.

    Without ``steps``, the count is ``minutes`` divided by the measured time of one step on ``probe``
    (a collated batch of two samples), clamped to 5..:data:`MAX_STEPS`; ``minutes`` bounds the run either way.
    """
    from polarbev.training import TrainConfig, train

    if steps is None:
        per_step = seconds_per_step(preset("tiny"), probe, device)
        steps = max(5, min(MAX_STEPS, math.floor(0.85 * 60 * minutes / per_step)))
        print(f"one training step takes {per_step:.2f} s on {device}: training {steps} steps")
    cfg = TrainConfig(
        dataroot=str(dataroot),
        output_dir=str(output_dir),
        version=VERSION,
        preset="tiny",
        steps=steps,
        batch_size=2,
        global_batch=None,
        max_lr=3e-3,
        num_workers=0,
        log_every=max(1, steps // 20),
        val_every=steps,
        checkpoint_every=steps,
        max_minutes=minutes,
        max_val_samples=2,
        device=str(device),
        progress=True,
    )
    result = train(cfg)
    print(
        f"trained {result['step']} steps in {result['elapsed_s']:.0f} s ({result['stopped']}); curves: {result['plot']}"
    )
    return Path(result["checkpoint"])


@torch.no_grad()
def measure_fps(model: PolarBEV, images: torch.Tensor, lidar2img: torch.Tensor, repeats: int = 3) -> float:
    """Frames (samples of all cameras) per second at batch 1, after one warm-up pass."""
    device = images.device
    model(images[:1], lidar2img[:1])
    synchronize(device)
    start = time.perf_counter()
    for index in range(repeats):
        frame = index % images.shape[0]
        model(images[frame : frame + 1], lidar2img[frame : frame + 1])
    synchronize(device)
    return repeats / (time.perf_counter() - start)


def spread_indices(size: int, count: int) -> list[int]:
    """``count`` indices spread evenly over ``range(size)``, first and last included (consecutive
    keyframes of a scene look alike, so the figure shows samples far apart)."""
    count = max(1, min(count, size))
    if count == 1:
        return [0]
    return [round(index * (size - 1) / (count - 1)) for index in range(count)]


def demo_labels(config: Any) -> dict[str, tuple[Any, str]]:
    """The one label set of the demo: the model's own grid, invisible vehicles masked."""
    return {LABEL_SET: (config.bev, "mask")}


@dataclass
class DemoResult:
    """What the demo produced: the figure, scores on the shown samples, inference speed."""

    figure: Path
    checkpoint: Path | None
    iou: float
    pq: float
    fps: float
    device: str
    samples: int
    seconds: float


def run_demo(
    output: Path,
    checkpoint: Path | None = None,
    cache_dir: Path | None = None,
    spec: DatasetSpec = DatasetSpec(),
    train_minutes: float = 2.0,
    steps: int | None = None,
    num_samples: int = 2,
    device_name: str = "auto",
    workers: int | None = None,
) -> DemoResult:
    """Build or reuse the dataset, get a model, predict ``num_samples`` val samples, draw and score them."""
    from polarbev.data import NuScenesBEV, collate
    from polarbev.training import load_model
    from polarbev.viz import QualitativeSample, qualitative_figure, save_figure

    started = time.perf_counter()
    device = pick_device(device_name)
    root = cache_root(cache_dir)
    dataroot = ensure_dataset(root, spec, workers or os.cpu_count() or 1)
    if checkpoint is None:
        config = preset("tiny")
        train_set = NuScenesBEV(dataroot, VERSION, "train", image=config.image, label_sets=demo_labels(config))
        probe = collate([train_set[0], train_set[1 % len(train_set)]])
        checkpoint = train_demo_model(dataroot, root / "demo-runs" / spec.key, device, train_minutes, steps, probe)
    model = load_model(checkpoint, device)
    config = model.config
    val_set = NuScenesBEV(dataroot, VERSION, "val", image=config.image, label_sets=demo_labels(config))
    shown = [val_set[index] for index in spread_indices(len(val_set), num_samples)]
    batch = collate(shown)
    images, lidar2img = batch["images"].to(device), batch["lidar2img"].to(device)
    targets = batch["targets"][LABEL_SET]
    with torch.no_grad():
        outputs = model(images, lidar2img)
    segmentation = outputs["segmentation"].float().cpu()
    centerness, offset = outputs["centerness"].float().cpu(), outputs["offset"].float().cpu()
    instances = predict_instances(segmentation, centerness, offset)
    iou_metric, panoptic = IoUMetric(), PanopticMetric()
    rows = []
    for index, token in enumerate(batch["sample_token"]):
        single = IoUMetric()
        single.update(segmentation[index : index + 1], targets["segmentation"][index : index + 1])
        rows.append(
            QualitativeSample(
                images=batch["images"][index],
                target_segmentation=targets["segmentation"][index],
                target_instance=targets["instance"][index],
                segmentation=segmentation[index].argmax(0),
                instance=instances[index],
                centerness=centerness[index, 0],
                offset=offset[index],
                caption=f"val sample {token[:8]}: vehicle IoU {single.compute()['iou']:.2f}",
            )
        )
    iou_metric.update(segmentation, targets["segmentation"])
    panoptic.update(instances, targets["instance"], targets["segmentation"])
    polar = (
        (config.grid.num_angular, config.grid.num_radial, config.max_radius) if config.grid.kind == "polar" else None
    )
    save_figure(qualitative_figure(rows, config.bev, polar_grid=polar), output)
    fps = measure_fps(model, images, lidar2img)
    return DemoResult(
        figure=output,
        checkpoint=checkpoint,
        iou=iou_metric.compute()["iou"],
        pq=panoptic.compute()["pq"],
        fps=fps,
        device=str(device),
        samples=len(rows),
        seconds=time.perf_counter() - started,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = DatasetSpec()
    parser.add_argument("--output", default="polarbev_demo.png", help="the PNG to write (default: %(default)s)")
    parser.add_argument("--checkpoint", help="a checkpoint of `polarbev train` (default: train the tiny preset first)")
    parser.add_argument("--cache-dir", help="cache root (default: $POLARBEV_CACHE or ~/.cache/polarbev)")
    parser.add_argument("--train-minutes", type=float, default=4.0, help="training time bound (default: %(default)s)")
    parser.add_argument("--steps", type=int, help=f"training steps (default: as many as fit the time, <= {MAX_STEPS})")
    parser.add_argument("--samples", type=int, default=2, help="val samples to show and score (default: %(default)s)")
    parser.add_argument(
        "--scenes", type=int, default=defaults.scenes, help="synthetic scenes, 2..10 (default: %(default)s)"
    )
    parser.add_argument(
        "--samples-per-scene",
        type=int,
        default=defaults.samples_per_scene,
        help="keyframes per scene (default: %(default)s)",
    )
    parser.add_argument("--seed", type=int, default=defaults.seed, help="dataset seed (default: %(default)s)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ... (default: %(default)s)")
    parser.add_argument("--workers", type=int, help="dataset rendering processes (default: all CPUs)")


def run(args: argparse.Namespace) -> int:
    if args.scenes < 2:
        raise SystemExit("polarbev demo needs --scenes >= 2 (one train and one val scene)")
    result = run_demo(
        output=Path(args.output),
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        spec=DatasetSpec(args.scenes, args.samples_per_scene, DatasetSpec().camera_size, args.seed),
        train_minutes=args.train_minutes,
        steps=args.steps,
        num_samples=args.samples,
        device_name=args.device,
        workers=args.workers,
    )
    print(
        f"on {result.samples} val samples: vehicle IoU {result.iou:.3f}, PQ {result.pq:.3f}; "
        f"{result.fps:.1f} FPS (batch 1, {result.device}); checkpoint {result.checkpoint}"
    )
    print(f"wrote {result.figure} ({result.seconds:.0f} s in all)")
    return 0
