"""``polar_sample``: multi-view projection, bilinear sampling, visibility mask and camera sum.

The op is registered once, as ``torch.ops.polarbev.polar_sample`` with one autograd formula (whose
backward is the op ``polarbev::polar_sample_backward``) and one fake implementation (the forward
registered by :func:`polarbev.ops.registration.forward_op`, so that compilers build its Triton
kernels into their output); eager mode, ``torch.compile``, ``torch.export`` and
``torch.library.opcheck`` all go through that registration. Its implementation runs the Triton
kernels where they can take the tensors (:func:`polarbev.runtime.kernels_run_on`) and the pure-torch
reference otherwise. Every path checks its arguments with
:func:`polarbev.reference.polar_sample.check_polar_sample_inputs`.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType

import torch
from torch import Tensor

from polarbev import runtime
from polarbev.ops.registration import forward_op
from polarbev.reference.polar_sample import MIN_DEPTH, Inputs, check_polar_sample_inputs
from polarbev.reference.polar_sample import polar_sample as reference_polar_sample


def _kernels() -> ModuleType:
    """``polarbev.kernels.polar_sample``, imported on the first kernel call (so that
    ``TRITON_INTERPRET`` may still be set after polarbev is imported)."""
    return importlib.import_module("polarbev.kernels.polar_sample")


def polar_sample(
    features: Tensor, lidar2img: Tensor, cells: Tensor, heights: Tensor, camera_weights: Tensor | None = None, *,
    image_size: tuple[int, int],
) -> Tensor:  # fmt: skip
    """Sample every camera's features at the projection of every cell and sum over cameras: (B, P, C).

    Arguments and result as :func:`polarbev.reference.polar_sample`; the backend in effect
    (:func:`polarbev.runtime.backend`) picks the registered op (Triton kernels) or the reference.

    Raises:
        ValueError: an argument of the wrong shape, dtype or device.
    """
    if runtime.use_kernels(features):
        return torch.ops.polarbev.polar_sample(features, lidar2img, cells, heights, camera_weights, list(image_size))
    return reference_polar_sample(features, lidar2img, cells, heights, camera_weights, image_size=image_size)


@forward_op("polarbev::polar_sample")
def _polar_sample_op(
    features: Tensor, lidar2img: Tensor, cells: Tensor, heights: Tensor, camera_weights: Tensor | None,
    image_size: Sequence[int],
) -> Tensor:  # fmt: skip
    inputs = (features, lidar2img, cells, heights, camera_weights)
    size = check_polar_sample_inputs(inputs, image_size)
    if runtime.kernels_run_on(features):
        return _kernels().polar_sample_forward(inputs, size, min_depth=MIN_DEPTH, poison=runtime.poison_outputs())
    return reference_polar_sample(*inputs, image_size=size)


@_polar_sample_op.register_fake
def _(features, lidar2img, cells, heights, camera_weights, image_size):
    check_polar_sample_inputs((features, lidar2img, cells, heights, camera_weights), image_size)
    return features.new_empty((features.shape[0], cells.shape[0], features.shape[4]))


@torch.library.custom_op("polarbev::polar_sample_backward", mutates_args=())
def _polar_sample_backward_op(
    grad_out: Tensor, inputs: list[Tensor | None], image_size: Sequence[int], deterministic: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients to (features, heights, camera_weights or an empty tensor when there are none);
    ``inputs`` are ``polar_sample``'s tensors in order, checked by its forward already."""
    inputs = tuple(inputs)
    size = (int(image_size[0]), int(image_size[1]))
    if runtime.kernels_run_on(inputs[0]):
        grad_f, grad_z, grad_w = _kernels().polar_sample_backward(
            grad_out, inputs, size, min_depth=MIN_DEPTH, deterministic=deterministic, poison=runtime.poison_outputs()
        )
    else:
        grad_f, grad_z, grad_w = _reference_gradients(grad_out, inputs, size)
    return grad_f, grad_z, inputs[0].new_empty((0,)) if grad_w is None else grad_w


def _reference_gradients(
    grad_out: Tensor, inputs: Inputs, image_size: tuple[int, int]
) -> tuple[Tensor, Tensor, Tensor | None]:
    """(grad_features, grad_heights, grad_camera_weights or None) of the reference, by ``torch.func.vjp``."""
    features, lidar2img, cells, heights, camera_weights = inputs

    def forward(f: Tensor, z: Tensor, *w: Tensor) -> Tensor:
        return reference_polar_sample(f, lidar2img, cells, z, *w, image_size=image_size)

    if camera_weights is None:
        return (*torch.func.vjp(forward, features, heights)[1](grad_out), None)
    return torch.func.vjp(forward, features, heights, camera_weights)[1](grad_out)


@_polar_sample_backward_op.register_fake
def _(grad_out, inputs, image_size, deterministic):
    features, _, _, heights, camera_weights = inputs
    grad_w = features.new_empty((0,)) if camera_weights is None else torch.empty_like(camera_weights)
    return torch.empty_like(features), torch.empty_like(heights), grad_w


def _setup_context(ctx, inputs, output) -> None:
    *tensors, image_size = inputs
    ctx.save_for_backward(*tensors)
    ctx.image_size = list(image_size)


def _backward(ctx, grad_out):
    inputs = list(ctx.saved_tensors)
    grad_f, grad_z, grad_w = torch.ops.polarbev.polar_sample_backward(
        grad_out, inputs, ctx.image_size, runtime.deterministic()
    )
    return grad_f, None, None, grad_z, None if inputs[4] is None else grad_w, None


_polar_sample_op.register_autograd(_backward, setup_context=_setup_context)
