"""Pure-torch reference of ``depth_splat``: the "splat" of Lift-Splat, sum-pooling depth-weighted
image features of every frustum point into its BEV cell; and :func:`splat_intervals`, the sorted
interval index ("precomputed ranks") that the fused kernel pools by.

Every image-feature pixel (b, n, h, w) is lifted into D depth bins; frustum point p = (b, n, d, h, w)
carries ``depth[p] * features[b, n, h, w, :]`` into cell ``point_cells[p]`` of its own sample's
(A, R) grid, or nowhere when that is -1. The reference materialises the (B, N, D, Hf, Wf, C) outer
product, which the fused kernel avoids.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from polarbev import runtime
from polarbev.errors import InputValueError
from polarbev.reference.checks import expect_index_shape, expect_same_device, expect_shape, expect_size_pair

MAX_POINTS = 2**31 - 1
"""The most frustum points (B*N*D*Hf*Wf) an interval index holds: ``order`` keeps int32 point indices."""


class SplatIntervals(NamedTuple):
    """The points of every cell, as index ranges into one sorted order (:func:`splat_intervals`).

    order: (B*N*D*Hf*Wf,) int32 flat indices of the frustum points, stably sorted by global cell id
        g = b * A*R + cell, dropped points (cell -1) last.
    cell_starts: (B*A*R + 1,) int32; cell g's points are ``order[cell_starts[g]:cell_starts[g + 1]]``,
        ``cell_starts[-1]`` is the number of points that fall inside the grid.
    """

    order: torch.Tensor
    cell_starts: torch.Tensor


def _is_tracing() -> bool:
    """True under torch.jit tracing, torch.compile / torch.export, or ONNX export (values are symbolic there)."""
    return bool(torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export())


def unpack_intervals(op: str, intervals: object) -> tuple[torch.Tensor, torch.Tensor]:
    """``intervals`` as its two tensors (order, cell_starts); a ``ValueError`` naming ``op`` for anything
    that is not such a pair (a :class:`SplatIntervals` or a tuple)."""
    if isinstance(intervals, tuple | list) and len(intervals) == 2:
        order, cell_starts = intervals
        if isinstance(order, torch.Tensor) and isinstance(cell_starts, torch.Tensor):
            return order, cell_starts
    raise InputValueError(
        f"{op}: intervals must be SplatIntervals(order, cell_starts) from splat_intervals, "
        f"got {type(intervals).__name__}"
    )


def check_depth_splat_inputs(
    depth: torch.Tensor,
    features: torch.Tensor,
    point_cells: torch.Tensor,
    intervals: object,
    grid_shape: object,
    *,
    read_values: bool = True,
) -> tuple[int, int]:
    """The one argument check of ``depth_splat`` (reference, kernels and fake implementation).

    Shapes as in :func:`depth_splat`, ``features`` of ``depth``'s dtype, ``point_cells`` and both
    interval tensors int32, ``grid_shape`` two positive integers, all on one device; a ``ValueError``
    naming the argument, the expected shape or dtype and the one received otherwise. Reads shapes,
    dtypes and devices only (no device sync). With ``POLARBEV_DEBUG=1``
    (:func:`polarbev.runtime.debug_checks`) and ``read_values`` it also reads the values: every
    point cell -1 or in [0, A*R), and ``intervals`` equal to ``splat_intervals(point_cells, A*R)``
    (skipped while tracing and on the meta device, where values are symbolic).

    Returns:
        ``grid_shape`` as (A, R) integers.
    """
    op = "depth_splat"
    dims = [("B", None), ("N", None), ("D", None), ("Hf", None), ("Wf", None)]
    batch, cameras, bins, height, width = expect_shape(op, "depth", depth, dims)
    dims = [("B", batch), ("N", cameras), ("Hf", height), ("Wf", width), ("C", None)]
    expect_shape(op, "features", features, dims)
    if features.dtype != depth.dtype:
        raise InputValueError(f"{op}: features must have depth's dtype {depth.dtype}, got {features.dtype}")
    dims = [("B", batch), ("N", cameras), ("D", bins), ("Hf", height), ("Wf", width)]
    expect_index_shape(op, "point_cells", point_cells, dims)
    num_angular, num_radial = expect_size_pair(op, "grid_shape", grid_shape, letters="A, R")
    points = batch * cameras * bins * height * width
    if points > MAX_POINTS:
        raise InputValueError(f"{op}: point_cells must hold at most 2**31 - 1 points (int32 indices), got {points}")
    order, cell_starts = unpack_intervals(op, intervals)
    expect_index_shape(op, "intervals.order", order, [("B*N*D*Hf*Wf", points)])
    cells = batch * num_angular * num_radial
    expect_index_shape(op, "intervals.cell_starts", cell_starts, [("B*A*R + 1", cells + 1)])
    expect_same_device(
        op, ("depth", depth), ("features", features), ("point_cells", point_cells), ("intervals.order", order),
        ("intervals.cell_starts", cell_starts),
    )  # fmt: skip
    if read_values and runtime.debug_checks() and depth.device.type != "meta" and not _is_tracing():
        _check_values(point_cells, order, cell_starts, num_angular * num_radial)
    return num_angular, num_radial


def _check_values(point_cells: torch.Tensor, order: torch.Tensor, cell_starts: torch.Tensor, num_cells: int) -> None:
    """Raise ``ValueError`` for a point cell outside [-1, A*R) or intervals that are not those of ``point_cells``.

    Reads the tensors' values: a device sync or two.
    """
    op = "depth_splat"
    if point_cells.numel() > 0:
        low, high = int(point_cells.min()), int(point_cells.max())
        if low < -1 or high >= num_cells:
            raise InputValueError(
                f"{op}: point_cells must be -1 (dropped) or a cell index in [0, A*R) = [0, {num_cells}), "
                f"got values in [{low}, {high}]"
            )
    expected = splat_intervals(point_cells, num_cells)
    if not (torch.equal(order, expected.order) and torch.equal(cell_starts, expected.cell_starts)):
        raise InputValueError(
            f"{op}: intervals must be splat_intervals(point_cells, A*R = {num_cells}) of these point_cells, "
            "got another index (recompute it when the cells change)"
        )


def splat_intervals(point_cells: torch.Tensor, num_cells: int) -> SplatIntervals:
    """The interval index of ``point_cells``: every cell's points as a range of one sorted order.

    Plain torch ops with fixed output shapes (no host sync), so it runs under CUDA graphs,
    ``torch.compile`` and ``torch.export``. For a fixed camera rig compute it once and reuse it.

    Args:
        point_cells: (B, N, D, Hf, Wf) int32 flat cell index ``a * R + r`` of every frustum point in
            its own sample's grid, or -1 for a point outside the grid (any value outside
            [0, ``num_cells``) is dropped the same way).
        num_cells: A * R, the cells of one sample's grid.

    Returns:
        :class:`SplatIntervals` (order (B*N*D*Hf*Wf,) int32, cell_starts (B*A*R + 1,) int32).

    Raises:
        ValueError: ``point_cells`` not a 5-D int32 tensor, ``num_cells`` not a positive integer.
    """
    op = "splat_intervals"
    dims = [("B", None), ("N", None), ("D", None), ("Hf", None), ("Wf", None)]
    batch = expect_index_shape(op, "point_cells", point_cells, dims)[0]
    if isinstance(num_cells, bool) or not isinstance(num_cells, int) or num_cells <= 0:
        raise InputValueError(f"{op}: num_cells must be a positive integer (A * R), got {num_cells!r}")
    cells = point_cells.flatten(1).long()  # (B, N*D*Hf*Wf)
    sentinel = batch * num_cells
    offsets = torch.arange(batch, device=cells.device).unsqueeze(1) * num_cells
    global_ids = torch.where((cells >= 0) & (cells < num_cells), cells + offsets, sentinel).reshape(-1)
    sorted_ids, order = torch.sort(global_ids, stable=True)
    boundaries = torch.arange(sentinel + 1, device=cells.device)
    cell_starts = torch.searchsorted(sorted_ids, boundaries, out_int32=True)
    return SplatIntervals(order.to(torch.int32), cell_starts)


def frustum_pool(
    depth: torch.Tensor, features: torch.Tensor, point_cells: torch.Tensor, grid_shape: tuple[int, int]
) -> torch.Tensor:
    """The math of :func:`depth_splat` without its argument check (dense outer product, ``index_add_``).

    Dropped points (cell outside [0, A*R)) are sent to one spare row of the buffer, cut off at the
    end, so that no shape depends on the values (it traces as it runs).
    """
    batch, channels = depth.shape[0], features.shape[-1]
    num_angular, num_radial = grid_shape
    compute_dtype = torch.promote_types(features.dtype, torch.float32)
    frustum = depth.to(compute_dtype)[..., None] * features.to(compute_dtype)[:, :, None]  # (B, N, D, Hf, Wf, C)
    target, spare = _pooling_rows(point_cells, num_angular * num_radial)
    pooled = frustum.new_zeros(spare + 1, channels)
    pooled.index_add_(0, target.reshape(-1), frustum.reshape(-1, channels))
    bev = pooled[:spare].reshape(batch, num_angular, num_radial, channels).permute(0, 3, 1, 2)  # channels-last
    return bev.to(features.dtype, memory_format=torch.channels_last)


def _pooling_rows(point_cells: torch.Tensor, num_cells: int) -> tuple[torch.Tensor, int]:
    """(B, N, D, Hf, Wf) int64 row b * A*R + cell of every point in a (B*A*R + 1, C) buffer, dropped
    points at the spare last row; and that row's index B*A*R."""
    batch = point_cells.shape[0]
    cells = point_cells.long()
    spare = batch * num_cells
    offsets = torch.arange(batch, device=cells.device).view(batch, 1, 1, 1, 1) * num_cells
    return torch.where((cells >= 0) & (cells < num_cells), cells + offsets, spare), spare


def frustum_pool_backward(
    grad_out: torch.Tensor, depth: torch.Tensor, features: torch.Tensor, point_cells: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of :func:`frustum_pool` by their formula (no autograd), dense like it.

    Every point gathers the output gradient row of its cell (zero for a dropped point), g(p):
    grad_depth[p] = <features[b, n, h, w], g(p)> and grad_features[b, n, h, w] = sum over d of depth[p] g(p).

    Args:
        grad_out: (B, C, A, R) gradient of the output, any memory format.
        depth, features, point_cells: as in :func:`depth_splat`.

    Returns:
        grad_depth (B, N, D, Hf, Wf) and grad_features (B, N, Hf, Wf, C), contiguous, in the inputs' dtypes.
    """
    _, channels, num_angular, num_radial = grad_out.shape
    compute_dtype = torch.promote_types(features.dtype, torch.float32)
    target, spare = _pooling_rows(point_cells, num_angular * num_radial)
    rows = grad_out.to(compute_dtype).permute(0, 2, 3, 1).reshape(spare, channels)
    rows = torch.cat([rows, rows.new_zeros(1, channels)])  # the spare row: dropped points get no gradient
    gathered = rows[target]  # (B, N, D, Hf, Wf, C)
    grad_depth = (gathered * features.to(compute_dtype)[:, :, None]).sum(-1)
    grad_features = (gathered * depth.to(compute_dtype)[..., None]).sum(2)
    return grad_depth.to(depth.dtype).contiguous(), grad_features.to(features.dtype).contiguous()


def depth_splat(
    depth: torch.Tensor,
    features: torch.Tensor,
    point_cells: torch.Tensor,
    intervals: SplatIntervals,
    grid_shape: tuple[int, int],
) -> torch.Tensor:
    """Sum-pool the depth-weighted features of every frustum point into its BEV cell.

    out[b, :, cell] = sum of depth[p] * features[b, n(p), h(p), w(p), :] over the points p of sample b
    with point_cells[p] == cell; cells without points are 0. Accumulates in float32 (float64 for
    float64 inputs); differentiable in ``depth`` and ``features``.

    Args:
        depth: (B, N, D, Hf, Wf) per-pixel weight of every depth bin (e.g. softmax probabilities).
        features: (B, N, Hf, Wf, C) image features, channels-last, of ``depth``'s dtype.
        point_cells: (B, N, D, Hf, Wf) int32 cell ``a * R + r`` of every frustum point, -1 if dropped.
        intervals: :func:`splat_intervals` ``(point_cells, A * R)``; the reference checks only its
            shapes (its values, under ``POLARBEV_DEBUG=1``), the kernel pools by it.
        grid_shape: (A, R) cells of the BEV grid.

    Returns:
        (B, C, A, R) in ``torch.channels_last`` memory format, in the dtype of ``features``.

    Raises:
        ValueError: an argument of the wrong shape, dtype or device (:func:`check_depth_splat_inputs`).
    """
    size = check_depth_splat_inputs(depth, features, point_cells, intervals, grid_shape)
    return frustum_pool(depth, features, point_cells, size)
