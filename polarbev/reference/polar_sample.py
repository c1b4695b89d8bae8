"""Pure-torch reference of ``polar_sample``: multi-view projection, bilinear sampling,
visibility mask and the weighted sum over cameras.

Readable and differentiable (features, heights and camera weights all get gradients);
it materialises a (B, N, P, C) intermediate, which the fused kernel avoids.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from polarbev.reference.checks import expect_same_device, expect_shape, expect_size_pair

MIN_DEPTH = 1e-5
"""Points at depth <= MIN_DEPTH (metres along the optical axis) are invisible."""


Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]
"""``polar_sample``'s tensors in order: (features, lidar2img, cells, heights, camera_weights or None)."""


def check_polar_sample_inputs(inputs: Inputs, image_size: object) -> tuple[int, int]:
    """The one argument check of ``polar_sample`` (reference, kernels and fake implementation).

    Raises ``ValueError`` naming the argument, the expected shape and the one received; returns
    ``image_size`` as ``(H, W)`` integers.
    """
    features, lidar2img, cells, heights, camera_weights = inputs
    op = "polar_sample"
    batch, cameras, _, _, _ = expect_shape(
        op, "features", features, [("B", None), ("N", None), ("Hf", None), ("Wf", None), ("C", None)]
    )
    expect_shape(op, "lidar2img", lidar2img, [("B", batch), ("N", cameras), ("4", 4), ("4", 4)])
    points = expect_shape(op, "cells", cells, [("P", None), ("2", 2)])[0]
    expect_shape(op, "heights", heights, [("B", batch), ("P", points)])
    if camera_weights is not None:
        expect_shape(op, "camera_weights", camera_weights, [("B", batch), ("P", points), ("N", cameras)])
    expect_same_device(
        op, ("features", features), ("lidar2img", lidar2img), ("cells", cells), ("heights", heights),
        ("camera_weights", camera_weights),
    )  # fmt: skip
    return expect_size_pair(op, "image_size", image_size)


def project_points(
    lidar2img: torch.Tensor, cells: torch.Tensor, heights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project the 3-D cell points into every camera.

    Args:
        lidar2img: (B, N, 4, 4) BEV-frame point -> (u*d, v*d, d, 1) in input pixels.
        cells: (P, 2) cell (x, y) in metres.
        heights: (B, P) cell z in metres.

    Returns:
        u, v: (B, N, P) pixel coordinates (meaningless where ``depth <= MIN_DEPTH``).
        depth: (B, N, P) depth d in metres.
    """
    batch, num_points = heights.shape
    xy = cells.to(heights.dtype).unsqueeze(0).expand(batch, num_points, 2)
    ones = torch.ones_like(heights).unsqueeze(-1)
    points = torch.cat([xy, heights.unsqueeze(-1), ones], dim=-1)  # (B, P, 4)
    projected = torch.einsum("bnij,bpj->bnpi", lidar2img[:, :, :3, :].to(heights.dtype), points)
    depth = projected[..., 2]
    safe_depth = torch.where(depth > MIN_DEPTH, depth, torch.ones_like(depth))
    return projected[..., 0] / safe_depth, projected[..., 1] / safe_depth, depth


def visibility_mask(u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(B, N, P) bool: in front of the camera and strictly inside the image."""
    height, width = image_size
    return (depth > MIN_DEPTH) & (u > 0) & (u < width) & (v > 0) & (v < height)


def polar_sample(
    features: torch.Tensor,
    lidar2img: torch.Tensor,
    cells: torch.Tensor,
    heights: torch.Tensor,
    camera_weights: torch.Tensor | None = None,
    *,
    image_size: tuple[int, int],
) -> torch.Tensor:
    """Sample every camera's features at the projection of every cell and sum over cameras.

    ``out[b, p] = sum_n w[b, p, n] * mask[b, n, p] * bilinear(features[b, n], u / s_x - 0.5,
    v / s_y - 0.5)`` with ``s_x = W / Wf`` and ``s_y = H / Hf`` (the feature stride), zeros
    outside the feature map.

    Non-finite values: a projection that is not finite (NaN or inf in ``lidar2img``, ``cells`` or
    ``heights``) is outside the image, so that camera adds nothing to that cell (zeros where no
    camera sees it), on every path, and no tap outside the feature map is read; the camera weight of
    a camera that does not see a cell is not read either (a NaN there adds nothing). NaN in
    ``features`` or in a seeing camera's weight reaches the output.

    Args:
        features: (B, N, Hf, Wf, C) channels-last image features.
        lidar2img: (B, N, 4, 4) projection of BEV-frame points into input pixels.
        cells: (P, 2) cell (x, y) metres.
        heights: (B, P) cell z metres.
        camera_weights: (B, P, N) per-camera weights, or None for a plain masked sum.
        image_size: (H, W) of the network input in pixels.

    Returns:
        (B, P, C) fused features, in the dtype of ``features``.

    Raises:
        ValueError: an argument of the wrong shape, dtype or device (:func:`check_polar_sample_inputs`).
    """
    height, width = check_polar_sample_inputs((features, lidar2img, cells, heights, camera_weights), image_size)
    batch, cameras, feat_h, feat_w, channels = features.shape
    points = cells.shape[0]
    compute_dtype = torch.promote_types(features.dtype, torch.float32)
    u, v, depth = project_points(lidar2img.to(compute_dtype), cells, heights.to(compute_dtype))
    mask = visibility_mask(u, v, depth, (height, width))
    # grid_sample with align_corners=False maps normalised -1..1 onto pixel edges, so
    # normalised = 2 * u / W - 1 is exactly the feature coordinate u / s_x - 0.5.
    outside = torch.full_like(u, -2.0)
    grid = torch.stack(
        [torch.where(mask, 2 * u / width - 1, outside), torch.where(mask, 2 * v / height - 1, outside)], dim=-1
    )
    maps = features.to(compute_dtype).permute(0, 1, 4, 2, 3).reshape(batch * cameras, channels, feat_h, feat_w)
    sampled = F.grid_sample(
        maps, grid.reshape(batch * cameras, 1, points, 2), mode="bilinear", padding_mode="zeros", align_corners=False
    ).reshape(batch, cameras, channels, points)  # sizes, not -1: an empty batch has no size to infer
    weight = mask.to(compute_dtype)
    if camera_weights is not None:  # where, not a product: a camera that does not see a cell adds nothing
        weight = torch.where(mask, camera_weights.to(compute_dtype).permute(0, 2, 1), 0.0)
    return torch.einsum("bncp,bnp->bpc", sampled, weight).to(features.dtype)
