"""``torch.library`` registration of the fused ops: ``torch.ops.polarbev.*``.

Each op has one implementation for every device: the Triton kernel where it can run (a CUDA
tensor, or a CPU tensor under ``TRITON_INTERPRET=1``, in float32/float16/bfloat16), the pure-torch
reference otherwise (the CPU implementation). Each has a fake (meta) implementation and an
autograd formula whose backward is itself an op, so eager mode, ``torch.compile`` and
``torch.library.opcheck`` all see real operators.

Ops:
    polarbev::polar_sample(features, lidar2img, cells, heights, camera_weights?, image_size) -> (B, P, C)
    polarbev::polar_sample_backward(grad, features, lidar2img, cells, heights, camera_weights?, image_size,
        deterministic) -> (grad_features, grad_heights, grad_camera_weights or an empty tensor)
    polarbev::polar_to_cartesian(polar, sample_indices) -> (B, C, X, Y)
    polarbev::polar_to_cartesian_backward(grad, sample_indices, polar_shape, dtype, deterministic) -> (B, C, A, R)
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence

import torch

from polarbev import reference
from polarbev.ops.determinism import deterministic

KERNEL_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
"""Input dtypes the Triton kernels take (float32 accumulation); others use the reference."""


TRITON_AVAILABLE = importlib.util.find_spec("triton") is not None
"""Whether triton can be imported (found without importing it: kernels are defined lazily, so that
``TRITON_INTERPRET`` may still be set after this module is imported)."""


def kernels_run_on(tensor: torch.Tensor) -> bool:
    """Whether the Triton kernels can take ``tensor``: CUDA (or CPU in the interpreter), a kernel dtype."""
    on_device = tensor.is_cuda or (tensor.device.type == "cpu" and os.environ.get("TRITON_INTERPRET", "0") == "1")
    return on_device and tensor.dtype in KERNEL_DTYPES and TRITON_AVAILABLE


def _no_weights(like: torch.Tensor) -> torch.Tensor:
    """The empty tensor standing for "no camera-weight gradient"."""
    return like.new_empty((0,))


@torch.library.custom_op("polarbev::polar_sample", mutates_args=())
def polar_sample_op(
    features: torch.Tensor,
    lidar2img: torch.Tensor,
    cells: torch.Tensor,
    heights: torch.Tensor,
    camera_weights: torch.Tensor | None,
    image_size: Sequence[int],
) -> torch.Tensor:
    """See :func:`polarbev.reference.polar_sample`."""
    size = (int(image_size[0]), int(image_size[1]))
    if kernels_run_on(features):
        from polarbev.kernels.polar_sample import polar_sample_forward

        return polar_sample_forward(features, lidar2img, cells, heights, camera_weights, size)
    return reference.polar_sample(features, lidar2img, cells, heights, camera_weights, image_size=size)


@polar_sample_op.register_fake
def _(features, lidar2img, cells, heights, camera_weights, image_size):
    return features.new_empty((features.shape[0], cells.shape[0], features.shape[4]))


def _reference_sample_grads(grad_out, features, lidar2img, cells, heights, camera_weights, image_size):
    """(grad_features, grad_heights, grad_camera_weights or None) of the reference, by ``torch.func.vjp``."""
    size = (int(image_size[0]), int(image_size[1]))

    def forward(f: torch.Tensor, z: torch.Tensor, *w: torch.Tensor) -> torch.Tensor:
        return reference.polar_sample(f, lidar2img, cells, z, *w, image_size=size)

    differentiable = (features, heights) if camera_weights is None else (features, heights, camera_weights)
    grads = torch.func.vjp(forward, *differentiable)[1](grad_out)
    return grads if camera_weights is not None else (*grads, None)


@torch.library.custom_op("polarbev::polar_sample_backward", mutates_args=())
def polar_sample_backward_op(
    grad_out: torch.Tensor,
    features: torch.Tensor,
    lidar2img: torch.Tensor,
    cells: torch.Tensor,
    heights: torch.Tensor,
    camera_weights: torch.Tensor | None,
    image_size: Sequence[int],
    deterministic: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of ``polar_sample`` to (features, heights, camera_weights or an empty tensor)."""
    if kernels_run_on(features):
        from polarbev.kernels.polar_sample import polar_sample_backward

        size = (int(image_size[0]), int(image_size[1]))
        grads = polar_sample_backward(
            grad_out, features, lidar2img, cells, heights, camera_weights, size, deterministic=deterministic
        )
    else:
        grads = _reference_sample_grads(grad_out, features, lidar2img, cells, heights, camera_weights, image_size)
    grad_f, grad_z, grad_w = grads
    return grad_f, grad_z, _no_weights(features) if grad_w is None else grad_w


@polar_sample_backward_op.register_fake
def _(grad_out, features, lidar2img, cells, heights, camera_weights, image_size, deterministic):
    grad_w = _no_weights(features) if camera_weights is None else torch.empty_like(camera_weights)
    return torch.empty_like(features), torch.empty_like(heights), grad_w


def _polar_sample_setup(ctx, inputs, output) -> None:
    features, lidar2img, cells, heights, camera_weights, image_size = inputs
    ctx.save_for_backward(features, lidar2img, cells, heights, camera_weights)
    ctx.image_size = list(image_size)


def _polar_sample_grad(ctx, grad_out):
    features, lidar2img, cells, heights, camera_weights = ctx.saved_tensors
    inputs = (grad_out, features, lidar2img, cells, heights, camera_weights, ctx.image_size)
    if kernels_run_on(features):
        grad_f, grad_z, grad_w = torch.ops.polarbev.polar_sample_backward(*inputs, deterministic())
    else:
        grad_f, grad_z, grad_w = _reference_sample_grads(*inputs)
    return grad_f, None, None, grad_z, None if camera_weights is None else grad_w, None


polar_sample_op.register_autograd(_polar_sample_grad, setup_context=_polar_sample_setup)


@torch.library.custom_op("polarbev::polar_to_cartesian", mutates_args=())
def polar_to_cartesian_op(polar: torch.Tensor, sample_indices: torch.Tensor) -> torch.Tensor:
    """See :func:`polarbev.reference.polar_to_cartesian`."""
    if kernels_run_on(polar):
        from polarbev.kernels.polar_to_cartesian import polar_to_cartesian_forward

        return polar_to_cartesian_forward(polar, sample_indices)
    return reference.polar_to_cartesian(polar, sample_indices)


@polar_to_cartesian_op.register_fake
def _(polar, sample_indices):
    return polar.new_empty((polar.shape[0], polar.shape[1], sample_indices.shape[0], sample_indices.shape[1]))


def _reference_resample_grad(grad_out, sample_indices, polar_shape, dtype):
    """Polar gradient of the reference, by ``torch.func.vjp``."""
    zeros = grad_out.new_zeros(tuple(int(size) for size in polar_shape), dtype=dtype)
    _, vjp = torch.func.vjp(lambda polar: reference.polar_to_cartesian(polar, sample_indices), zeros)
    return vjp(grad_out.to(dtype))[0]


@torch.library.custom_op("polarbev::polar_to_cartesian_backward", mutates_args=())
def polar_to_cartesian_backward_op(
    grad_out: torch.Tensor,
    sample_indices: torch.Tensor,
    polar_shape: Sequence[int],
    dtype: torch.dtype,
    deterministic: bool,
) -> torch.Tensor:
    """Gradient of ``polar_to_cartesian`` to the (B, C, A, R) polar map, in ``dtype``."""
    if kernels_run_on(grad_out) and dtype in KERNEL_DTYPES:
        from polarbev.kernels.polar_to_cartesian import polar_to_cartesian_backward

        shape = tuple(int(size) for size in polar_shape)
        return polar_to_cartesian_backward(grad_out, sample_indices, shape, deterministic=deterministic).to(dtype)
    return _reference_resample_grad(grad_out, sample_indices, polar_shape, dtype)


@polar_to_cartesian_backward_op.register_fake
def _(grad_out, sample_indices, polar_shape, dtype, deterministic):
    return grad_out.new_empty(tuple(polar_shape), dtype=dtype)


def _polar_to_cartesian_setup(ctx, inputs, output) -> None:
    polar, sample_indices = inputs
    ctx.save_for_backward(sample_indices)
    ctx.polar_shape = list(polar.shape)
    ctx.dtype = polar.dtype


def _polar_to_cartesian_grad(ctx, grad_out):
    (sample_indices,) = ctx.saved_tensors
    if kernels_run_on(grad_out) and ctx.dtype in KERNEL_DTYPES:
        grad = torch.ops.polarbev.polar_to_cartesian_backward(
            grad_out, sample_indices, ctx.polar_shape, ctx.dtype, deterministic()
        )
    else:
        grad = _reference_resample_grad(grad_out, sample_indices, ctx.polar_shape, ctx.dtype)
    return grad, None


polar_to_cartesian_op.register_autograd(_polar_to_cartesian_grad, setup_context=_polar_to_cartesian_setup)
