"""Instance prediction from the segmentation, centerness and offset heads (SPEC section 7).

Pure torch, batched, on whatever device the inputs live. Shapes: ``B`` batch, ``X``/``Y`` BEV
grid cells (tensors indexed ``[..., x, y]``); offsets and centres are in cells, channel 0 along
x and channel 1 along y.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

CENTRE_THRESHOLD = 0.1
NMS_KERNEL = 3
MAX_CENTRES = 100


def find_instance_centres(
    centerness: torch.Tensor,
    threshold: float = CENTRE_THRESHOLD,
    nms_kernel: int = NMS_KERNEL,
    max_centres: int = MAX_CENTRES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Local maxima of the centerness map, highest first.

    A pixel is a centre when its centerness exceeds ``threshold`` and equals the maximum of its
    ``nms_kernel`` x ``nms_kernel`` window (so two equal neighbouring maxima both survive, as in
    FIERY). At most ``max_centres`` per sample are kept, those with the highest centerness.

    Args:
        centerness: (B, 1, X, Y) centerness in [0, 1].

    Returns:
        ``(centres, valid)``: centres (B, K, 2) float32 (x, y) cell indices sorted by decreasing
        centerness, ``K = min(max_centres, X * Y)``; valid (B, K) bool, False for padding slots.
    """
    scores = centerness.float()
    pooled = F.max_pool2d(scores, kernel_size=nms_kernel, stride=1, padding=nms_kernel // 2)
    is_peak = (scores == pooled) & (scores > threshold)
    ranked = torch.where(is_peak, scores, torch.full_like(scores, -1.0)).flatten(1)
    top_scores, flat_index = torch.topk(ranked, min(max_centres, ranked.shape[1]), dim=1)
    num_y = centerness.shape[-1]
    centres = torch.stack([flat_index // num_y, flat_index % num_y], dim=-1).float()
    return centres, top_scores > threshold


def group_pixels(
    foreground: torch.Tensor, offset: torch.Tensor, centres: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Assign each foreground pixel to the centre nearest to its vote ``pixel + offset``.

    Args:
        foreground: (B, X, Y) bool.
        offset: (B, 2, X, Y) predicted (centre - pixel) in cells.
        centres: (B, K, 2) centre cell indices; valid: (B, K) bool.

    Returns:
        (B, X, Y) int64 instance ids: ``1 + rank`` of the chosen centre (ranks as in ``centres``, so
        ids need not be consecutive), 0 on background and on samples without any valid centre.
    """
    _, num_x, num_y = foreground.shape
    grid_x, grid_y = torch.meshgrid(
        torch.arange(num_x, device=offset.device), torch.arange(num_y, device=offset.device), indexing="ij"
    )
    pixels = torch.stack([grid_x, grid_y]).float()
    votes = (pixels + offset.float()).flatten(2).transpose(1, 2)
    distance = torch.cdist(votes, centres, compute_mode="donot_use_mm_for_euclid_dist")
    distance = distance.masked_fill(~valid[:, None, :], float("inf"))
    nearest = distance.argmin(dim=2).view_as(foreground) + 1
    assign = foreground & valid.any(dim=1)[:, None, None]
    return torch.where(assign, nearest, torch.zeros_like(nearest))


def predict_instances(
    segmentation: torch.Tensor,
    centerness: torch.Tensor,
    offset: torch.Tensor,
    threshold: float = CENTRE_THRESHOLD,
    nms_kernel: int = NMS_KERNEL,
    max_centres: int = MAX_CENTRES,
) -> torch.Tensor:
    """Instance ids from the network heads.

    Args:
        segmentation: (B, 2, X, Y) logits; foreground = argmax is the vehicle class.
        centerness: (B, 1, X, Y) in [0, 1] (after the sigmoid).
        offset: (B, 2, X, Y) predicted (centre - pixel) in cells.

    Returns:
        (B, X, Y) int64 instance ids, 0 = background (see :func:`group_pixels`).
    """
    foreground = segmentation.argmax(dim=1) == 1
    centres, valid = find_instance_centres(centerness, threshold, nms_kernel, max_centres)
    return group_pixels(foreground, offset, centres, valid)
