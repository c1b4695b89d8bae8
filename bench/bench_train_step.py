"""GPU benchmark of one eager training step of the default model: what a training loop sees.

A step is ``zero_grad``, the forward under autocast, FIERY's loss, the backward, gradient
clipping at 5 and an AdamW step, on random images, the ring rig's ``lidar2img`` and random
targets (B = 8 by default, 224 x 480, six cameras, T = 2). After warm-up steps (autotuning,
cuDNN's algorithm search), ``--steps`` steps run back to back between two synchronisations;
the time per step of each of ``--repeats`` such windows is recorded, with their median.

The script uses only ``polarbev``'s public model, loss and geometry, so it also measures an
older checkout put on ``PYTHONPATH`` (``bench/device_run.sh`` compares a change with its parent).

    python bench/bench_train_step.py --json step.json [--batch 8] [--precision bf16 fp32]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

import polarbev
from polarbev import PolarBEV
from polarbev.atomic import atomic_write_text
from polarbev.geometry import ring_rig_lidar2img
from polarbev.losses import PolarBEVLoss

AUTOCAST = {"bf16": torch.bfloat16, "fp32": None}


def random_batch(batch: int, model: PolarBEV, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Images (B, N, 3, H, W), lidar2img (B, N, 4, 4) and the three targets on the Cartesian grid."""
    config = model.config
    cameras, height, width = config.model.num_cameras, config.image.height, config.image.width
    size_x, size_y = config.bev.shape
    images = torch.randn(batch, cameras, 3, height, width, generator=generator)
    lidar2img = ring_rig_lidar2img(cameras, (height, width)).expand(batch, -1, -1, -1).contiguous()
    segmentation = (torch.rand(batch, size_x, size_y, generator=generator) < 0.05).long()
    centerness = torch.rand(batch, 1, size_x, size_y, generator=generator)
    offset = torch.where(segmentation.unsqueeze(1).bool(), torch.randn(batch, 2, size_x, size_y), torch.tensor(255.0))
    return tuple(t.cuda() for t in (images, lidar2img, segmentation, centerness, offset))


def step_ms(batch: int, precision: str, steps: int, repeats: int, warmup: int) -> list[float]:
    """Milliseconds per training step of each timing window."""
    torch.manual_seed(0)
    model = PolarBEV().cuda().train()
    criterion = PolarBEVLoss().cuda()
    parameters = [*model.parameters(), *criterion.parameters()]
    optimizer = torch.optim.AdamW(parameters, lr=1e-4, weight_decay=1e-7)
    images, lidar2img, segmentation, centerness, offset = random_batch(batch, model, torch.Generator().manual_seed(0))
    targets = {"segmentation": segmentation, "centerness": centerness, "offset": offset}
    dtype = AUTOCAST[precision]

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=dtype or torch.float32, enabled=dtype is not None):
            outputs = model(images, lidar2img)
        loss, _ = criterion(outputs, targets)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 5.0)
        optimizer.step()

    for _ in range(warmup):
        step()
    windows = []
    for _ in range(repeats):
        torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(steps):
            step()
        torch.cuda.synchronize()
        windows.append((time.perf_counter() - start) / steps * 1e3)
    return windows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where the results go (written atomically)")
    parser.add_argument("--batch", type=int, default=8, help="samples per step")
    parser.add_argument("--precision", nargs="+", choices=sorted(AUTOCAST), default=["bf16", "fp32"])
    parser.add_argument("--steps", type=int, default=15, help="steps per timing window")
    parser.add_argument("--repeats", type=int, default=3, help="timing windows per precision")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    args = parser.parse_args()
    assert torch.cuda.is_available(), "the benchmark needs a CUDA device"
    results = {
        "gpu": torch.cuda.get_device_name(),
        "torch": torch.__version__,
        "polarbev": str(Path(polarbev.__file__).resolve().parents[1]),
        "batch": args.batch,
        "rows": [],
    }
    for precision in args.precision:
        windows = step_ms(args.batch, precision, args.steps, args.repeats, args.warmup)
        row = {"precision": precision, "step_ms": statistics.median(windows), "windows_ms": windows}
        row["samples_per_s"] = args.batch / row["step_ms"] * 1e3
        results["rows"].append(row)
        print(json.dumps(row), flush=True)
    atomic_write_text(args.json, json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
