"""Checks of the model inputs, with errors that say what was expected."""

from __future__ import annotations

import torch

from polarbev import runtime
from polarbev.config import PolarBEVConfig


def _is_tracing() -> bool:
    """True under torch.jit tracing, torch.compile / torch.export, or ONNX export."""
    return bool(torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export())


def check_inputs(images: torch.Tensor, lidar2img: torch.Tensor, config: PolarBEVConfig) -> None:
    """Validate ``images`` (B, N, 3, H, W) and ``lidar2img`` (B, N, 4, 4) against ``config``.

    Raises ``ValueError`` naming the tensor, the expected and the actual shape. These checks read
    only shapes and dtypes, so they cost no device sync and always run. With ``POLARBEV_DEBUG=1``
    (:func:`polarbev.runtime.debug_checks`) non-finite calibration is rejected too, naming the
    (batch, camera) pairs; that reads values (a device sync), so it is off by default, and skipped
    while tracing and on the meta device, where values are symbolic.
    """
    height, width = config.image.height, config.image.width
    if not isinstance(images, torch.Tensor) or images.dim() != 5 or images.shape[2] != 3:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ValueError(f"images must be (B, N, 3, {height}, {width}), got {shape}")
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
    if not images.is_floating_point() or not lidar2img.is_floating_point():
        raise ValueError(f"images and lidar2img must be floating point, got {images.dtype} and {lidar2img.dtype}")
    if runtime.debug_checks() and lidar2img.device.type != "meta" and not _is_tracing():
        _check_finite_calibration(lidar2img)


def _check_finite_calibration(lidar2img: torch.Tensor) -> None:
    """Raise ``ValueError`` naming the (batch, camera) pairs of ``lidar2img`` (B, N, 4, 4) with a non-finite entry.

    Reads the tensor's values: one device sync (two when it raises).
    """
    if not bool(torch.isfinite(lidar2img).all()):
        bad = (~torch.isfinite(lidar2img)).flatten(2).any(-1).nonzero().tolist()
        raise ValueError(f"lidar2img has non-finite entries at (batch, camera) {bad}; check the calibration")
