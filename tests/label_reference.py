"""The implementation before vectorisation, kept as the oracle of tests/test_labels_fast.py.

``footprint_cells`` and ``rasterise`` are copied verbatim from ``polarbev.data.labels`` as they were
before the speed-up; the constants and box type come from the package.
"""

from __future__ import annotations

import numpy as np
import torch

from polarbev.config import BEVGridConfig, VisibilityMode
from polarbev.data.labels import CENTERNESS_SIGMA, IGNORE, VISIBILITY_MODES, BEVBoxes
from polarbev.data.nuscenes_names import is_vehicle


def footprint_cells(footprint: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray]:
    """Indices (x_index, y_index) of the cells whose centre lies inside or on the convex ``footprint``
    (4, 2) metres."""
    polygon = np.asarray(footprint, np.float64)
    area = np.sum(polygon[:, 0] * np.roll(polygon[:, 1], -1) - np.roll(polygon[:, 0], -1) * polygon[:, 1])
    if area < 0:
        polygon = polygon[::-1]
    num_x, num_y = grid.shape
    res = grid.resolution
    low = np.floor((polygon.min(axis=0) - (grid.x_range[0], grid.y_range[0])) / res - 0.5).astype(int)
    high = np.ceil((polygon.max(axis=0) - (grid.x_range[0], grid.y_range[0])) / res - 0.5).astype(int)
    xs = np.arange(max(low[0], 0), min(high[0], num_x - 1) + 1)
    ys = np.arange(max(low[1], 0), min(high[1], num_y - 1) + 1)
    if xs.size == 0 or ys.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ix, iy = np.meshgrid(xs, ys, indexing="ij")
    px = grid.x_range[0] + (ix + 0.5) * res
    py = grid.y_range[0] + (iy + 0.5) * res
    inside = np.ones(ix.shape, bool)
    scale = max(1.0, float(np.abs(polygon).max()))
    for start, end in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        cross = (end[0] - start[0]) * (py - start[1]) - (end[1] - start[1]) * (px - start[0])
        inside &= cross >= -1e-9 * scale
    return ix[inside].astype(np.int64), iy[inside].astype(np.int64)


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
    instance = np.zeros(shape, np.int64)
    visibility = np.full(shape, IGNORE, np.int64)
    ignored = np.zeros(shape, bool)
    for index, category in enumerate(boxes.categories):
        if not is_vehicle(category):
            continue
        token = int(boxes.visibility[index])
        ix, iy = footprint_cells(boxes.footprints[index], grid)
        if token == 1 and mode != "keep":
            if mode == "ignore":
                ignored[ix, iy] = instance[ix, iy] == 0
                visibility[ix, iy] = np.where(instance[ix, iy] > 0, visibility[ix, iy], 1)
            continue
        instance[ix, iy] = index + 1
        visibility[ix, iy] = token
        ignored[ix, iy] = False
    ids = np.unique(instance[instance > 0])
    renumber = np.zeros(len(boxes.categories) + 1, np.int64)
    renumber[ids] = np.arange(1, len(ids) + 1)
    instance = renumber[instance]
    segmentation = (instance > 0).astype(np.int64)
    segmentation[ignored] = IGNORE
    centerness = np.zeros(shape, np.float32)
    offset = np.full((2, *shape), IGNORE, np.float32)
    grid_x, grid_y = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    for instance_id in range(1, len(ids) + 1):
        cells = instance == instance_id
        centre_x, centre_y = grid_x[cells].mean(), grid_y[cells].mean()
        distance2 = (grid_x - centre_x) ** 2 + (grid_y - centre_y) ** 2
        np.maximum(centerness, np.exp(-distance2 / CENTERNESS_SIGMA**2).astype(np.float32), out=centerness)
        offset[0][cells] = centre_x - grid_x[cells]
        offset[1][cells] = centre_y - grid_y[cells]
    return {
        "segmentation": torch.from_numpy(segmentation),
        "instance": torch.from_numpy(instance),
        "centerness": torch.from_numpy(centerness[None]),
        "offset": torch.from_numpy(offset),
        "visibility": torch.from_numpy(visibility),
    }
