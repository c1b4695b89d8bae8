"""``depth_splat``: sum-pooling of depth-weighted image features into BEV cells (the Lift-Splat "splat").

Registered once, as ``torch.ops.polarbev.depth_splat`` with one autograd formula (whose backward is
the op ``polarbev::depth_splat_backward``, returning the gradients of the depth and the features)
and one fake implementation (the forward registered by :func:`polarbev.ops.registration.forward_op`,
so that compilers build its Triton kernels into their output), for eager mode, ``torch.compile``,
``torch.export`` and ``torch.library.opcheck`` alike. The implementation runs the Triton kernels
where they can take the tensors and the reference otherwise; every path checks its arguments with
:func:`polarbev.reference.depth_splat.check_depth_splat_inputs`. The interval index
(:func:`polarbev.reference.depth_splat.splat_intervals`) is plain torch ops and serves both
backends.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType

import torch
from torch import Tensor

from polarbev import runtime
from polarbev.ops.registration import forward_op
from polarbev.reference.checks import expect_size_pair
from polarbev.reference.depth_splat import (
    SplatIntervals,
    check_depth_splat_inputs,
    frustum_pool,
    frustum_pool_backward,
    unpack_intervals,
)
from polarbev.reference.depth_splat import depth_splat as reference_depth_splat


def _kernels() -> ModuleType:
    """``polarbev.kernels.depth_splat``, imported on the first kernel call (so that
    ``TRITON_INTERPRET`` may still be set after polarbev is imported)."""
    return importlib.import_module("polarbev.kernels.depth_splat")


def depth_splat(
    depth: Tensor, features: Tensor, point_cells: Tensor, intervals: SplatIntervals, grid_shape: tuple[int, int]
) -> Tensor:
    """Sum-pool the depth-weighted features of every frustum point into its BEV cell: (B, C, A, R) channels-last.

    Arguments and result as :func:`polarbev.reference.depth_splat`; the backend in effect picks the
    registered op (Triton kernels, which pool by ``intervals``) or the reference.

    Raises:
        ValueError: an argument of the wrong shape, dtype or device.
    """
    if runtime.use_kernels(depth):
        order, cell_starts = unpack_intervals("depth_splat", intervals)
        size = expect_size_pair("depth_splat", "grid_shape", grid_shape, letters="A, R")
        return torch.ops.polarbev.depth_splat(depth, features, point_cells, order, cell_starts, list(size))
    return reference_depth_splat(depth, features, point_cells, intervals, grid_shape)


@forward_op("polarbev::depth_splat")
def _depth_splat_op(
    depth: Tensor, features: Tensor, point_cells: Tensor, order: Tensor, cell_starts: Tensor, grid_shape: Sequence[int]
) -> Tensor:
    size = check_depth_splat_inputs(depth, features, point_cells, (order, cell_starts), grid_shape)
    if runtime.kernels_run_on(depth):
        return _kernels().depth_splat_forward(
            depth, features, order, cell_starts, size, poison=runtime.poison_outputs()
        )
    return frustum_pool(depth, features, point_cells, size)


@_depth_splat_op.register_fake
def _(depth, features, point_cells, order, cell_starts, grid_shape):
    num_angular, num_radial = check_depth_splat_inputs(
        depth, features, point_cells, (order, cell_starts), grid_shape, read_values=False
    )
    shape = (depth.shape[0], features.shape[-1], num_angular, num_radial)
    return features.new_empty(shape).contiguous(memory_format=torch.channels_last)


@torch.library.custom_op("polarbev::depth_splat_backward", mutates_args=())
def _depth_splat_backward_op(
    grad_out: Tensor, depth: Tensor, features: Tensor, point_cells: Tensor
) -> tuple[Tensor, Tensor]:
    """Gradients to (depth, features) of the (B, C, A, R) output gradient ``grad_out`` (any memory
    format); the other tensors are the forward's, checked by it already."""
    if runtime.kernels_run_on(depth):
        return _kernels().depth_splat_backward(grad_out, depth, features, point_cells, poison=runtime.poison_outputs())
    return frustum_pool_backward(grad_out, depth, features, point_cells)


@_depth_splat_backward_op.register_fake
def _(grad_out, depth, features, point_cells):
    return depth.new_empty(depth.shape), features.new_empty(features.shape)


def _setup_context(ctx, inputs, output) -> None:
    depth, features, point_cells, _, _, _ = inputs
    ctx.save_for_backward(depth, features, point_cells)


def _backward(ctx, grad_out):
    depth, features, point_cells = ctx.saved_tensors
    grad_depth, grad_features = torch.ops.polarbev.depth_splat_backward(grad_out, depth, features, point_cells)
    return grad_depth, grad_features, None, None, None, None


_depth_splat_op.register_autograd(_backward, setup_context=_setup_context)
