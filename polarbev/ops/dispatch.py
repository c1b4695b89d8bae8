"""Backend selection for the fused ops.

``POLARBEV_BACKEND`` picks the implementation:

- ``auto`` (default): the Triton kernels for CUDA tensors of a kernel dtype when triton is
  importable; the pure-torch reference otherwise.
- ``reference``: always the reference.
- ``triton``: always the kernels (``meta`` tensors: the ops' fake implementations); an error for
  tensors they cannot take (CPU tensors work only under ``TRITON_INTERPRET=1``).

The kernels are reached through the ``torch.ops.polarbev.*`` custom ops while ``torch.compile`` or
``torch.export`` traces and for ``meta`` tensors, and through the lighter autograd functions of
:mod:`polarbev.ops.eager` in eager mode. Signatures and shapes are those of :mod:`polarbev.reference`.
"""

from __future__ import annotations

import os

import torch

from polarbev import reference
from polarbev.ops import eager, library

BACKENDS = ("auto", "reference", "triton")


def backend() -> str:
    """The backend named by ``POLARBEV_BACKEND`` (default ``auto``)."""
    name = os.environ.get("POLARBEV_BACKEND", "auto")
    if name not in BACKENDS:
        raise ValueError(f"POLARBEV_BACKEND must be one of {BACKENDS}, got {name!r}")
    return name


def use_kernels(tensor: torch.Tensor) -> bool:
    """Whether an op on ``tensor`` runs the Triton kernel under the current backend."""
    name = backend()
    if name == "reference":
        return False
    if name == "auto":
        return tensor.is_cuda and library.kernels_run_on(tensor)
    if tensor.device.type == "meta":
        return True  # shape-only runs go through the ops' fake implementations
    if not library.kernels_run_on(tensor):
        raise RuntimeError(
            "POLARBEV_BACKEND=triton needs triton and a CUDA tensor (or a CPU tensor with TRITON_INTERPRET=1) "
            f"of dtype {library.KERNEL_DTYPES}; got a {tensor.dtype} tensor on {tensor.device}"
        )
    return True


def _skips_custom_op(tensor: torch.Tensor) -> bool:
    """Whether a kernel call on ``tensor`` may skip the custom op (eager mode, real data)."""
    return tensor.device.type != "meta" and not torch.compiler.is_compiling()


def polar_sample(
    features: torch.Tensor,
    lidar2img: torch.Tensor,
    cells: torch.Tensor,
    heights: torch.Tensor,
    camera_weights: torch.Tensor | None = None,
    *,
    image_size: tuple[int, int],
) -> torch.Tensor:
    """Multi-view projection + bilinear sampling + mask + camera sum: (B, P, C). See
    :func:`polarbev.reference.polar_sample`."""
    if use_kernels(features):
        if _skips_custom_op(features):
            return eager.PolarSample.apply(
                features, lidar2img, cells, heights, camera_weights, tuple(image_size), torch.is_grad_enabled()
            )
        return torch.ops.polarbev.polar_sample(features, lidar2img, cells, heights, camera_weights, list(image_size))
    return reference.polar_sample(features, lidar2img, cells, heights, camera_weights, image_size=image_size)


def polar_to_cartesian(polar: torch.Tensor, sample_indices: torch.Tensor) -> torch.Tensor:
    """Bilinear polar -> Cartesian resampling with angular wrap: (B, C, X, Y). See
    :func:`polarbev.reference.polar_to_cartesian`."""
    if use_kernels(polar):
        if _skips_custom_op(polar):
            return eager.PolarToCartesian.apply(polar, sample_indices)
        return torch.ops.polarbev.polar_to_cartesian(polar, sample_indices)
    return reference.polar_to_cartesian(polar, sample_indices)


ring_conv2d = reference.ring_conv2d
