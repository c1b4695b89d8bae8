"""BEV targets from annotated boxes (SPEC section 3): pure functions, no dataset code.

Boxes arrive as footprints in the BEV frame (metres, x forward, y left); tensors are indexed
[x_index, y_index]. The grid's ``rasterisation`` chooses which cells a footprint covers and where an
instance's centre is:

- ``"exact"``: the cells whose centre lies inside the footprint or on its boundary (exact half-plane
  tests in float64, no vertex rounding, hence no half-cell shift); the centre is the mean cell.
- ``"paper"``: the authors' labels (FIERY's ``_get_poly_region_in_image`` and ``cv2.fillPoly``, computed
  here without OpenCV, for all boxes at once). Each corner (x, y) becomes the integer cell coordinate
  (round((x - x_min) / res), round((y - y_min) / res)), rounded half to even (:func:`paper_corners`),
  and the cells are those ``cv2.fillPoly(image, [corners[:, ::-1]], 1)`` paints on the (X, Y) image indexed
  [x_index, y_index] (OpenCV's rows are x_index, its columns y_index: the authors swap the corners to
  (column, row)): the integer polygon's scanline fill, boundary included, plus the 8-connected line of
  every edge, which also paints cells just outside sloped edges and gives slivers cells. The centre
  is the mean cell rounded half to even per axis (:func:`_instance_centres`). These are the cells of
  OpenCV 4.5.5, the authors' pin; later OpenCV (opencv/opencv#23076, 2023; 4.11 tested) aims the fill
  of an edge that leaves the image along its clipped line, which moves a few cells of some boxes across
  the grid's edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from polarbev.config import BEVGridConfig, VisibilityMode
from polarbev.data.nuscenes_names import is_vehicle
from polarbev.data.transforms import footprint_corners

IGNORE = 255
"""Ignore value of ``segmentation`` ("ignore" mode), ``offset`` and ``visibility``."""

FIXED_SHIFT = 16
"""Fractional bits of OpenCV's fixed-point polygon edges (``XY_SHIFT``)."""

CENTERNESS_SIGMA = 3.0
"""sigma (cells) of the centerness Gaussian exp(-d^2 / sigma^2)."""

CENTERNESS_RADIUS = math.ceil(CENTERNESS_SIGMA * math.sqrt(150 * math.log(2))) + 1
"""Radius (cells, 32) of the window around an instance's centre outside which its centerness is exactly 0.

float32(exp(-x)) is 0 once exp(-x) <= 2^-150 (half the smallest float32 subnormal, a tie rounding to
even), i.e. for x >= 150 ln 2 ~ 103.97; a cell more than this radius from the centre along x or y has
d^2 / sigma^2 > 32^2 / 9 ~ 113.8, well past that bound.
"""

VISIBILITY_MODES: tuple[VisibilityMode, ...] = ("mask", "keep", "ignore")


@dataclass(frozen=True)
class BEVBoxes:
    """Annotated boxes in the BEV frame.

    Attributes:
        footprints: (M, 4, 2) float64, the bottom corners (x, y) metres, in order around the box.
        categories: M nuScenes category names.
        visibility: (M,) int64 visibility tokens 1..4.
    """

    footprints: np.ndarray
    categories: tuple[str, ...]
    visibility: np.ndarray

    def __post_init__(self) -> None:
        count = len(self.categories)
        if self.footprints.shape != (count, 4, 2) or self.visibility.shape != (count,):
            raise ValueError(
                f"BEVBoxes: footprints must be ({count}, 4, 2) and visibility ({count},) for {count} categories, "
                f"got {self.footprints.shape} and {self.visibility.shape}"
            )
        bad = self.visibility[(self.visibility < 1) | (self.visibility > 4)]
        if bad.size:
            raise ValueError(f"BEVBoxes: visibility tokens must be 1..4, got {sorted(set(bad.tolist()))}")

    @classmethod
    def from_poses(
        cls,
        centres: np.ndarray,
        lengths_widths: np.ndarray,
        yaws: np.ndarray,
        categories: Sequence[str],
        visibility: Sequence[int],
    ) -> BEVBoxes:
        """Boxes from centres (M, 2) metres, (length, width) (M, 2) metres and yaws (M,) radians (the
        length runs along the heading)."""
        footprints = footprint_corners(centres, lengths_widths, yaws)
        return cls(footprints, tuple(categories), np.asarray(visibility, np.int64).reshape(-1))


def _bounding_cells(
    low: np.ndarray, high: np.ndarray, grid: BEVGridConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every cell of every box's index rectangle ``low`` .. ``high`` (M, 2) int64 (x_index, y_index),
    inclusive, clipped to the grid.

    Returns (box, x_index, y_index), int64 (K,) each, in box order and, within a box, x-major.
    """
    num_x, num_y = grid.shape
    start = np.maximum(low, 0)
    sizes = np.maximum(np.minimum(high, (num_x - 1, num_y - 1)) - start + 1, 0)
    counts = sizes[:, 0] * sizes[:, 1]
    box = np.repeat(np.arange(len(low)), counts)
    local = np.arange(box.size) - np.repeat(np.cumsum(counts) - counts, counts)
    return box, start[box, 0] + local // sizes[box, 1], start[box, 1] + local % sizes[box, 1]


def _exact_cells(footprints: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells whose centre lies inside or on each convex footprint of ``footprints`` (M, 4, 2) metres.

    Returns (box, x_index, y_index) as :func:`_bounding_cells`. Every box is tested only on the cells of
    its bounding rectangle (clipped to the grid), all boxes at once.
    """
    polygons = np.asarray(footprints, np.float64).reshape(-1, 4, 2)
    following = np.roll(polygons, -1, axis=1)
    area = np.sum(polygons[..., 0] * following[..., 1] - following[..., 0] * polygons[..., 1], axis=1)
    # Clockwise footprints are reversed, so that the inside lies left of every edge.
    polygons = np.where((area < 0)[:, None, None], polygons[:, ::-1], polygons)
    ends = np.roll(polygons, -1, axis=1)
    res = grid.resolution
    origin = (grid.x_range[0], grid.y_range[0])
    low = np.floor((polygons.min(axis=1) - origin) / res - 0.5).astype(np.int64)
    high = np.ceil((polygons.max(axis=1) - origin) / res - 0.5).astype(np.int64)
    box, ix, iy = _bounding_cells(low, high, grid)
    px = grid.x_range[0] + (ix + 0.5) * res
    py = grid.y_range[0] + (iy + 0.5) * res
    tolerance = -1e-9 * np.maximum(1.0, np.abs(polygons).max(axis=(1, 2)))[box]
    inside = np.ones(box.shape, bool)
    for corner in range(4):
        start_x, start_y = polygons[box, corner, 0], polygons[box, corner, 1]
        end_x, end_y = ends[box, corner, 0], ends[box, corner, 1]
        inside &= (end_x - start_x) * (py - start_y) - (end_y - start_y) * (px - start_x) >= tolerance
    return box[inside], ix[inside], iy[inside]


def paper_corners(footprints: np.ndarray, grid: BEVGridConfig) -> np.ndarray:
    """The authors' integer polygon of each footprint: (M, 4, 2) int64 (x_index, y_index) of the corners.

    As FIERY's ``_get_poly_region_in_image``: ``round((p - start + res / 2) / res)`` per axis, with
    ``start = min + res / 2`` the centre of cell 0, i.e. ``(p - min) / res`` (the corner's distance from
    the grid's low edge in cells), rounded half to even (``np.round``, as the authors).
    """
    res = grid.resolution
    start = np.array([grid.x_range[0], grid.y_range[0]]) + res / 2
    return np.round((np.asarray(footprints, np.float64) - start + res / 2) / res).astype(np.int64)


def _trunc_div(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """Integer division rounding toward zero, as C's (``denominator`` nonzero)."""
    quotient = np.abs(numerator) // np.abs(denominator)
    return np.where((numerator < 0) != (denominator < 0), -quotient, quotient)


def _outcode(x: np.ndarray, y: np.ndarray, right: int, bottom: int) -> np.ndarray:
    """cv2.clipLine's region code: 1 left of column 0, 2 right of ``right``, 4 above row 0, 8 below ``bottom``."""
    return (x < 0) * 1 + (x > right) * 2 + (y < 0) * 4 + (y > bottom) * 8


def _clip_segments(
    start: np.ndarray, end: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cv2.clipLine(Size(width, height), start, end)`` on E segments at once.

    ``start``, ``end`` (E, 2) int64 points (column, row). Returns the clipped start and end (E, 2) and
    whether each segment meets the image (E,) bool. The quotients truncate toward zero, as OpenCV's.
    """
    xs, ys = [start[:, 0], end[:, 0]], [start[:, 1], end[:, 1]]
    right, bottom = width - 1, height - 1
    codes = [_outcode(xs[k], ys[k], right, bottom) for k in range(2)]
    clipped = ((codes[0] & codes[1]) == 0) & ((codes[0] | codes[1]) != 0)
    for k in range(2):  # onto row 0 or the bottom row, the start first, the end along the updated line
        move = clipped & ((codes[k] & 12) != 0)
        row = np.where(codes[k] < 8, 0, bottom)
        rise = np.where(move, ys[1] - ys[0], 1)
        xs[k] = np.where(move, xs[k] + _trunc_div((row - ys[k]) * (xs[1] - xs[0]), rise), xs[k])
        ys[k] = np.where(move, row, ys[k])
        codes[k] = np.where(move, _outcode(xs[k], ys[k], right, bottom), codes[k])
    clipped &= ((codes[0] & codes[1]) == 0) & ((codes[0] | codes[1]) != 0)
    for k in range(2):  # then onto column 0 or the right column
        move = clipped & (codes[k] != 0)
        column = np.where(codes[k] == 1, 0, right)
        run = np.where(move, xs[1] - xs[0], 1)
        ys[k] = np.where(move, ys[k] + _trunc_div((column - xs[k]) * (ys[1] - ys[0]), run), ys[k])
        xs[k] = np.where(move, column, xs[k])
        codes[k] = np.where(move, 0, codes[k])
    return np.stack([xs[0], ys[0]], 1), np.stack([xs[1], ys[1]], 1), (codes[0] | codes[1]) == 0


def _outline_pixels(
    start: np.ndarray, end: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of ``cv2.line`` (1 pixel thick, LINE_8) from ``start`` to ``end`` (E, 2) int64 (column,
    row) on a ``width`` x ``height`` image, all segments at once.

    As OpenCV's line iterator: the segment is clipped (:func:`_clip_segments`) and walked from its end
    of smaller column; step k along the major axis (the one of the larger extent) is offset along
    the minor axis by k * minor / major rounded to the nearest integer, a tie toward the start.
    Returns (segment, column, row), int64 (P,) each.
    """
    start, end, meets = _clip_segments(start, end, width, height)
    flip = end[:, 0] < start[:, 0]
    start, end = np.where(flip[:, None], end, start), np.where(flip[:, None], start, end)
    extent = np.abs(end - start)
    major, minor = extent.max(axis=1), extent.min(axis=1)
    steep = extent[:, 1] > extent[:, 0]
    row_sign = np.where(end[:, 1] < start[:, 1], -1, 1)
    counts = np.where(meets, major + 1, 0)
    segment = np.repeat(np.arange(len(start)), counts)
    step = np.arange(segment.size) - np.repeat(np.cumsum(counts) - counts, counts)
    # ceil(k * minor / major - 1/2) in integers: the nearest offset, a tie rounding down (toward the start).
    offset = np.maximum(2 * minor[segment] * step + major[segment] - 1, 0) // np.maximum(2 * major[segment], 1)
    along_column = np.where(steep[segment], offset, step)
    along_row = np.where(steep[segment], step, offset) * row_sign[segment]
    return segment, start[segment, 0] + along_column, start[segment, 1] + along_row


def _scanline_cells(corners: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells cv2.fillPoly's scanline pass paints for each integer polygon of ``corners`` (M, 4, 2) int64
    (x_index, y_index), the map's rows being x_index and its columns y_index.

    A non-horizontal edge crosses rows ``top .. bottom - 1``, at the column its upper vertex's column plus
    (row - top) times its slope, in 16.16 fixed point with the slope truncated toward zero (OpenCV's
    arithmetic); a row is painted between consecutive pairs of its crossings, both ends included, i.e. a
    cell is painted when an odd number of crossings lie left of it or one lies on it. For a convex polygon
    these are the cells inside it or on its boundary, less some exactly on a sloped edge that the rounding
    of the fixed point misses (the outline paints those). Returns (box, x_index, y_index) as
    :func:`_bounding_cells`.
    """
    # (4, M) per edge k, which runs from corner k - 1 to corner k.
    first, second = np.roll(corners, 1, axis=1).transpose(1, 2, 0), corners.transpose(1, 2, 0)
    top, bottom = np.minimum(first[:, 0], second[:, 0]), np.maximum(first[:, 0], second[:, 0])
    upper_column = np.where(first[:, 0] <= second[:, 0], first[:, 1], second[:, 1])
    rise = second[:, 0] - first[:, 0]
    slope = _trunc_div((second[:, 1] - first[:, 1]) << FIXED_SHIFT, np.where(rise != 0, rise, 1))
    box, ix, iy = _bounding_cells(corners.min(axis=1), corners.max(axis=1), grid)
    counts = np.bincount(box, minlength=len(corners))  # box is sorted: repeating is a fast gather
    top, bottom, upper_column, slope = (
        np.repeat(value, counts, axis=1) for value in (top, bottom, upper_column, slope)
    )
    active = (top <= ix) & (ix < bottom)  # (4, K); horizontal edges are never active
    crossing = (upper_column << FIXED_SHIFT) + (ix - top) * slope
    column = iy << FIXED_SHIFT
    left = active & (crossing < column)
    on = active & (crossing == column)
    painted = (left[0] ^ left[1] ^ left[2] ^ left[3]) | on[0] | on[1] | on[2] | on[3]
    return box[painted], ix[painted], iy[painted]


def _paper_cells(footprints: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells of the authors' labels (FIERY's ``cv2.fillPoly`` of the rounded corners) of every footprint
    of ``footprints`` (M, 4, 2) metres: the scanline pass (:func:`_scanline_cells`) and the outline, each
    edge (corner k - 1, corner k) drawn first as a clipped 8-connected line (:func:`_outline_pixels`).

    Returns (box, x_index, y_index) as :func:`_bounding_cells`, each pair once.
    """
    corners = paper_corners(np.asarray(footprints).reshape(-1, 4, 2), grid)
    num_x, num_y = grid.shape
    # OpenCV points are (column, row) = (y_index, x_index), the authors' swap of the corners.
    points = corners[..., ::-1]
    segment, line_y, line_x = _outline_pixels(
        np.roll(points, 1, axis=1).reshape(-1, 2), points.reshape(-1, 2), num_y, num_x
    )
    scan_box, scan_x, scan_y = _scanline_cells(corners, grid)
    box = np.concatenate([scan_box, segment // 4])
    keys = np.unique((box * num_x + np.concatenate([scan_x, line_x])) * num_y + np.concatenate([scan_y, line_y]))
    return keys // (num_x * num_y), keys // num_y % num_x, keys % num_y


def _boxes_cells(footprints: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells of each footprint of ``footprints`` (M, 4, 2) metres under ``grid.rasterisation``.

    Returns (box, x_index, y_index), int64 (K,) each: one entry per (box, cell) pair, in box order.
    """
    if grid.rasterisation == "paper":
        return _paper_cells(footprints, grid)
    return _exact_cells(footprints, grid)


def footprint_cells(footprint: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray]:
    """Indices (x_index, y_index), int64 (K,) each, x-major, of the cells of the convex ``footprint``
    (4, 2) metres under ``grid.rasterisation`` (module docstring)."""
    _, ix, iy = _boxes_cells(np.asarray(footprint)[None], grid)
    return ix, iy


def _instance_centres(
    cell_ids: np.ndarray, cell_x: np.ndarray, cell_y: np.ndarray, count: int, grid: BEVGridConfig
) -> np.ndarray:
    """The centre (x_index, y_index) of each instance 1..``count`` from its cells (ids, x_index, y_index
    int64 (K,) each; every id has a cell): (count, 2) float64 cells.

    ``"exact"``: the instance's mean cell. ``"paper"``: the mean cell rounded half to even per axis, as
    FIERY's ``convert_instance_mask_to_center_and_offset_label`` (``x[mask].mean().round()``; torch's
    float32 mean rounds to the same integer for instances under 2^15 cells on grids under 512 cells a side).
    """
    # Sums of integer indices are exact in float64, so sum / count equals np.mean over the cells bit for bit.
    counts = np.bincount(cell_ids, minlength=count + 1)[1:]
    sums = [np.bincount(cell_ids, index, minlength=count + 1)[1:] for index in (cell_x, cell_y)]
    centres = np.stack(sums, 1) / counts[:, None]
    return np.round(centres) if grid.rasterisation == "paper" else centres


def _centre_targets(instance: np.ndarray, count: int, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray]:
    """``centerness`` (X, Y) and ``offset`` (2, X, Y) float32 of ``instance`` (X, Y) int64 ids 1..``count``
    (0 background): the max over instances of exp(-d^2 / sigma^2), d the distance (cells) to the instance's
    centre (:func:`_instance_centres`), and (centre - cell) inside the instances, 255 elsewhere."""
    shape = instance.shape
    cells = instance > 0
    cell_ids, cell_x, cell_y = instance[cells], *np.nonzero(cells)
    centres = _instance_centres(cell_ids, cell_x, cell_y, count, grid)
    centerness = np.zeros(shape, np.float32)
    offset = np.full((2, *shape), IGNORE, np.float32)
    offset[0][cells] = centres[cell_ids - 1, 0] - cell_x
    offset[1][cells] = centres[cell_ids - 1, 1] - cell_y
    low = np.clip(np.ceil(centres - CENTERNESS_RADIUS), 0, shape).astype(np.int64)
    high = np.clip(np.floor(centres + CENTERNESS_RADIUS) + 1, 0, shape).astype(np.int64)
    for (centre_x, centre_y), (low_x, low_y), (high_x, high_y) in zip(centres, low, high, strict=True):
        window = centerness[low_x:high_x, low_y:high_y]
        distance2 = (np.arange(low_x, high_x)[:, None] - centre_x) ** 2 + (
            np.arange(low_y, high_y)[None, :] - centre_y
        ) ** 2
        np.maximum(window, np.exp(-distance2 / CENTERNESS_SIGMA**2).astype(np.float32), out=window)
    return centerness, offset


def rasterise(boxes: BEVBoxes, grid: BEVGridConfig, mode: VisibilityMode = "mask") -> dict[str, torch.Tensor]:
    """The targets of one sample on ``grid``, in its ``rasterisation`` convention (module docstring).

    Only vehicles are drawn. Modes for visibility-1 (0-40 % visible) vehicles: ``"mask"`` drops them
    before rasterising, ``"keep"`` treats them like any vehicle, ``"ignore"`` marks their cells 255 in
    ``segmentation`` (unless a kept vehicle covers them) with visibility 1, and gives them no instance.
    Later boxes overwrite earlier ones; instance ids are renumbered 1..N in box order over the
    instances that keep at least one cell.

    Returns (X, Y = grid.shape):
        segmentation: int64 (X, Y), 1 vehicle, 0 background, 255 ignored.
        instance: int64 (X, Y), ids 1..N, 0 background.
        centerness: float32 (1, X, Y), max over instances of exp(-d^2 / sigma^2), d the distance (cells)
            to the instance's centre (the mean cell, rounded half to even on ``"paper"``
            grids), sigma = 3 cells.
        offset: float32 (2, X, Y), (centre - cell) in cells, channels (x, y); 255 outside instances.
        visibility: int64 (X, Y), the visibility token 1..4 of the vehicle drawn there, 255 elsewhere.
    """
    if mode not in VISIBILITY_MODES:
        raise ValueError(f"unknown visibility mode {mode!r}; choose one of {VISIBILITY_MODES}")
    shape = grid.shape
    tokens = np.asarray(boxes.visibility, np.int64)
    vehicle = np.array([is_vehicle(category) for category in boxes.categories], bool).reshape(-1)
    faint = vehicle & (tokens == 1) & (mode != "keep")
    kept = vehicle & ~faint
    drawn = np.flatnonzero(kept | (faint & (mode == "ignore")))
    box, ix, iy = _boxes_cells(boxes.footprints[drawn], grid)
    box = drawn[box]
    cell = ix * shape[1] + iy
    # A cell shows the last kept box over it (later boxes overwrite earlier ones, and a faint box never
    # overwrites a kept one); a faint box only marks the cells that no kept box covers.
    last = np.zeros(shape[0] * shape[1], np.int64)
    is_kept = kept[box]
    np.maximum.at(last, cell[is_kept], box[is_kept] + 1)
    faint_cover = np.zeros(last.shape, bool)
    faint_cover[cell[~is_kept]] = True
    ignored = (faint_cover & (last == 0)).reshape(shape)
    visibility = np.where(last > 0, np.concatenate([[IGNORE], tokens])[last], IGNORE).reshape(shape)
    visibility[ignored] = 1
    ids = np.unique(last[last > 0])
    renumber = np.zeros(len(boxes.categories) + 1, np.int64)
    renumber[ids] = np.arange(1, len(ids) + 1)
    instance = renumber[last].reshape(shape)
    segmentation = (instance > 0).astype(np.int64)
    segmentation[ignored] = IGNORE
    centerness, offset = _centre_targets(instance, len(ids), grid)
    return {
        "segmentation": torch.from_numpy(segmentation),
        "instance": torch.from_numpy(instance),
        "centerness": torch.from_numpy(centerness[None]),
        "offset": torch.from_numpy(offset),
        "visibility": torch.from_numpy(visibility),
    }
