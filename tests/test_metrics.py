"""Known-answer tests of polarbev.metrics, including a 2-process gloo reduction."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from polarbev.losses import IGNORE_INDEX
from polarbev.metrics import IoUMetric, PanopticMetric


def logits_from_mask(mask: torch.Tensor) -> torch.Tensor:
    """(B, X, Y) {0, 1} mask -> (B, 2, X, Y) logits whose argmax is the mask."""
    return torch.stack([1 - mask.float(), mask.float()], dim=1)


def square(size: int = 12, x: int = 2, y: int = 2, side: int = 4, value: int = 1) -> torch.Tensor:
    """(1, size, size) int64 map with a side x side square of ``value`` at (x, y)."""
    canvas = torch.zeros(1, size, size, dtype=torch.int64)
    canvas[0, x : x + side, y : y + side] = value
    return canvas


def panoptic(predicted: torch.Tensor, target: torch.Tensor, segmentation: torch.Tensor | None = None) -> dict:
    metric = PanopticMetric()
    metric.update(predicted, target, segmentation)
    return metric.compute()


# ---------------------------------------------------------------- IoU


def test_iou_perfect_and_empty_prediction() -> None:
    target = square()
    perfect = IoUMetric()
    perfect.update(logits_from_mask(target), target)
    assert perfect.compute()["iou"] == 1.0
    empty = IoUMetric()
    empty.update(logits_from_mask(torch.zeros_like(target)), target)
    assert empty.compute() == {"iou": 0.0, "tp": 0.0, "fp": 0.0, "fn": 16.0}


def test_iou_shifted_square() -> None:
    metric = IoUMetric()
    metric.update(logits_from_mask(square(x=3)), square())
    assert metric.compute()["iou"] == pytest.approx(12 / 20)


def test_iou_accumulates_over_split_not_per_image_mean() -> None:
    target_a, target_b = torch.zeros(1, 4, 4, dtype=torch.int64), torch.zeros(1, 4, 4, dtype=torch.int64)
    target_a[0, 0, 0] = 1  # image A: predicted exactly, IoU 1
    target_b[0, 0, 0] = 1  # image B: 1 TP and 3 FP, IoU 1/4
    prediction_b = target_b.clone()
    prediction_b[0, 1, :3] = 1
    metric = IoUMetric()
    metric.update(logits_from_mask(target_a), target_a)
    metric.update(logits_from_mask(prediction_b), target_b)
    assert metric.compute()["iou"] == pytest.approx(2 / 5)  # the per-image mean would be 0.625


def test_iou_excludes_ignored_pixels() -> None:
    target = square()
    target[0, 0, :] = IGNORE_INDEX
    prediction = square().clone()
    prediction[0, 0, :] = 1  # predicted vehicle on ignored pixels: not false positives
    metric = IoUMetric()
    metric.update(logits_from_mask(prediction), target)
    assert metric.compute()["iou"] == 1.0


def test_iou_reset_and_empty_split() -> None:
    metric = IoUMetric()
    metric.update(logits_from_mask(square()), torch.zeros_like(square()))
    metric.reset()
    assert metric.compute()["iou"] == 0.0  # 0 / 0 is defined as 0


# ---------------------------------------------------------------- panoptic


def test_panoptic_perfect_prediction() -> None:
    target = square() + square(x=7, y=7, value=2)
    predicted = square(value=5) + square(x=7, y=7, value=9)  # ids need not agree
    result = panoptic(predicted, target)
    assert (result["pq"], result["sq"], result["rq"], result["tp"]) == (1.0, 1.0, 1.0, 2.0)


def test_panoptic_empty_prediction() -> None:
    result = panoptic(torch.zeros_like(square()), square())
    assert result == {"pq": 0.0, "sq": 0.0, "rq": 0.0, "iou_sum": 0.0, "tp": 0.0, "fp": 0.0, "fn": 1.0}


def test_panoptic_square_shifted_by_one_matches() -> None:
    result = panoptic(square(x=3), square())
    assert result["pq"] == pytest.approx(12 / 20)
    assert result["sq"] == pytest.approx(12 / 20)
    assert (result["rq"], result["tp"], result["fp"], result["fn"]) == (1.0, 1.0, 0.0, 0.0)


def test_panoptic_square_shifted_by_two_is_fp_and_fn() -> None:
    result = panoptic(square(x=4), square())  # IoU 8 / 24 < 0.5
    assert (result["pq"], result["tp"], result["fp"], result["fn"]) == (0.0, 0.0, 1.0, 1.0)


def test_panoptic_merged_equal_instances_match_neither() -> None:
    target = square(y=2) + square(y=6, value=2)  # two touching 4x4 squares
    predicted = torch.zeros_like(target)
    predicted[0, 2:6, 2:10] = 1  # one 4x8 blob over both: IoU 16 / 32 = 0.5 is not > 0.5
    result = panoptic(predicted, target)
    assert (result["pq"], result["tp"], result["fp"], result["fn"]) == (0.0, 0.0, 1.0, 2.0)


def test_panoptic_merged_unequal_instances_match_the_larger() -> None:
    target = torch.zeros(1, 12, 12, dtype=torch.int64)
    target[0, 2:6, 2:8] = 1  # 24 cells
    target[0, 2:6, 8:10] = 2  # 8 cells
    predicted = (target > 0).long() * 3  # one blob of 32 cells: IoU 0.75 with the first, 0.25 with the second
    result = panoptic(predicted, target)
    assert (result["tp"], result["fp"], result["fn"]) == (1.0, 0.0, 1.0)
    assert result["sq"] == pytest.approx(0.75)
    assert result["rq"] == pytest.approx(1 / 1.5)
    assert result["pq"] == pytest.approx(0.75 / 1.5)


def test_panoptic_void_pixels_are_removed_from_both_sides() -> None:
    target = square()
    segmentation = (target > 0).long()
    segmentation[0, 9:, 9:] = IGNORE_INDEX
    predicted = square(x=3) * 4 + square(x=9, y=9, side=3, value=7)  # second blob lies wholly in void
    segmentation[0, 6, 2:6] = IGNORE_INDEX  # the shifted square's extra row is void: IoU becomes 12 / 16
    result = panoptic(predicted, target, segmentation)
    assert (result["tp"], result["fp"], result["fn"]) == (1.0, 0.0, 0.0)
    assert result["pq"] == pytest.approx(12 / 16)


def test_panoptic_accumulates_over_batches() -> None:
    metric = PanopticMetric()
    metric.update(square(x=3), square())  # TP, IoU 0.6
    metric.update(torch.cat([square(x=4), square()]), torch.cat([square(), square()]))  # FP + FN, then TP IoU 1
    result = metric.compute()
    assert (result["tp"], result["fp"], result["fn"]) == (2.0, 1.0, 1.0)
    assert result["pq"] == pytest.approx(1.6 / 3)


# ---------------------------------------------------------------- distributed


def random_samples(count: int, size: int = 24) -> list[tuple[torch.Tensor, ...]]:
    """(logits, segmentation target, predicted instances, target instances), each with batch 1."""
    generator = torch.Generator().manual_seed(7)
    samples = []
    for _ in range(count):
        target = torch.zeros(1, size, size, dtype=torch.int64)
        predicted = torch.zeros_like(target)
        for instance_id in range(1, 5):
            x, y, w, h = torch.randint(0, size - 6, (4,), generator=generator).tolist()
            target[0, x : x + 2 + w % 5, y : y + 2 + h % 5] = instance_id
            dx, dy = torch.randint(-2, 3, (2,), generator=generator).tolist()
            predicted[0, max(x + dx, 0) : x + dx + 2 + w % 5, max(y + dy, 0) : y + dy + 2 + h % 5] = instance_id
        segmentation = (target > 0).long()
        segmentation[0, :2] = IGNORE_INDEX
        samples.append((logits_from_mask(predicted > 0), segmentation, predicted, target))
    return samples


def evaluate(samples: list[tuple[torch.Tensor, ...]]) -> dict[str, float]:
    iou, pq = IoUMetric(), PanopticMetric()
    for logits, segmentation, predicted, target in samples:
        iou.update(logits, segmentation)
        pq.update(predicted, target, segmentation)
    return {**iou.compute(), **{f"panoptic_{key}": value for key, value in pq.compute().items()}}


def distributed_worker(rank: int, world_size: int, init_file: str, out_dir: str, count: int) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size)
    try:
        result = evaluate(random_samples(count)[rank::world_size])
        torch.save(result, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_rank_gloo_reduction_equals_single_process(tmp_path: Path) -> None:
    count = 9  # odd, so the ranks see different numbers of samples
    mp.spawn(distributed_worker, args=(2, str(tmp_path / "pg_init"), str(tmp_path), count), nprocs=2, join=True)
    single = evaluate(random_samples(count))
    assert 0.0 < single["panoptic_pq"] < 1.0 and single["panoptic_fp"] > 0  # a non-trivial case
    for rank in range(2):
        assert torch.load(tmp_path / f"rank{rank}.pt") == single  # exact, not approximate
    assert evaluate(random_samples(count)[0::2]) != single  # one rank's own share alone differs
