"""BEV maps and their overlays: semantic, instance, centerness and offset renderings, the ego
vehicle, range rings and the polar grid.

Maps are indexed ``[x, y]`` in cells of a :class:`~polarbev.config.BEVGridConfig` (x forward,
y left). :func:`show_bev` displays them with x up and y to the left; the axes' data coordinates
are metres, horizontal = y (increasing to the left), vertical = x, so every overlay here draws a
BEV point (x, y) at ``(y, x)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import hsv_to_rgb
from matplotlib.patches import Circle, Polygon, Rectangle

from polarbev.config import BEVGridConfig
from polarbev.viz._arrays import to_numpy

IGNORE = 255
"""Ignore value of target segmentation and offsets."""

BACKGROUND = (0.97, 0.97, 0.97)
VEHICLE = (0.16, 0.42, 0.80)
IGNORED = (0.75, 0.75, 0.75)
EGO = (0.85, 0.15, 0.15)


def show_bev(axis: Axes, image: Any, bev: BEVGridConfig, title: str | None = None, **imshow_kwargs: Any) -> None:
    """Display a BEV map with x up and y to the left, in metres.

    Args:
        image: (X, Y) scalar map (``imshow_kwargs`` such as ``cmap``, ``vmin``, ``vmax`` apply) or
            (X, Y, 3) RGB in [0, 1], indexed ``[x, y]``.
        bev: the grid of the map; its ranges become the axes limits.
    """
    array = to_numpy(image)
    if tuple(array.shape[:2]) != bev.shape:
        raise ValueError(f"BEV map must be (X, Y[, 3]) = {bev.shape}, got {array.shape}")
    (x_min, x_max), (y_min, y_max) = bev.x_range, bev.y_range
    # Row 0 of the shown image is the largest x, column 0 the largest y.
    axis.imshow(
        array[::-1, ::-1],
        extent=(y_max, y_min, x_min, x_max),
        origin="upper",
        interpolation=imshow_kwargs.pop("interpolation", "nearest"),
        **imshow_kwargs,
    )
    axis.set_xlim(y_max, y_min)
    axis.set_ylim(x_min, x_max)
    axis.set_aspect("equal")
    axis.set_xticks([])
    axis.set_yticks([])
    if title:
        axis.set_title(title, fontsize=9)


def semantic_rgb(
    segmentation: Any,
    colour: Sequence[float] = VEHICLE,
    background: Sequence[float] = BACKGROUND,
    ignored: Sequence[float] = IGNORED,
) -> np.ndarray:
    """(X, Y) class map {0, 1, 255 = ignore} -> (X, Y, 3) RGB: vehicles in ``colour``."""
    labels = to_numpy(segmentation)
    rgb = np.empty((*labels.shape, 3), np.float32)
    rgb[:] = background
    rgb[labels == 1] = colour
    rgb[labels == IGNORE] = ignored
    return rgb


def instance_colours(ids: np.ndarray) -> np.ndarray:
    """(K,) positive instance ids -> (K, 3) RGB: hues a golden-ratio step apart, so neighbouring ids
    differ strongly and an id keeps its colour across figures."""
    hue = (ids.astype(np.float64) * 0.618033988749895) % 1.0
    saturation = 0.65 + 0.3 * ((ids * 7) % 3) / 2
    value = 0.95 - 0.25 * ((ids * 5) % 2)
    return hsv_to_rgb(np.stack([hue, saturation, value], axis=-1)).astype(np.float32)


def instance_rgb(instance: Any, background: Sequence[float] = BACKGROUND) -> np.ndarray:
    """(X, Y) instance ids (0 = background) -> (X, Y, 3) RGB with one distinct colour per id."""
    ids = to_numpy(instance).astype(np.int64)
    rgb = np.empty((*ids.shape, 3), np.float32)
    rgb[:] = background
    foreground = ids > 0
    rgb[foreground] = instance_colours(ids[foreground])
    return rgb


def offset_rgb(
    offset: Any,
    mask: Any | None = None,
    max_norm: float | None = None,
    background: Sequence[float] = BACKGROUND,
) -> np.ndarray:
    """Colour-wheel rendering of a (2, X, Y) offset field (cells; channel 0 along x, 1 along y).

    Hue is the direction as displayed (angle of (y, x) on the screen, so a vector pointing forward
    is always the same colour), brightness the length relative to ``max_norm`` (default: the
    largest shown length). Pixels outside ``mask`` (X, Y) bool, or with an ignore value 255, get
    ``background``.
    """
    field = to_numpy(offset).astype(np.float32)
    if field.ndim != 3 or field.shape[0] != 2:
        raise ValueError(f"offset must be (2, X, Y), got {field.shape}")
    keep = np.all(field != IGNORE, axis=0)
    if mask is not None:
        keep &= to_numpy(mask).astype(bool)
    # On screen, +x is up and +y is left: screen (right, up) = (-dy, dx).
    norm = np.hypot(field[0], field[1])
    scale = max_norm if max_norm is not None else float(norm[keep].max()) if keep.any() else 1.0
    hue = (np.arctan2(field[0], -field[1]) / (2 * math.pi)) % 1.0
    value = np.clip(norm / max(scale, 1e-6), 0.0, 1.0) * 0.8 + 0.2
    rgb = hsv_to_rgb(np.stack([hue, np.full_like(hue, 0.9), value], axis=-1)).astype(np.float32)
    rgb[~keep] = background
    return rgb


def draw_offset_vectors(
    axis: Axes,
    offset: Any,
    mask: Any,
    bev: BEVGridConfig,
    step: int = 3,
    colour: Sequence[float] = (0.1, 0.1, 0.1),
) -> None:
    """Arrows from every ``step``-th masked cell centre to the centre it votes for (pixel + offset).

    Args:
        offset: (2, X, Y) offsets in cells (channel 0 along x, 1 along y).
        mask: (X, Y) bool, where to draw (e.g. the predicted foreground).
    """
    field = to_numpy(offset).astype(np.float32)
    keep = to_numpy(mask).astype(bool) & np.all(field != IGNORE, axis=0)
    sub = np.zeros_like(keep)
    sub[::step, ::step] = True
    x_index, y_index = np.nonzero(keep & sub)
    if x_index.size == 0:
        return
    x = bev.x_range[0] + (x_index + 0.5) * bev.resolution
    y = bev.y_range[0] + (y_index + 0.5) * bev.resolution
    dx = field[0, x_index, y_index] * bev.resolution
    dy = field[1, x_index, y_index] * bev.resolution
    axis.quiver(
        y, x, dy, dx, angles="xy", scale_units="xy", scale=1.0, color=colour, width=0.004, headwidth=3, zorder=3
    )


def draw_ego(axis: Axes, length: float = 4.5, width: float = 1.9, colour: Sequence[float] = EGO) -> None:
    """The ego vehicle at the origin, ``length`` x ``width`` metres, with a wedge at its front."""
    axis.add_patch(
        Rectangle((-width / 2, -length / 2), width, length, facecolor=colour, edgecolor="black", lw=0.5, zorder=4)
    )
    nose = [(0.0, length / 2), (width / 2, length / 4), (-width / 2, length / 4)]
    axis.add_patch(Polygon(nose, closed=True, facecolor="white", edgecolor="none", zorder=5))


def draw_range_rings(
    axis: Axes, radii: Sequence[float] = (10.0, 20.0, 30.0, 40.0, 50.0), labels: bool = True, colour: str = "0.45"
) -> None:
    """Dashed circles around the ego vehicle at ``radii`` metres, labelled on the front-left diagonal."""
    for radius in radii:
        axis.add_patch(Circle((0.0, 0.0), radius, fill=False, ls="--", lw=0.6, edgecolor=colour, zorder=2))
        if labels:
            corner = radius / math.sqrt(2)
            axis.text(corner, corner, f"{radius:g} m", fontsize=6, color=colour, ha="center", va="bottom", zorder=2)


def draw_polar_grid(
    axis: Axes,
    num_angular: int,
    num_radial: int,
    max_radius: float,
    angular_step: int = 1,
    radial_step: int = 1,
    colour: str = "0.3",
    linewidth: float = 0.3,
) -> None:
    """The edges of the polar bins: circles at radii ``k * max_radius / num_radial`` and rays at angles
    ``-pi + k * 2 pi / num_angular`` (every ``radial_step``-th / ``angular_step``-th edge)."""
    for ring in range(radial_step, num_radial + 1, radial_step):
        radius = ring * max_radius / num_radial
        axis.add_patch(Circle((0.0, 0.0), radius, fill=False, lw=linewidth, edgecolor=colour, zorder=2))
    angles = -math.pi + np.arange(0, num_angular, angular_step) * (2 * math.pi / num_angular)
    rays_y = np.stack([np.zeros_like(angles), max_radius * np.sin(angles)])
    rays_x = np.stack([np.zeros_like(angles), max_radius * np.cos(angles)])
    axis.plot(rays_y, rays_x, color=colour, lw=linewidth, zorder=2)
