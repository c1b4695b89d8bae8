"""Reusable plotting for PolarBEV: camera views, BEV maps with overlays, training curves and the
qualitative figure of the demo.

Everything draws on :class:`matplotlib.figure.Figure` objects (rendered by the Agg canvas), never
through ``pyplot``: no global backend is set and no window opens, so it runs headless and inside
training jobs. Inputs are numpy arrays or torch tensors (any device; moved to the CPU here).

BEV maps are indexed ``[x, y]`` (x forward, y left, as the model outputs); they are displayed with
x pointing up and y pointing left, as in driving figures, on axes whose data coordinates are
metres (horizontal: y, vertical: x).
"""

from polarbev.viz.bev import (
    draw_ego,
    draw_offset_vectors,
    draw_polar_grid,
    draw_range_rings,
    instance_colours,
    instance_rgb,
    offset_rgb,
    semantic_rgb,
    show_bev,
)
from polarbev.viz.curves import load_rows, plot_training_curves
from polarbev.viz.figures import QualitativeSample, qualitative_figure, save_figure
from polarbev.viz.images import (
    CAMERA_LAYOUT,
    IMAGENET_MEAN,
    IMAGENET_STD,
    camera_grid_figure,
    denormalize,
    plot_camera_grid,
)

__all__ = [
    "CAMERA_LAYOUT",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "QualitativeSample",
    "camera_grid_figure",
    "denormalize",
    "draw_ego",
    "draw_offset_vectors",
    "draw_polar_grid",
    "draw_range_rings",
    "instance_colours",
    "instance_rgb",
    "load_rows",
    "offset_rgb",
    "plot_camera_grid",
    "plot_training_curves",
    "qualitative_figure",
    "save_figure",
    "semantic_rgb",
    "show_bev",
]
