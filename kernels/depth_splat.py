"""Triton kernels of ``depth_splat``: sorted-interval sum-pooling of depth-weighted image features
into BEV cells (the "splat" of Lift-Splat, as BEVPoolV2 does it); forward and backward.

Math and signatures are those of :func:`polarbev.reference.depth_splat`; the interval index is
:func:`polarbev.reference.depth_splat.splat_intervals`. Frustum point p (a flat index into the
(B, N, D, Hf, Wf) depth tensor) reads depth element p and feature row
``(p // (D*Hf*Wf)) * Hf*Wf + p % (Hf*Wf)`` of the (B*N*Hf*Wf, C) features. No (B, N, D, Hf, Wf, C)
intermediate and no atomics in either direction; float32 accumulation, outputs in the inputs' dtype.

- Forward (``_depth_splat_fwd_kernel``): one program per (global cell, block of channels) walks its
  interval ``order[cell_starts[g]:cell_starts[g + 1]]`` in chunks of ``BLOCK_P`` points; the only
  writer of its output row, which it writes even when empty (zeros), so the output needs no memset.
  Output buffer (B, A, R, C), returned as the (B, C, A, R) channels-last view.
- Backward, gradient of the features (``_depth_splat_bwd_features_kernel``): one program per
  (block of pixels, block of channels) loops over the D bins and gathers the output gradient at each
  point's cell: every pixel has one writer.
- Backward, gradient of the depth (``_depth_splat_bwd_depth_kernel``): one program per block of
  points, the dot product of the point's feature row and its cell's gradient row over C in chunks.

Block sizes: the channel block is ``min(next_power_of_2(C), 64)`` (:func:`channel_block`): the
model's C = 64 is one block, one program per cell then reads each feature row once; C = 60 masks 4
lanes; wider C splits into blocks of 64 (more programs, same registers). The point and pixel blocks
are autotuned over a few candidates per (C, size) key; the interpreter takes the first of each list.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch.library import wrap_triton

from ._common import new_output, tuning_configs

_FWD_CONFIGS = [
    triton.Config({"BLOCK_P": 16}, num_warps=2),
    triton.Config({"BLOCK_P": 8}, num_warps=1),
    triton.Config({"BLOCK_P": 32}, num_warps=4),
    triton.Config({"BLOCK_P": 64}, num_warps=4),
]
_BWD_FEATURES_CONFIGS = [
    triton.Config({"BLOCK_Q": 32}, num_warps=4),
    triton.Config({"BLOCK_Q": 16}, num_warps=2),
    triton.Config({"BLOCK_Q": 64}, num_warps=4),
    triton.Config({"BLOCK_Q": 128}, num_warps=8),
]
_BWD_DEPTH_CONFIGS = [
    triton.Config({"BLOCK_P": 64}, num_warps=4),
    triton.Config({"BLOCK_P": 32}, num_warps=2),
    triton.Config({"BLOCK_P": 128}, num_warps=4),
    triton.Config({"BLOCK_P": 256}, num_warps=8),
]


def channel_block(channels: int) -> int:
    """Channels per program: the next power of two of ``channels``, at most 64 (see the module docstring)."""
    return min(triton.next_power_of_2(max(channels, 1)), 64)


@triton.autotune(configs=tuning_configs(_FWD_CONFIGS), key=["C", "num_cells"])
@triton.jit
def _depth_splat_fwd_kernel(
    depth_ptr, features_ptr, order_ptr, starts_ptr, out_ptr, C, DHW, HW, num_cells, points,
    BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr,
):  # fmt: skip
    """out[g, c] = sum over the points p of cell g of depth[p] * features[row(p), c]; grid (B*A*R, cdiv(C, BLOCK_C)).

    Memory-safe for any interval index (its values are checked only under ``POLARBEV_DEBUG``): the
    interval is clipped to [0, points) and a point index outside [0, points) is skipped.
    """
    cell = tl.program_id(0)
    offs_c = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    start = tl.minimum(tl.maximum(tl.load(starts_ptr + cell), 0), points)
    end = tl.minimum(tl.maximum(tl.load(starts_ptr + cell + 1), start), points)
    acc = tl.zeros((BLOCK_P, BLOCK_C), dtype=tl.float32)
    for first in range(start, end, BLOCK_P):
        offs_p = first + tl.arange(0, BLOCK_P)
        pmask = offs_p < end
        point = tl.load(order_ptr + offs_p, mask=pmask, other=0)
        pmask = pmask & (point >= 0) & (point < points)
        weight = tl.load(depth_ptr + point, mask=pmask, other=0.0).to(tl.float32)
        row = ((point // DHW) * HW + point % HW).to(tl.int64)
        mask = pmask[:, None] & cmask[None, :]
        feats = tl.load(features_ptr + row[:, None] * C + offs_c[None, :], mask=mask, other=0.0)
        acc += weight[:, None] * feats.to(tl.float32)
    total = tl.sum(acc, axis=0)
    tl.store(out_ptr + cell.to(tl.int64) * C + offs_c, total.to(out_ptr.dtype.element_ty), mask=cmask)


@triton.autotune(configs=tuning_configs(_BWD_FEATURES_CONFIGS), key=["C", "D", "pixels"])
@triton.jit
def _depth_splat_bwd_features_kernel(
    grad_ptr, depth_ptr, cells_ptr, grad_features_ptr, pixels, C, N, D, HW, AR,
    BLOCK_C: tl.constexpr, BLOCK_Q: tl.constexpr,
):  # fmt: skip
    """grad_features[q, c] = sum over d of depth[p(q, d)] * grad[cell(p), c], dropped points skipped;
    pixel q = (b*N + n) * Hf*Wf + hw; grid (cdiv(B*N*Hf*Wf, BLOCK_Q), cdiv(C, BLOCK_C))."""
    offs_q = tl.program_id(0) * BLOCK_Q + tl.arange(0, BLOCK_Q)
    offs_c = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    qmask = offs_q < pixels
    cmask = offs_c < C
    image = offs_q // HW  # b * N + n
    first_point = image * D * HW + offs_q % HW  # the point of bin 0
    grad_rows = grad_ptr + (image // N).to(tl.int64)[:, None] * AR * C + offs_c[None, :]  # sample b's cell 0
    acc = tl.zeros((BLOCK_Q, BLOCK_C), dtype=tl.float32)
    for d in range(D):
        point = first_point + d * HW
        cell = tl.load(cells_ptr + point, mask=qmask, other=-1)
        valid = qmask & (cell >= 0) & (cell < AR)
        weight = tl.load(depth_ptr + point, mask=valid, other=0.0).to(tl.float32)
        mask = valid[:, None] & cmask[None, :]
        grad = tl.load(grad_rows + cell.to(tl.int64)[:, None] * C, mask=mask, other=0.0)
        acc += weight[:, None] * grad.to(tl.float32)
    out_offs = offs_q.to(tl.int64)[:, None] * C + offs_c[None, :]
    tl.store(grad_features_ptr + out_offs, acc.to(grad_features_ptr.dtype.element_ty),
             mask=qmask[:, None] & cmask[None, :])  # fmt: skip


@triton.autotune(configs=tuning_configs(_BWD_DEPTH_CONFIGS), key=["C", "points"])
@triton.jit
def _depth_splat_bwd_depth_kernel(
    grad_ptr, features_ptr, cells_ptr, grad_depth_ptr, points, C, N, DHW, HW, AR,
    BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr,
):  # fmt: skip
    """grad_depth[p] = dot(features[row(p)], grad[cell(p)]) over C (0 for a dropped point); grid (cdiv(P, BLOCK_P),)."""
    offs_p = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    pmask = offs_p < points
    cell = tl.load(cells_ptr + offs_p, mask=pmask, other=-1)
    valid = pmask & (cell >= 0) & (cell < AR)
    image = offs_p // DHW  # b * N + n
    feature_rows = features_ptr + ((image * HW + offs_p % HW).to(tl.int64) * C)[:, None]
    grad_rows = grad_ptr + (((image // N) * AR + cell).to(tl.int64) * C)[:, None]
    acc = tl.zeros((BLOCK_P, BLOCK_C), dtype=tl.float32)
    for first in range(0, C, BLOCK_C):
        offs_c = first + tl.arange(0, BLOCK_C)
        mask = valid[:, None] & (offs_c < C)[None, :]
        feats = tl.load(feature_rows + offs_c[None, :], mask=mask, other=0.0).to(tl.float32)
        grad = tl.load(grad_rows + offs_c[None, :], mask=mask, other=0.0).to(tl.float32)
        acc += feats * grad
    tl.store(grad_depth_ptr + offs_p, tl.sum(acc, axis=1).to(grad_depth_ptr.dtype.element_ty), mask=pmask)


def depth_splat_forward(
    depth: torch.Tensor,
    features: torch.Tensor,
    order: torch.Tensor,
    cell_starts: torch.Tensor,
    grid_shape: tuple[int, int],
    *,
    poison: bool = False,
) -> torch.Tensor:
    """Fused forward of ``depth_splat`` (arguments checked by the caller).

    Args:
        depth: (B, N, D, Hf, Wf) float32/float16/bfloat16 depth weights.
        features: (B, N, Hf, Wf, C) image features of ``depth``'s dtype.
        order: (B*N*D*Hf*Wf,) int32 point indices sorted by cell (``splat_intervals``).
        cell_starts: (B*A*R + 1,) int32 interval starts.
        grid_shape: (A, R).
        poison: NaN-fill the output before the kernel writes it.

    Returns:
        (B, C, A, R) channels-last (a view of a (B, A, R, C) buffer), in the dtype of ``features``.
    """
    batch, _, bins, height, width = depth.shape
    channels = features.shape[-1]
    num_angular, num_radial = grid_shape
    out = new_output((batch, num_angular, num_radial, channels), features.dtype, features.device, poison)
    if out.numel() > 0:
        cells, block_c = batch * num_angular * num_radial, channel_block(channels)
        wrap_triton(_depth_splat_fwd_kernel)[(cells, triton.cdiv(channels, block_c))](
            depth.contiguous(), features.contiguous(), order.contiguous(), cell_starts.contiguous(), out, channels,
            bins * height * width, height * width, cells, depth.numel(), BLOCK_C=block_c,
        )  # fmt: skip
    return out.permute(0, 3, 1, 2)


def depth_splat_backward(
    grad_out: torch.Tensor,
    depth: torch.Tensor,
    features: torch.Tensor,
    point_cells: torch.Tensor,
    *,
    poison: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients of :func:`depth_splat_forward` with respect to the depth and the features.

    Args:
        grad_out: (B, C, A, R) gradient of the output, in any memory format (made channels-last first).
        depth, features: as in the forward.
        point_cells: (B, N, D, Hf, Wf) int32 cell of every point, -1 (or any value outside [0, A*R)) if dropped.
        poison: NaN-fill both gradients before the kernels write them.

    Returns:
        grad_depth (B, N, D, Hf, Wf) in ``depth``'s dtype, grad_features (B, N, Hf, Wf, C) in ``features``' dtype.
    """
    batch, cameras, bins, height, width = depth.shape
    channels, (num_angular, num_radial) = features.shape[-1], grad_out.shape[2:]
    grad = grad_out.permute(0, 2, 3, 1).contiguous()  # (B, A, R, C)
    depth, features, point_cells = depth.contiguous(), features.contiguous(), point_cells.contiguous()
    grad_depth = new_output(tuple(depth.shape), depth.dtype, depth.device, poison)
    grad_features = new_output(tuple(features.shape), features.dtype, features.device, poison)
    cells, block_c = num_angular * num_radial, channel_block(channels)
    sizes = (channels, cameras)
    pixels, points = batch * cameras * height * width, depth.numel()
    if grad_features.numel() > 0:

        def pixel_grid(meta: dict) -> tuple[int, int]:
            return (triton.cdiv(pixels, meta["BLOCK_Q"]), triton.cdiv(channels, block_c))

        _depth_splat_bwd_features_kernel[pixel_grid](
            grad, depth, point_cells, grad_features, pixels, *sizes, bins, height * width, cells, BLOCK_C=block_c
        )
    if points > 0:

        def point_grid(meta: dict) -> tuple[int]:
            return (triton.cdiv(points, meta["BLOCK_P"]),)

        _depth_splat_bwd_depth_kernel[point_grid](
            grad, features, point_cells, grad_depth, points, *sizes, bins * height * width, height * width, cells,
            BLOCK_C=block_c,
        )  # fmt: skip
    return grad_depth, grad_features
