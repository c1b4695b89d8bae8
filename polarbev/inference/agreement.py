"""How closely two PolarBEV outputs agree (an engine's or an exported program's against the eager model's).

The vehicle IoU of two argmax maps says nothing where the reference sees no vehicle: two empty maps
would score a perfect 1.0 (and a candidate with a few spurious vehicle cells 0.0), whatever their
logits. So the IoU is taken only over the samples in which the reference finds vehicles, and is
``None`` (with a count of 0) when there are none; the logit differences, which measure agreement on
every sample, are reported always.
"""

from __future__ import annotations

import torch


def vehicle_iou(reference: torch.Tensor, candidate: torch.Tensor) -> tuple[float | None, int]:
    """IoU of the vehicle cells (argmax = 1) of two (B, 2, X, Y) segmentation-logit maps, pooled over
    the samples in which ``reference`` has a vehicle cell, and the number of those samples.

    Returns:
        (iou, samples): ``iou`` is None when ``samples`` is 0 (no sample to measure on).
    """
    ours, theirs = reference.argmax(1) == 1, candidate.argmax(1) == 1  # (B, X, Y)
    with_vehicles = ours.flatten(1).any(dim=1)
    samples = int(with_vehicles.sum())
    if samples == 0:
        return None, 0
    ours, theirs = ours[with_vehicles], theirs[with_vehicles]
    return int((ours & theirs).sum()) / int((ours | theirs).sum()), samples


def agreement(reference: dict[str, object], candidate: dict[str, object]) -> dict[str, float | int | None]:
    """How ``candidate``'s outputs agree with ``reference``'s (each a PolarBEV output dict).

    Returns:
        ``vehicle_iou`` (None when the reference finds no vehicle, see :func:`vehicle_iou`),
        ``vehicle_samples`` (the samples it is measured on) of ``samples``; the largest and the mean
        absolute differences of the segmentation logits (``max_logit_difference``,
        ``mean_logit_difference``); the largest absolute differences of the offset cells, centerness
        and heights (metres). Differences in float32.
    """

    def differences(name: str) -> torch.Tensor:
        return (reference[name].float() - candidate[name].float()).abs()

    def largest_difference(name: str) -> float:
        difference = differences(name)
        return float(difference.max()) if difference.numel() else 0.0  # the depth model has no heights

    iou, samples = vehicle_iou(reference["segmentation"], candidate["segmentation"])
    return {
        "vehicle_iou": iou,
        "vehicle_samples": samples,
        "samples": int(reference["segmentation"].shape[0]),
        "max_logit_difference": largest_difference("segmentation"),
        "mean_logit_difference": float(differences("segmentation").mean()),
        "max_offset_difference": largest_difference("offset"),
        "max_centerness_difference": largest_difference("centerness"),
        "max_height_difference": largest_difference("heights"),
    }


def describe(scores: dict[str, float | int | None], digits: int = 4) -> str:
    """``scores`` (of :func:`agreement` or the ONNX check) as ``key value, ...`` to ``digits`` significant
    digits, an IoU of None written ``n/a (no vehicle in the reference)``: never a number for it."""
    return ", ".join(
        f"{key} n/a (no vehicle in the reference)" if value is None else f"{key} {value:.{digits}g}"
        for key, value in scores.items()
    )
