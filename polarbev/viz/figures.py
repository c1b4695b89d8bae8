"""The qualitative figure of the paper (cameras, predictions and ground truth per sample) and
saving figures to PNG."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from polarbev.atomic import atomic_write
from polarbev.config import CAMERA_NAMES, BEVGridConfig
from polarbev.viz._arrays import to_numpy
from polarbev.viz.bev import (
    draw_ego,
    draw_offset_vectors,
    draw_polar_grid,
    draw_range_rings,
    instance_rgb,
    offset_rgb,
    semantic_rgb,
    show_bev,
)
from polarbev.viz.images import plot_camera_grid


@dataclass
class QualitativeSample:
    """One row of the qualitative figure. Maps are indexed ``[x, y]`` on the figure's BEV grid.

    Attributes:
        images: (N, 3, H, W) network inputs, uint8 pixels or ImageNet-normalised (six cameras in
            nuScenes order).
        target_segmentation: (X, Y) int {0, 1, 255 = ignore}.
        target_instance: (X, Y) int instance ids, 0 = background.
        segmentation: (X, Y) int predicted classes (argmax of the logits).
        instance: (X, Y) int predicted instance ids, 0 = background.
        centerness: (X, Y) float predicted centerness in [0, 1].
        offset: (2, X, Y) float predicted offsets to the instance centre, in cells.
        caption: text above the row (e.g. the sample token and its IoU).
    """

    images: Any
    target_segmentation: Any
    target_instance: Any
    segmentation: Any
    instance: Any
    centerness: Any
    offset: Any
    caption: str = ""


def _decorate(axis: Any, bev: BEVGridConfig, ring_step: float) -> None:
    """Ego vehicle and range rings every ``ring_step`` metres up to the grid's half-diagonal."""
    radii = np.arange(ring_step, bev.half_diagonal, ring_step)
    draw_range_rings(axis, tuple(float(r) for r in radii), labels=True)
    draw_ego(axis)


def qualitative_figure(
    samples: Sequence[QualitativeSample],
    bev: BEVGridConfig,
    camera_names: Sequence[str] = CAMERA_NAMES,
    polar_grid: tuple[int, int, float] | None = None,
    ring_step: float = 10.0,
    row_inches: float = 2.0,
    dpi: int = 100,
    mirror_back: bool = False,
) -> Figure:
    """The paper's qualitative layout, one block per sample.

    Each block has two rows: on the left the six camera views (front-left, front, front-right over
    back-left, back, back-right); on the right, top row: ground-truth semantics, predicted
    semantics, predicted centerness; bottom row: ground-truth instances, predicted instances,
    predicted offsets (colour wheel with arrows on the predicted foreground). Every BEV panel shows
    the ego vehicle (red, pointing up) and dashed range rings every ``ring_step`` metres.

    Args:
        polar_grid: (D_ang, D_rad, R_max metres) to overlay a thinned polar grid on the predicted
            semantics, or None.
        row_inches: height of one row of panels; a BEV panel is ``row_inches`` square and a camera
            panel keeps the image aspect ratio.

    Returns:
        A figure of exactly ``(width, 2 * row_inches * len(samples) + caption space)`` inches at ``dpi``.
    """
    if not samples:
        raise ValueError("qualitative_figure needs at least one sample")
    height, width = to_numpy(samples[0].images).shape[-2:]
    bev_aspect = bev.shape[1] / bev.shape[0]  # displayed width / height of a BEV panel
    camera_width = row_inches * width / height
    bev_width = row_inches * bev_aspect
    figure = Figure(
        figsize=(3 * camera_width + 3 * bev_width + 0.4, len(samples) * (2 * row_inches + 0.55)),
        dpi=dpi,
        layout="constrained",
    )
    blocks = figure.subfigures(len(samples), 1, squeeze=False).ravel()
    for block, sample in zip(blocks, samples, strict=True):
        axes = block.subplots(2, 6, width_ratios=[camera_width] * 3 + [bev_width] * 3)
        plot_camera_grid(list(axes[:, :3].ravel()), sample.images, camera_names, mirror_back=mirror_back)
        foreground = to_numpy(sample.segmentation) == 1
        panels = [
            (axes[0, 3], semantic_rgb(sample.target_segmentation), "ground truth", {}),
            (axes[0, 4], semantic_rgb(sample.segmentation), "prediction", {}),
            (axes[0, 5], to_numpy(sample.centerness), "centerness", {"cmap": "magma", "vmin": 0.0, "vmax": 1.0}),
            (axes[1, 3], instance_rgb(sample.target_instance), "ground-truth instances", {}),
            (axes[1, 4], instance_rgb(sample.instance), "predicted instances", {}),
            (axes[1, 5], offset_rgb(sample.offset, foreground), "offsets", {}),
        ]
        for axis, image, title, style in panels:
            show_bev(axis, image, bev, title, **style)
            _decorate(axis, bev, ring_step)
        draw_offset_vectors(axes[1, 5], sample.offset, foreground, bev)
        if polar_grid is not None:
            num_angular, num_radial, max_radius = polar_grid
            draw_polar_grid(
                axes[0, 4], num_angular, num_radial, max_radius, max(1, num_angular // 32), max(1, num_radial // 8)
            )
        if sample.caption:
            block.suptitle(sample.caption, fontsize=10)
    return figure


def save_figure(figure: Figure, path: str | Path, dpi: int | None = None) -> Path:
    """Write ``figure`` as a PNG of exactly its size at ``dpi`` (default: the figure's), atomically."""
    return atomic_write(path, lambda file: figure.savefig(file, format="png", dpi=dpi or figure.dpi))
