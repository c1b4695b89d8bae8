"""The one check of the model's inputs, shared by every runner: the model, the inference engine,
the ONNX runner and the exported-program runner; its errors say what was expected and what was found.

No input that fails it reaches native code (an empty batch once killed onnxruntime with SIGFPE).
Shape, dtype and device faults are found from metadata alone; the calibration's values are read
only where that costs no device sync (see :func:`check_runner_inputs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from polarbev import runtime
from polarbev.config import PolarBEVConfig
from polarbev.errors import InputTypeError, InputValueError
from polarbev.geometry import PROJECTION_FAULTS, describe_projection_faults, projection_faults

CALIBRATION_DTYPES = (torch.float32, torch.float64)
"""``lidar2img`` dtypes the runners take: the model projects in float32 (float64 for a float64 model),
so float64 is cast; half precision would already have lost pixels."""


NON_FINITE_ONLY = torch.tensor([index == 0 for index in range(len(PROJECTION_FAULTS))])
"""The faults of :func:`polarbev.geometry.projection_faults` checked without ``POLARBEV_DEBUG``: non-finite entries."""


@dataclass(frozen=True)
class InputSpec:
    """What one runner takes: images (B, N, 3, H, W) and lidar2img (B, N, 4, 4), B >= 1, N >= 1.

    Attributes:
        height, width: the image size H x W in pixels.
        cameras: the camera count N the runner is fixed to (None: any N >= 1).
        dtype: the floating dtype images must have (None: any floating dtype, which the runner converts).
        device: the device both tensors must be on; with ``copies`` only where the runner copies
            them to (any device that holds values goes, ``meta`` does not). None: any such device.
        copies: whether the runner copies its inputs to its device (True) or reads them where they are.
        pixels: whether uint8 RGB pixels 0..255 are taken (the runner normalises them).
        subject: the runner, as messages name it ("this model", "this exported model").
        dtype_source: where ``dtype`` comes from, for messages ("the model's parameter dtype").
        fix_dtype: what to do about images of another dtype, for messages (``{found}``: their dtype).
        fix_cameras: what to do about another camera count, for messages.
    """

    height: int
    width: int
    cameras: int | None = None
    dtype: torch.dtype | None = None
    device: torch.device | None = None
    copies: bool = False
    pixels: bool = True
    subject: str = "this model"
    dtype_source: str = "the model's parameter dtype"
    fix_dtype: str = ""
    fix_cameras: str = ""

    def images_shape(self) -> str:
        """The images' shape as text, the free sizes as letters: ``(B, 6, 3, 64, 128)``."""
        cameras = "N" if self.cameras is None else str(self.cameras)
        return f"(B, {cameras}, 3, {self.height}, {self.width})"


def model_spec(
    config: PolarBEVConfig, dtype: torch.dtype | None = None, device: torch.device | None = None
) -> InputSpec:
    """The inputs a :class:`polarbev.PolarBEV` of ``config`` takes: its image size, its camera count
    where it learned per-camera weights, images uint8 or of ``dtype`` (the parameters'; None: any
    floating dtype), both tensors on ``device`` (None: any device holding values)."""
    cameras = config.model.num_cameras if config.model.learned_camera_weights else None
    name = str(dtype).removeprefix("torch.") if dtype is not None else ""
    return InputSpec(
        height=config.image.height,
        width=config.image.width,
        cameras=cameras,
        dtype=dtype,
        device=device,
        copies=device is None,
        fix_dtype=f"convert with images.to(torch.{name}) or the model with model.to({{found}})",
        fix_cameras=f"build it with ModelConfig(num_cameras=<N>) (learned per-camera weights fix N = {cameras})",
    )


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
    """Validate ``images`` (B, N, 3, H, W) and ``lidar2img`` (B, N, 4, 4) for a model of ``config``
    whose parameters have ``dtype`` and sit on ``device`` (None: not fixed; see :func:`model_spec`).

    As :func:`check_runner_inputs` (which see for the errors).
    """
    check_runner_inputs(images, lidar2img, model_spec(config, dtype, device))


def check_runner_inputs(images: object, lidar2img: object, spec: InputSpec) -> None:
    """Validate ``images`` (B, N, 3, H, W) and ``lidar2img`` (B, N, 4, 4) against ``spec``.

    Raises :class:`polarbev.errors.InputTypeError` (a ``TypeError``) for an argument that is not a
    tensor, of a dtype the runner does not take, or on another device (or on ``meta``, which holds no
    values to copy), and :class:`polarbev.errors.InputValueError` (a ``ValueError``) for a wrong shape,
    B < 1, N < 1, N other than ``spec.cameras``, a batch or camera count that differs between the two,
    and calibration that cannot project; each message names the argument, what was expected and what
    was found, in one line.

    - Always (metadata only, no device sync): shapes, counts, dtypes (``images`` uint8 RGB pixels
      0..255 where ``spec.pixels``, or ImageNet-normalised of ``spec.dtype``, also under
      ``torch.autocast``; ``lidar2img`` float32 or float64, :data:`CALIBRATION_DTYPES`) and devices.
    - ``lidar2img``'s values where reading them costs no device sync, i.e. on the CPU: non-finite
      entries (NaN or inf, which would make the cameras see nothing, silently). With
      ``POLARBEV_DEBUG=1`` (:func:`polarbev.runtime.debug_checks`) on any device, and every fault of
      :func:`polarbev.geometry.projection_faults` (also a zero depth row or a singular 3x3 block).
      Skipped while tracing and on the meta device, where values are symbolic.
    """
    images = _expect_tensor("images", images, spec.images_shape())
    lidar2img = _expect_tensor("lidar2img", lidar2img, "(B, N, 4, 4)")
    _check_shapes(images, lidar2img, spec)
    _check_dtypes(images, lidar2img, spec)
    _check_devices(images, lidar2img, spec)
    if lidar2img.device.type != "meta" and not _is_tracing():
        if runtime.debug_checks():
            _check_calibration(lidar2img, projection_faults(lidar2img))
        elif lidar2img.device.type == "cpu":
            _check_calibration(lidar2img, projection_faults(lidar2img) & NON_FINITE_ONLY)


def _expect_tensor(name: str, value: object, shape: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise InputTypeError(f"{name} must be a torch.Tensor {shape}, got {type(value).__name__}")
    return value


def _check_shapes(images: torch.Tensor, lidar2img: torch.Tensor, spec: InputSpec) -> None:
    expected = spec.images_shape()
    if images.dim() != 5 or images.shape[2] != 3:
        raise InputValueError(f"images must be {expected} for {spec.subject}, got {tuple(images.shape)}")
    if images.shape[0] < 1 or images.shape[1] < 1:
        what = "sample (B >= 1)" if images.shape[0] < 1 else "camera (N >= 1)"
        raise InputValueError(f"images must have at least one {what}, got {tuple(images.shape)}")
    if tuple(images.shape[-2:]) != (spec.height, spec.width):
        raise InputValueError(
            f"images must be {expected} for {spec.subject}, got {tuple(images.shape)}; resize/crop the inputs "
            "or build the model with a matching ImageConfig"
        )
    cameras = images.shape[1]
    if spec.cameras is not None and cameras != spec.cameras:
        raise InputValueError(
            f"images must be {expected}: {spec.subject} was built for {spec.cameras} cameras, got N = {cameras} "
            f"in {tuple(images.shape)}" + (f"; {spec.fix_cameras}" if spec.fix_cameras else "")
        )
    if lidar2img.dim() != 4 or tuple(lidar2img.shape[-2:]) != (4, 4):
        raise InputValueError(f"lidar2img must be (B, N, 4, 4), got {tuple(lidar2img.shape)}")
    if tuple(lidar2img.shape[:2]) != tuple(images.shape[:2]):
        raise InputValueError(
            f"camera/batch mismatch: images are (B, N) = {tuple(images.shape[:2])} but lidar2img is "
            f"{tuple(lidar2img.shape[:2])}; expected lidar2img (B, N, 4, 4) = ({images.shape[0]}, {cameras}, 4, 4)"
        )


def _check_dtypes(images: torch.Tensor, lidar2img: torch.Tensor, spec: InputSpec) -> None:
    """``images`` uint8 (where ``spec.pixels``) or of ``spec.dtype`` (any floating dtype where None),
    ``lidar2img`` of :data:`CALIBRATION_DTYPES`."""
    name = str(spec.dtype).removeprefix("torch.") if spec.dtype is not None else "floating point"
    if images.dtype == torch.uint8 and spec.pixels:
        pass
    elif not images.is_floating_point():
        if spec.pixels:
            raise InputTypeError(
                "images must be uint8 RGB pixels (0..255, as polarbev.data.transforms.load_image gives them) or "
                f"ImageNet-normalised {name}, got {images.dtype}; convert pixels with images.to(torch.uint8)"
            )
        raise InputTypeError(f"images must be ImageNet-normalised {name} for {spec.subject}, got {images.dtype}")
    elif spec.dtype is not None and images.dtype != spec.dtype:
        fix = "; " + spec.fix_dtype.format(found=images.dtype) if spec.fix_dtype else ""
        raise InputTypeError(f"images must be {name} ({spec.dtype_source}), got {images.dtype}{fix}")
    if lidar2img.dtype not in CALIBRATION_DTYPES:
        raise InputTypeError(
            f"lidar2img must be float32 or float64 (it is projected in float32), got {lidar2img.dtype}; "
            "convert with lidar2img.float()"
        )


def _check_devices(images: torch.Tensor, lidar2img: torch.Tensor, spec: InputSpec) -> None:
    """Both on ``spec.device``; where the runner copies them, on any device that holds values."""
    found = f"got {images.device} and {lidar2img.device}"
    if spec.copies:
        if images.device.type == "meta" or lidar2img.device.type == "meta":
            where = f" {spec.device}" if spec.device is not None else ""
            raise InputTypeError(
                f"images and lidar2img must hold values ({spec.subject} copies them to its device{where}), "
                f"{found}: a meta tensor has none"
            )
    elif spec.device is not None and (images.device != spec.device or lidar2img.device != spec.device):
        device = spec.device
        raise InputTypeError(
            f"images and lidar2img must be on the model's device {device}, {found}; move them with .to({str(device)!r})"
        )


def _check_calibration(lidar2img: torch.Tensor, faults: torch.Tensor) -> None:
    """Raise :class:`InputValueError` naming the (batch, camera) pairs of ``lidar2img`` (B, N, 4, 4)
    that show one of ``faults`` ((B, N, 3) bool, :func:`polarbev.geometry.projection_faults` or a part
    of it), and which.

    Reads the tensor's values: one device sync (a few more when it raises).
    """
    if bool(faults.any()):
        found = "; ".join(f"{fault} at (batch, camera) {pairs}" for fault, pairs in describe_projection_faults(faults))
        raise InputValueError(
            f"lidar2img has {found}; expected finite camera projections (BEV point -> (u*d, v*d, d, 1)), "
            "check the calibration"
        )
