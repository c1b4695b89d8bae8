"""FIERY's training losses for PolarBEV (SPEC section 6).

All functions compute in fp32 whatever the dtype of the network outputs (bf16/fp16 under
autocast), so the top-k selection, the squares and the means do not lose precision.

Shapes: ``B`` batch, ``X``/``Y`` BEV grid cells (tensors indexed ``[..., x, y]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

IGNORE_INDEX = 255
"""Label value of pixels excluded from the segmentation loss and metrics, and of offsets outside instances."""


@dataclass(frozen=True)
class LossConfig:
    """Configuration of :class:`PolarBEVLoss`.

    Attributes:
        class_weights: cross-entropy weight of (background, vehicle).
        top_k_ratio: fraction of the valid pixels of each sample kept by the top-k cross-entropy.
        aux_weight: weight of each deep-supervision (earlier-iteration) prediction's loss, in each of the three
            tasks (0.5, the authors').
        use_uncertainty: learn the task weights ``w_s, w_c, w_o``; when off they stay fixed at 0, so the
            total is ``S + C / 2 + O / 2``.
    """

    class_weights: tuple[float, float] = (1.0, 2.0)
    top_k_ratio: float = 0.25
    aux_weight: float = 0.5
    use_uncertainty: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.top_k_ratio <= 1.0:
            raise ValueError(f"LossConfig.top_k_ratio must be in (0, 1], got {self.top_k_ratio}")
        if len(self.class_weights) != 2 or min(self.class_weights) < 0:
            raise ValueError(f"LossConfig.class_weights must be two non-negative numbers, got {self.class_weights}")
        if self.aux_weight < 0:
            raise ValueError(f"LossConfig.aux_weight must be >= 0, got {self.aux_weight}")


def topk_cross_entropy(
    logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor, top_k_ratio: float
) -> torch.Tensor:
    """Weighted cross-entropy averaged over the hardest pixels of each sample.

    Per pixel the loss is ``class_weights[t] * -log softmax(logits)[t]`` (not normalised by the
    weights, as FIERY). Pixels labelled :data:`IGNORE_INDEX` are dropped first; of the ``n_b``
    remaining pixels of sample ``b`` the ``k_b = max(1, floor(top_k_ratio * n_b))`` largest losses
    are averaged. The result is the mean of those per-sample means over the samples with at least
    one valid pixel (with no ignored pixels this is exactly FIERY's batch-wide mean); a batch with
    no valid pixel gives a zero that still carries a graph.

    Args:
        logits: (B, C, X, Y) class logits, any float dtype.
        target: (B, X, Y) int64 labels in [0, C) or :data:`IGNORE_INDEX`.
        class_weights: (C,) per-class weights.
        top_k_ratio: fraction in (0, 1].

    Returns:
        0-dim fp32 tensor.
    """
    logits = logits.float()
    pixel_loss = F.cross_entropy(
        logits, target, weight=class_weights.to(logits), ignore_index=IGNORE_INDEX, reduction="none"
    ).flatten(1)
    valid = (target != IGNORE_INDEX).flatten(1)
    num_valid = valid.sum(dim=1)
    # The largest k_b any sample can have, known from the shape: no device sync to read k.max().
    k_bound = max(1, math.floor(top_k_ratio * pixel_loss.shape[1]))
    k = torch.clamp((num_valid * top_k_ratio).floor().long(), min=1, max=k_bound)
    # Valid losses are >= 0, so ranking the ignored pixels at -1 puts them after every valid one.
    ranked = torch.where(valid, pixel_loss, torch.full_like(pixel_loss, -1.0))
    hardest, _ = torch.topk(ranked, k_bound, dim=1)
    keep = torch.arange(hardest.shape[1], device=hardest.device) < k[:, None]
    per_sample = (hardest * keep).sum(dim=1) / k
    has_valid = num_valid > 0
    return (per_sample * has_valid).sum() / has_valid.sum().clamp(min=1)


def centerness_mse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over all pixels: prediction (B, 1, X, Y) in [0, 1], target alike; 0-dim fp32."""
    return F.mse_loss(prediction.float(), target.float())


def offset_l1(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 over the offset elements whose target is not :data:`IGNORE_INDEX`.

    Args:
        prediction: (B, 2, X, Y) predicted (centre - pixel) in cells.
        target: (B, 2, X, Y) target offsets, :data:`IGNORE_INDEX` outside instances.

    Returns:
        0-dim fp32 mean absolute error over the kept elements (both channels); 0 with a graph when
        no element is kept, never NaN.
    """
    target = target.float()
    keep = target != IGNORE_INDEX
    error = (prediction.float() - target).abs() * keep
    return error.sum() / keep.sum().clamp(min=1)


TASKS = ("segmentation", "centerness", "offset")
"""The three tasks, in the order of their uncertainty weights ``w_s, w_c, w_o``."""


class PolarBEVLoss(nn.Module):
    """Total loss with FIERY's uncertainty weighting.

    ``L = exp(-w_s) S + exp(-w_c) C / 2 + exp(-w_o) O / 2 + (w_s + w_c + w_o) / 2`` where, with the
    deep-supervision predictions ``auxiliary[i]`` of iterations 1..T-1 (the authors' recipe),
    ``S = topk_ce(segmentation) + aux_weight * sum_i topk_ce(auxiliary[i].segmentation)``,
    ``C = mse(centerness) + aux_weight * sum_i mse(auxiliary[i].centerness)`` (:func:`centerness_mse`) and
    ``O = l1(offset) + aux_weight * sum_i l1(auxiliary[i].offset)`` (:func:`offset_l1`): each iteration's
    terms are part of their task, so they share its weight. ``w_*`` are learnable scalars initialised
    to 0 (fixed 0 buffers when ``use_uncertainty`` is off); give them to the optimiser with the model
    parameters.
    """

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()
        self.register_buffer("class_weights", torch.tensor(self.config.class_weights, dtype=torch.float32))
        for name in ("w_s", "w_c", "w_o"):
            if self.config.use_uncertainty:
                self.register_parameter(name, nn.Parameter(torch.zeros(())))
            else:
                self.register_buffer(name, torch.zeros(()))

    def _task_loss(self, name: str, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if name == "segmentation":
            return topk_cross_entropy(prediction, target, self.class_weights, self.config.top_k_ratio)
        if name == "centerness":
            return centerness_mse(prediction, target)
        return offset_l1(prediction, target)

    def _task_losses(
        self,
        name: str,
        outputs: dict[str, torch.Tensor | list[dict[str, torch.Tensor]]],
        targets: dict[str, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss of the main map, ``aux_weight`` x the summed losses of the deep-supervision maps) of task ``name``."""
        main = self._task_loss(name, outputs[name], targets[name])
        auxiliary = main.new_zeros(())
        for predictions in outputs.get("auxiliary", []):
            auxiliary = auxiliary + self._task_loss(name, predictions[name], targets[name])
        return main, self.config.aux_weight * auxiliary

    def forward(
        self, outputs: dict[str, torch.Tensor | list[dict[str, torch.Tensor]]], targets: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss and its components.

        Args:
            outputs: "segmentation" (B, 2, X, Y) logits, "centerness" (B, 1, X, Y) in [0, 1],
                "offset" (B, 2, X, Y) cells, optional "auxiliary" list of dicts with the same three keys
                and shapes (the deep-supervision predictions).
            targets: "segmentation" (B, X, Y) int64, "centerness" (B, 1, X, Y), "offset" (B, 2, X, Y).

        Returns:
            ``(total, components)``: total is a 0-dim fp32 tensor with a graph; components are
            detached 0-dim fp32 tensors "total", "segmentation", "centerness", "offset" (the main maps'
            losses), "segmentation_aux", "centerness_aux", "offset_aux" (``aux_weight * sum`` of the
            deep-supervision losses, 0 when none), "w_s", "w_c", "w_o" (call ``.item()`` when logging).
        """
        device_type = outputs["segmentation"].device.type
        with torch.autocast(device_type=device_type, enabled=False):
            tasks = {name: self._task_losses(name, outputs, targets) for name in TASKS}
            w_s, w_c, w_o = self.w_s.float(), self.w_c.float(), self.w_o.float()
            (seg, seg_aux), (centre, centre_aux), (offset, offset_aux) = tasks.values()
            total = (
                torch.exp(-w_s) * (seg + seg_aux)
                + 0.5 * torch.exp(-w_c) * (centre + centre_aux)
                + 0.5 * torch.exp(-w_o) * (offset + offset_aux)
                + 0.5 * (w_s + w_c + w_o)
            )
        components = {"total": total}
        for name, (main, auxiliary) in tasks.items():
            components[name] = main
            components[f"{name}_aux"] = auxiliary
        components.update(w_s=w_s, w_c=w_c, w_o=w_o)
        return total, {name: value.detach() for name, value in components.items()}
