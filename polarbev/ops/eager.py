"""Eager-mode autograd functions of the fused ops: the Triton launchers called directly.

``torch.ops.polarbev.*`` (:mod:`polarbev.ops.library`) is what ``torch.compile``,
``torch.export`` and ``torch.library.opcheck`` see. In eager mode every call through a custom
op makes several Python round trips through the dispatcher (the op, its autograd wrapper, the
backward op); these functions run the same launchers with the same gradients without them, so
an eager step spends less host time per op.

Shapes are those of :mod:`polarbev.reference`.
"""

from __future__ import annotations

import torch
from torch.autograd.function import FunctionCtx

from polarbev.ops.determinism import deterministic


class PolarSample(torch.autograd.Function):
    """``polar_sample`` on the Triton kernels: features (B, N, Hf, Wf, C), lidar2img (B, N, 4, 4),
    cells (P, 2) m, heights (B, P) m, camera_weights (B, P, N) or None -> (B, P, C)."""

    @staticmethod
    def forward(
        ctx: FunctionCtx,
        features: torch.Tensor,
        lidar2img: torch.Tensor,
        cells: torch.Tensor,
        heights: torch.Tensor,
        camera_weights: torch.Tensor | None,
        image_size: tuple[int, int],
        records_graph: bool,
    ) -> torch.Tensor:
        """``records_graph``: grad mode was on at the call. ``ctx.needs_input_grad`` cannot tell:
        it follows ``requires_grad`` whatever the grad mode."""
        from polarbev.kernels.polar_sample import gradient_buffers, polar_sample_forward, prepare_inputs

        prepared = prepare_inputs(features, lidar2img, cells, heights, camera_weights)
        ctx.save_for_backward(*prepared)
        ctx.image_size = image_size
        # The backward runs on the autograd engine's device thread, where allocating is several
        # times slower than here: the atomic backward's outputs are allocated now (a features-sized
        # float32 buffer held until the backward), and taken by the first backward that runs.
        needs_buffers = records_graph and any(ctx.needs_input_grad) and not deterministic()
        features, _, _, heights, camera_weights = prepared
        ctx.buffers = gradient_buffers(features, heights, camera_weights) if needs_buffers else None
        return polar_sample_forward(*prepared, image_size, prepared=True)

    @staticmethod
    def backward(ctx: FunctionCtx, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        from polarbev.kernels.polar_sample import polar_sample_backward

        # The backward runs on the autograd engine's device thread, where Python is slower than on
        # the caller's: the prepared inputs and buffers are reused, and the float32 feature
        # gradient is left for the engine to convert to the features' dtype. A second backward
        # through the same graph (retain_graph) allocates its own buffers.
        buffers, ctx.buffers = ctx.buffers, None
        grad_f, grad_z, grad_w = polar_sample_backward(
            grad_out, *ctx.saved_tensors, ctx.image_size, deterministic=deterministic(), prepared=True,
            float32_grad_features=True, buffers=buffers,
        )  # fmt: skip
        return grad_f, None, None, grad_z, grad_w, None, None


class PolarToCartesian(torch.autograd.Function):
    """``polar_to_cartesian`` on the Triton kernels: polar (B, C, A, R), sample_indices (X, Y, 2)
    -> (B, C, X, Y)."""

    @staticmethod
    def forward(ctx: FunctionCtx, polar: torch.Tensor, sample_indices: torch.Tensor) -> torch.Tensor:
        from polarbev.kernels.polar_to_cartesian import polar_to_cartesian_forward

        ctx.save_for_backward(sample_indices)
        ctx.polar_shape = tuple(polar.shape)
        return polar_to_cartesian_forward(polar, sample_indices)

    @staticmethod
    def backward(ctx: FunctionCtx, grad_out: torch.Tensor) -> tuple[torch.Tensor, None]:
        from polarbev.kernels.polar_to_cartesian import polar_to_cartesian_backward

        (sample_indices,) = ctx.saved_tensors
        grad = polar_to_cartesian_backward(grad_out, sample_indices, ctx.polar_shape, deterministic=deterministic())
        return grad, None  # float32: the autograd engine converts it to the polar map's dtype
