"""Checks of the model inputs, with errors that say what was expected."""

from __future__ import annotations

import torch

from polarbev import runtime
from polarbev.config import PolarBEVConfig
from polarbev.geometry import describe_projection_faults, projection_faults

CALIBRATION_DTYPES = (torch.float32, torch.float64)
"""``lidar2img`` dtypes the model takes: it projects in float32 (float64 for a float64 model), so
float64 is cast; half precision would already have lost pixels."""


def _is_tracing() -> bool:
    """True under torch.jit tracing, torch.compile / torch.export, or ONNX export."""
    return bool(torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export())


def check_inputs(
    images: torch.Tensor,
    lidar2img: torch.Tensor,
    config: PolarBEVConfig,
    dtype: torch.dtype | None = None,
    device: torch.device | None = None,
) -> None:
    """Validate ``images`` (B, N, 3, H, W) and ``lidar2img`` (B, N, 4, 4) against ``config``.

    ``dtype`` and ``device`` are those of the model's parameters (None: not checked). Raises
    ``ValueError`` naming the tensor, what was expected and what was received:

    - always (they read only shapes, dtypes and devices, so cost no device sync): the shapes,
      B >= 1 and N >= 1, N = ``config.model.num_cameras`` with learned camera weights, ``images``
      uint8 RGB pixels 0..255 or ImageNet-normalised of ``dtype`` (the parameters' dtype, also under
      ``torch.autocast``; any floating dtype where None), ``lidar2img`` float32 or
      float64 (:data:`CALIBRATION_DTYPES`), both on ``device``;
    - with ``POLARBEV_DEBUG=1`` (:func:`polarbev.runtime.debug_checks`) also calibration that cannot
      project (:func:`polarbev.geometry.projection_faults`: non-finite, a zero depth row, a singular
      3x3 block), naming the (batch, camera) pairs. That reads values (one device sync), so it is
      off by default, and skipped while tracing and on the meta device, where values are symbolic.
    """
    height, width = config.image.height, config.image.width
    if not isinstance(images, torch.Tensor) or images.dim() != 5 or images.shape[2] != 3:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ValueError(f"images must be (B, N, 3, {height}, {width}), got {shape}")
    if images.shape[0] < 1 or images.shape[1] < 1:
        what = "sample (B >= 1)" if images.shape[0] < 1 else "camera (N >= 1)"
        raise ValueError(f"images must have at least one {what}, got {tuple(images.shape)}")
    if tuple(images.shape[-2:]) != (height, width):
        raise ValueError(
            f"images must be (B, N, 3, {height}, {width}) for this config, got {tuple(images.shape)}; "
            "resize/crop the inputs or build the model with a matching ImageConfig"
        )
    if not isinstance(lidar2img, torch.Tensor) or lidar2img.dim() != 4 or tuple(lidar2img.shape[-2:]) != (4, 4):
        shape = tuple(lidar2img.shape) if isinstance(lidar2img, torch.Tensor) else type(lidar2img).__name__
        raise ValueError(f"lidar2img must be (B, N, 4, 4), got {shape}")
    if tuple(lidar2img.shape[:2]) != tuple(images.shape[:2]):
        raise ValueError(
            f"camera/batch mismatch: images are (B, N) = {tuple(images.shape[:2])} but lidar2img is "
            f"{tuple(lidar2img.shape[:2])}"
        )
    cameras = images.shape[1]
    if config.model.learned_camera_weights and cameras != config.model.num_cameras:
        raise ValueError(
            f"this model was built for {config.model.num_cameras} cameras (learned per-camera weights) but got "
            f"N = {cameras}; build it with ModelConfig(num_cameras={cameras})"
        )
    _check_dtypes(images, lidar2img, dtype)
    if device is not None and (images.device != device or lidar2img.device != device):
        raise ValueError(
            f"images and lidar2img must be on the model's device {device}, got {images.device} and "
            f"{lidar2img.device}; move them with .to({str(device)!r})"
        )
    if runtime.debug_checks() and lidar2img.device.type != "meta" and not _is_tracing():
        _check_calibration(lidar2img)


def _check_dtypes(images: torch.Tensor, lidar2img: torch.Tensor, dtype: torch.dtype | None) -> None:
    """``images`` uint8 or of ``dtype`` (any floating dtype where None), ``lidar2img`` of
    :data:`CALIBRATION_DTYPES`."""
    if images.dtype != torch.uint8 and not images.is_floating_point():
        expected = "floating point" if dtype is None else str(dtype).removeprefix("torch.")
        raise ValueError(
            f"images must be uint8 RGB pixels (0..255, as polarbev.data.transforms.load_image gives them) or "
            f"ImageNet-normalised {expected}, got {images.dtype}; convert pixels with images.to(torch.uint8)"
        )
    if dtype is not None and images.is_floating_point() and images.dtype != dtype:
        name = str(dtype).removeprefix("torch.")
        raise ValueError(
            f"images must be {name} (the model's parameter dtype), got {images.dtype}; convert with "
            f"images.to(torch.{name}) or the model with model.to({images.dtype})"
        )
    if lidar2img.dtype not in CALIBRATION_DTYPES:
        raise ValueError(
            f"lidar2img must be float32 or float64 (it is projected in float32), got {lidar2img.dtype}; "
            "convert with lidar2img.float()"
        )


def _check_calibration(lidar2img: torch.Tensor) -> None:
    """Raise ``ValueError`` naming the (batch, camera) pairs of ``lidar2img`` (B, N, 4, 4) that cannot
    project, and why (:func:`polarbev.geometry.projection_faults`).

    Reads the tensor's values: one device sync (a few more when it raises).
    """
    faults = projection_faults(lidar2img)
    if bool(faults.any()):
        found = "; ".join(f"{fault} at (batch, camera) {pairs}" for fault, pairs in describe_projection_faults(faults))
        raise ValueError(
            f"lidar2img has {found}; expected finite camera projections (BEV point -> (u*d, v*d, d, 1)), "
            "check the calibration"
        )
