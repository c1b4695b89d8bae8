"""``polar_to_cartesian``: bilinear resampling of a polar map onto the Cartesian grid, wrapping in angle.

Registered once, as ``torch.ops.polarbev.polar_to_cartesian`` with one autograd formula (whose
backward is the op ``polarbev::polar_to_cartesian_backward``) and one fake implementation (the
forward registered by :func:`polarbev.ops.registration.forward_op`, so that compilers build its
Triton kernels into their output), for eager mode, ``torch.compile``, ``torch.export`` and
``torch.library.opcheck`` alike. The implementation runs the Triton kernels where they can take the
tensors and the reference otherwise; every path checks its arguments with
:func:`polarbev.reference.polar_to_cartesian.check_polar_to_cartesian_inputs`.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType

import torch

from polarbev import runtime
from polarbev.ops.registration import forward_op
from polarbev.reference.polar_to_cartesian import check_polar_to_cartesian_inputs
from polarbev.reference.polar_to_cartesian import polar_to_cartesian as reference_polar_to_cartesian


def _kernels() -> ModuleType:
    """``polarbev.kernels.polar_to_cartesian``, imported on the first kernel call (so that
    ``TRITON_INTERPRET`` may still be set after polarbev is imported)."""
    return importlib.import_module("polarbev.kernels.polar_to_cartesian")


def polar_to_cartesian(polar: torch.Tensor, sample_indices: torch.Tensor) -> torch.Tensor:
    """Resample a (B, C, D_ang, D_rad) polar map at (X, Y, 2) fractional indices: (B, C, X, Y).

    Arguments and result as :func:`polarbev.reference.polar_to_cartesian`; the backend in effect
    picks the registered op (Triton kernels) or the reference.

    Raises:
        ValueError: an argument of the wrong shape, dtype or device.
    """
    if runtime.use_kernels(polar):
        return torch.ops.polarbev.polar_to_cartesian(polar, sample_indices)
    return reference_polar_to_cartesian(polar, sample_indices)


@forward_op("polarbev::polar_to_cartesian")
def _polar_to_cartesian_op(polar: torch.Tensor, sample_indices: torch.Tensor) -> torch.Tensor:
    check_polar_to_cartesian_inputs(polar, sample_indices)
    if runtime.kernels_run_on(polar):
        return _kernels().polar_to_cartesian_forward(polar, sample_indices, poison=runtime.poison_outputs())
    return reference_polar_to_cartesian(polar, sample_indices)


@_polar_to_cartesian_op.register_fake
def _(polar, sample_indices):
    check_polar_to_cartesian_inputs(polar, sample_indices)
    return polar.new_empty((polar.shape[0], polar.shape[1], sample_indices.shape[0], sample_indices.shape[1]))


@torch.library.custom_op("polarbev::polar_to_cartesian_backward", mutates_args=())
def _polar_to_cartesian_backward_op(
    grad_out: torch.Tensor,
    sample_indices: torch.Tensor,
    polar_shape: Sequence[int],
    dtype: torch.dtype,
    deterministic: bool,
) -> torch.Tensor:
    """Gradient to the (B, C, A, R) polar map, in ``dtype``."""
    shape = tuple(int(size) for size in polar_shape)
    if runtime.kernels_run_on(grad_out) and dtype in runtime.KERNEL_DTYPES:
        grad = _kernels().polar_to_cartesian_backward(
            grad_out, sample_indices, shape, deterministic=deterministic, poison=runtime.poison_outputs()
        )
        return grad.to(dtype)
    zeros = grad_out.new_zeros(shape, dtype=dtype)
    _, vjp = torch.func.vjp(lambda polar: reference_polar_to_cartesian(polar, sample_indices), zeros)
    return vjp(grad_out.to(dtype))[0]


@_polar_to_cartesian_backward_op.register_fake
def _(grad_out, sample_indices, polar_shape, dtype, deterministic):
    return grad_out.new_empty(tuple(polar_shape), dtype=dtype)


def _setup_context(ctx, inputs, output) -> None:
    polar, sample_indices = inputs
    ctx.save_for_backward(sample_indices)
    ctx.polar_shape = list(polar.shape)
    ctx.dtype = polar.dtype


def _backward(ctx, grad_out):
    (sample_indices,) = ctx.saved_tensors
    grad = torch.ops.polarbev.polar_to_cartesian_backward(
        grad_out, sample_indices, ctx.polar_shape, ctx.dtype, runtime.deterministic()
    )
    return grad, None


_polar_to_cartesian_op.register_autograd(_backward, setup_context=_setup_context)
