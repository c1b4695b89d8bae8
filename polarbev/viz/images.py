"""Camera images: ImageNet denormalisation and the six-view grid in the nuScenes layout."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from polarbev.config import CAMERA_NAMES, ImageConfig
from polarbev.viz._arrays import to_numpy

IMAGENET_MEAN: tuple[float, float, float] = ImageConfig.mean
IMAGENET_STD: tuple[float, float, float] = ImageConfig.std

CAMERA_LAYOUT: tuple[tuple[str, ...], tuple[str, ...]] = (CAMERA_NAMES[:3], CAMERA_NAMES[3:])
"""Rows of the camera grid: front-left, front, front-right on top; back-left, back, back-right below."""


def denormalize(
    images: Any,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
) -> np.ndarray:
    """Undo the ImageNet normalisation of network inputs.

    Args:
        images: (..., 3, H, W) network inputs (numpy or torch): uint8 RGB pixels 0..255 (the
            dataset's images, only scaled to [0, 1]) or normalised floats, ``(pixel / 255 - mean) / std``.

    Returns:
        (..., H, W, 3) float32 RGB in [0, 1], channels last for ``imshow``.
    """
    array = to_numpy(images)
    if array.ndim < 3 or array.shape[-3] != 3:
        raise ValueError(f"images must be (..., 3, H, W), got {array.shape}")
    if array.dtype == np.uint8:
        return np.moveaxis(array.astype(np.float32) / 255.0, -3, -1)
    array = array.astype(np.float32)
    shape = (3, 1, 1)
    rgb = array * np.asarray(std, np.float32).reshape(shape) + np.asarray(mean, np.float32).reshape(shape)
    return np.clip(np.moveaxis(rgb, -3, -1), 0.0, 1.0)


def _grid_order(num_cameras: int, mirror_back: bool) -> list[int]:
    """Camera index shown in each grid slot (row-major, three per row)."""
    order = list(range(num_cameras))
    if mirror_back and num_cameras == 6:
        order[3:] = order[3:][::-1]
    return order


def plot_camera_grid(
    axes: Sequence[Axes],
    images: Any,
    names: Sequence[str] = CAMERA_NAMES,
    normalized: bool = True,
    mirror_back: bool = False,
) -> None:
    """Draw N camera images into ``axes`` (row-major, three per row: the nuScenes layout for six).

    Args:
        axes: at least N axes, e.g. ``figure.subplots(2, 3).ravel()``.
        images: (N, 3, H, W) network inputs, uint8 pixels or ImageNet-normalised (``normalized=True``,
            see :func:`denormalize`), or (N, H, W, 3) RGB in [0, 1] or uint8.
        names: camera names, one per image, shown as titles (``CAM_`` prefix dropped).
        mirror_back: for six cameras, show the back row right-to-left and flipped horizontally, so
            that it reads like a rear-view mirror (as in the paper figures).
    """
    rgb = denormalize(images) if normalized else to_numpy(images)
    if len(axes) < len(rgb):
        raise ValueError(f"{len(rgb)} images need at least as many axes, got {len(axes)}")
    for slot, (axis, camera) in enumerate(zip(axes, _grid_order(len(rgb), mirror_back), strict=False)):
        view = rgb[camera][:, ::-1] if mirror_back and slot >= 3 and len(rgb) == 6 else rgb[camera]
        axis.imshow(view, interpolation="bilinear")
        title = names[camera] if camera < len(names) else f"camera {camera}"
        axis.set_title(title.removeprefix("CAM_").replace("_", " ").lower(), fontsize=8)
        axis.set_axis_off()
    for axis in axes[len(rgb) :]:
        axis.set_axis_off()


def camera_grid_figure(
    images: Any,
    names: Sequence[str] = CAMERA_NAMES,
    normalized: bool = True,
    mirror_back: bool = False,
    width_inches: float = 12.0,
    dpi: int = 100,
) -> Figure:
    """A figure holding only the camera grid (see :func:`plot_camera_grid`); rows of three."""
    rgb = denormalize(images) if normalized else to_numpy(images)
    rows = math.ceil(len(rgb) / 3)
    aspect = rgb.shape[1] / rgb.shape[2]
    figure = Figure(figsize=(width_inches, width_inches / 3 * aspect * rows * 1.15), dpi=dpi, layout="constrained")
    axes = figure.subplots(rows, 3, squeeze=False).ravel()
    plot_camera_grid(list(axes), rgb, names, normalized=False, mirror_back=mirror_back)
    return figure
