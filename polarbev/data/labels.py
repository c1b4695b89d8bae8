"""BEV targets from annotated boxes (SPEC section 3): pure functions, no dataset code.

Boxes arrive as footprints in the BEV frame (metres, x forward, y left). A cell belongs to a box
when the cell's centre lies inside the footprint or on its boundary (exact half-plane tests in
float64, no vertex rounding, hence no half-cell shift). Tensors are indexed [x_index, y_index].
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


def _boxes_cells(footprints: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells whose centre lies inside or on each convex footprint of ``footprints`` (M, 4, 2) metres.

    Returns (box, x_index, y_index), int64 (K,) each: one entry per (box, cell) pair, in box order and,
    within a box, x-major over its bounding cells. Every box is tested only on the cells of its
    bounding rectangle (clipped to the grid), all boxes at once.
    """
    polygons = np.asarray(footprints, np.float64).reshape(-1, 4, 2)
    following = np.roll(polygons, -1, axis=1)
    area = np.sum(polygons[..., 0] * following[..., 1] - following[..., 0] * polygons[..., 1], axis=1)
    # Clockwise footprints are reversed, so that the inside lies left of every edge.
    polygons = np.where((area < 0)[:, None, None], polygons[:, ::-1], polygons)
    ends = np.roll(polygons, -1, axis=1)
    num_x, num_y = grid.shape
    res = grid.resolution
    origin = (grid.x_range[0], grid.y_range[0])
    low = np.floor((polygons.min(axis=1) - origin) / res - 0.5).astype(np.int64)
    high = np.ceil((polygons.max(axis=1) - origin) / res - 0.5).astype(np.int64)
    start = np.maximum(low, 0)
    sizes = np.maximum(np.minimum(high, (num_x - 1, num_y - 1)) - start + 1, 0)
    counts = sizes[:, 0] * sizes[:, 1]
    box = np.repeat(np.arange(len(polygons)), counts)
    local = np.arange(box.size) - np.repeat(np.cumsum(counts) - counts, counts)
    ix = start[box, 0] + local // sizes[box, 1]
    iy = start[box, 1] + local % sizes[box, 1]
    px = grid.x_range[0] + (ix + 0.5) * res
    py = grid.y_range[0] + (iy + 0.5) * res
    tolerance = -1e-9 * np.maximum(1.0, np.abs(polygons).max(axis=(1, 2)))[box]
    inside = np.ones(box.shape, bool)
    for corner in range(4):
        start_x, start_y = polygons[box, corner, 0], polygons[box, corner, 1]
        end_x, end_y = ends[box, corner, 0], ends[box, corner, 1]
        inside &= (end_x - start_x) * (py - start_y) - (end_y - start_y) * (px - start_x) >= tolerance
    return box[inside], ix[inside], iy[inside]


def footprint_cells(footprint: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray]:
    """Indices (x_index, y_index), int64 (K,) each, of the cells whose centre lies inside or on the convex
    ``footprint`` (4, 2) metres."""
    _, ix, iy = _boxes_cells(np.asarray(footprint)[None], grid)
    return ix, iy


def rasterise(boxes: BEVBoxes, grid: BEVGridConfig, mode: VisibilityMode = "mask") -> dict[str, torch.Tensor]:
    """The targets of one sample on ``grid``.

    Only vehicles are drawn. Modes for visibility-1 (0-40 % visible) vehicles: ``"mask"`` drops them
    before rasterising, ``"keep"`` treats them like any vehicle, ``"ignore"`` marks their cells 255 in
    ``segmentation`` (unless a kept vehicle covers them) with visibility 1, and gives them no instance.
    Later boxes overwrite earlier ones; instance ids are renumbered 1..N in box order over the
    instances that keep at least one cell.

    Returns (X, Y = grid.shape):
        segmentation: int64 (X, Y), 1 vehicle, 0 background, 255 ignored.
        instance: int64 (X, Y), ids 1..N, 0 background.
        centerness: float32 (1, X, Y), max over instances of exp(-d^2 / sigma^2), d the distance (cells)
            to the instance's mean cell, sigma = 3 cells.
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
    centerness = np.zeros(shape, np.float32)
    offset = np.full((2, *shape), IGNORE, np.float32)
    # Mean cell of every instance: sums of integer indices are exact in float64, so sum / count equals
    # np.mean over the instance's cells bit for bit.
    cells = instance > 0
    cell_ids, cell_x, cell_y = instance[cells], *np.nonzero(cells)
    counts = np.bincount(cell_ids, minlength=len(ids) + 1)[1:]
    centre_x = np.bincount(cell_ids, cell_x, minlength=len(ids) + 1)[1:] / counts
    centre_y = np.bincount(cell_ids, cell_y, minlength=len(ids) + 1)[1:] / counts
    offset[0][cells] = centre_x[cell_ids - 1] - cell_x
    offset[1][cells] = centre_y[cell_ids - 1] - cell_y
    low_x = np.clip(np.ceil(centre_x - CENTERNESS_RADIUS), 0, shape[0]).astype(np.int64)
    high_x = np.clip(np.floor(centre_x + CENTERNESS_RADIUS) + 1, 0, shape[0]).astype(np.int64)
    low_y = np.clip(np.ceil(centre_y - CENTERNESS_RADIUS), 0, shape[1]).astype(np.int64)
    high_y = np.clip(np.floor(centre_y + CENTERNESS_RADIUS) + 1, 0, shape[1]).astype(np.int64)
    for k in range(len(ids)):
        window = centerness[low_x[k] : high_x[k], low_y[k] : high_y[k]]
        distance2 = (np.arange(low_x[k], high_x[k])[:, None] - centre_x[k]) ** 2 + (
            np.arange(low_y[k], high_y[k])[None, :] - centre_y[k]
        ) ** 2
        np.maximum(window, np.exp(-distance2 / CENTERNESS_SIGMA**2).astype(np.float32), out=window)
    return {
        "segmentation": torch.from_numpy(segmentation),
        "instance": torch.from_numpy(instance),
        "centerness": torch.from_numpy(centerness[None]),
        "offset": torch.from_numpy(offset),
        "visibility": torch.from_numpy(visibility),
    }
