"""Vehicle IoU and panoptic quality, accumulated over a split and across DDP ranks (SPEC section 7).

Both metrics keep integer counters only (an int64 tensor, see ``COUNTERS``), so accumulating
samples in any order or split over any number of ranks gives bit-identical results: a 2-rank run
equals a 1-rank run over the same samples exactly. The panoptic ΣIoU is therefore stored in fixed
point, ``round(IoU * 2**32)`` per match (error below 1.2e-10 per match; room for 2**31 matches).

Ratios with a zero denominator are 0 (FIERY's convention): an empty split scores IoU 0, and
SQ is 0 when nothing matched.

Distributed: when ``torch.distributed`` is initialised, :meth:`reduce` (and so :meth:`compute`)
is a collective: every rank must call it. The counters are summed with ``all_reduce`` on the
current CUDA device (``torch.cuda.current_device()``, set it per rank) when the backend is NCCL,
on the CPU otherwise (gloo); local counters are never modified, so ``compute`` can be called
repeatedly.

Shapes: ``B`` batch, ``X``/``Y`` BEV grid cells.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

from polarbev.losses import IGNORE_INDEX

IOU_FIXED_POINT_SCALE = 1 << 32
"""ΣIoU counter unit: one match of IoU ``u`` adds ``round(u * IOU_FIXED_POINT_SCALE)``."""


def all_reduce_sum(counts: torch.Tensor) -> torch.Tensor:
    """Sum of ``counts`` over all ranks (a copy of it without ``torch.distributed``), returned on the CPU."""
    if not (dist.is_available() and dist.is_initialized()):
        return counts.cpu().clone()
    if dist.get_backend() == dist.Backend.NCCL:
        device = torch.device("cuda", torch.cuda.current_device())
    else:
        device = torch.device("cpu")
    buffer = counts.to(device, copy=True)
    dist.all_reduce(buffer, op=dist.ReduceOp.SUM)
    return buffer.cpu()


def _ratio(numerator: float, denominator: float) -> float:
    return numerator / denominator if denominator > 0 else 0.0


class _CountingMetric:
    """Integer counters named by ``COUNTERS``, accumulated by ``update`` and summed across ranks."""

    COUNTERS: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Zero the local counters."""
        self._counts = torch.zeros(len(self.COUNTERS), dtype=torch.int64)

    def _accumulate(self, counts: torch.Tensor) -> None:
        # Counters follow the inputs' device, so updates on the GPU need no host synchronisation.
        self._counts = self._counts.to(counts.device) + counts

    def reduce(self) -> dict[str, int]:
        """Counters summed over all ranks (collective under ``torch.distributed``)."""
        return dict(zip(self.COUNTERS, all_reduce_sum(self._counts).tolist(), strict=True))

    def compute(self) -> dict[str, float]:
        """Metric values from the reduced counters (collective under ``torch.distributed``)."""
        return self._summarise(self.reduce())

    def _summarise(self, counts: dict[str, int]) -> dict[str, float]:
        raise NotImplementedError


class IoUMetric(_CountingMetric):
    """Vehicle-class IoU with TP/FP/FN pooled over every pixel of the split (not a mean of per-image IoUs).

    ``compute()`` returns "iou" = TP / (TP + FP + FN) and the counters "tp", "fp", "fn" (pixels).
    """

    COUNTERS = ("tp", "fp", "fn")

    def update(self, segmentation: torch.Tensor, target: torch.Tensor) -> None:
        """Accumulate a batch.

        Args:
            segmentation: (B, 2, X, Y) logits; the prediction is their argmax (1 = vehicle).
            target: (B, X, Y) int64 in {0, 1}; :data:`~polarbev.losses.IGNORE_INDEX` pixels are skipped.
        """
        if segmentation.dim() != 4 or segmentation.shape[1] != 2 or segmentation[:, 0].shape != target.shape:
            raise ValueError(
                f"expected logits (B, 2, X, Y) and target (B, X, Y), got {segmentation.shape}, {target.shape}"
            )
        predicted = segmentation.argmax(dim=1) == 1
        positive, negative = target == 1, target == 0
        true_positive = (predicted & positive).sum()
        self._accumulate(torch.stack([true_positive, (predicted & negative).sum(), positive.sum() - true_positive]))

    def _summarise(self, counts: dict[str, int]) -> dict[str, float]:
        iou = _ratio(counts["tp"], counts["tp"] + counts["fp"] + counts["fn"])
        return {"iou": iou, **{name: float(value) for name, value in counts.items()}}


def match_instances(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Panoptic matching of one sample's instances.

    A predicted and a target instance match when their IoU exceeds 0.5 (tested exactly in integers,
    ``2 * intersection > union``), which makes the matching unique. Id 0 is background in both.

    Args:
        predicted: (N,) int64 predicted instance ids of the kept pixels.
        target: (N,) int64 target instance ids of the same pixels.

    Returns:
        (4,) int64: TP, FP, FN and ΣIoU of the matches in units of ``1 / IOU_FIXED_POINT_SCALE``.
    """
    pred_ids, pred_index = torch.unique(predicted, return_inverse=True)
    target_ids, target_index = torch.unique(target, return_inverse=True)
    num_pred, num_target = pred_ids.numel(), target_ids.numel()
    overlap = torch.bincount(target_index * num_pred + pred_index, minlength=num_target * num_pred)
    overlap = overlap.view(num_target, num_pred)
    is_pred, is_target = pred_ids > 0, target_ids > 0
    pred_area, target_area = overlap.sum(dim=0)[is_pred], overlap.sum(dim=1)[is_target]
    intersection = overlap[is_target][:, is_pred]
    union = target_area[:, None] + pred_area[None, :] - intersection
    matched = 2 * intersection > union
    fixed_iou = torch.div(intersection * IOU_FIXED_POINT_SCALE + union // 2, union.clamp(min=1), rounding_mode="floor")
    true_positive = matched.sum()
    return torch.stack(
        [
            true_positive,
            is_pred.sum() - true_positive,
            is_target.sum() - true_positive,
            torch.where(matched, fixed_iou, torch.zeros_like(fixed_iou)).sum(),
        ]
    )


class PanopticMetric(_CountingMetric):
    """Vehicle panoptic quality with TP/FP/FN/ΣIoU pooled over the split.

    Matching per sample as :func:`match_instances`. Pixels whose target segmentation is
    :data:`~polarbev.losses.IGNORE_INDEX` are void, as in FIERY: they are removed from both the
    predicted and the target instances before intersections and unions are counted, so a predicted
    instance lying wholly in void is neither a TP nor an FP, and a target instance wholly in void
    is not an FN.

    ``compute()`` returns "pq" = ΣIoU / (TP + FP/2 + FN/2), "sq" = ΣIoU / TP, "rq" = TP / (TP + FP/2
    + FN/2), "iou_sum" (ΣIoU as a float) and the counters "tp", "fp", "fn" (instances).
    """

    COUNTERS = ("tp", "fp", "fn", "iou_sum")

    def update(
        self, predicted: torch.Tensor, target: torch.Tensor, target_segmentation: torch.Tensor | None = None
    ) -> None:
        """Accumulate a batch.

        Args:
            predicted: (B, X, Y) int64 predicted instance ids, 0 = background (e.g.
                :func:`polarbev.postprocess.predict_instances`); ids need not be consecutive.
            target: (B, X, Y) int64 target instance ids, 0 = background.
            target_segmentation: optional (B, X, Y) int64 target segmentation; its
                :data:`~polarbev.losses.IGNORE_INDEX` pixels are void.
        """
        if predicted.shape != target.shape or predicted.dim() != 3:
            raise ValueError(f"expected predicted and target (B, X, Y), got {predicted.shape}, {target.shape}")
        keep = torch.ones_like(target, dtype=torch.bool)
        if target_segmentation is not None:
            keep = target_segmentation != IGNORE_INDEX
        counts = [match_instances(p[k], t[k]) for p, t, k in zip(predicted, target, keep, strict=True)]
        if counts:
            self._accumulate(torch.stack(counts).sum(dim=0))

    def _summarise(self, counts: dict[str, int]) -> dict[str, float]:
        tp, fp, fn = counts["tp"], counts["fp"], counts["fn"]
        iou_sum = counts["iou_sum"] / IOU_FIXED_POINT_SCALE
        denominator = tp + 0.5 * fp + 0.5 * fn
        return {
            "pq": _ratio(iou_sum, denominator),
            "sq": _ratio(iou_sum, tp),
            "rq": _ratio(tp, denominator),
            "iou_sum": iou_sum,
            "tp": float(tp),
            "fp": float(fp),
            "fn": float(fn),
        }
