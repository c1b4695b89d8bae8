"""``ring_conv2d``: convolution wrapping the angular axis, with a fused bias / residual / ReLU epilogue.

Registered once, as ``torch.ops.polarbev.ring_conv2d`` with one autograd formula and one fake
implementation (the forward registered by :func:`polarbev.ops.registration.forward_op`, so that
compilers build its Triton kernels into their output), for eager mode, ``torch.compile``,
``torch.export`` and ``torch.library.opcheck`` alike. The forward runs the Triton implicit-GEMM
kernel where it can take the tensors and the reference otherwise; the backward is
:func:`polarbev.reference.ring_conv2d.ring_conv2d_backward` (cuDNN's gradient convolutions on the
wrapped input), plain torch ops that every mode can trace. Every path checks its arguments with
:func:`polarbev.reference.ring_conv2d.check_ring_conv2d_inputs`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

import torch

from polarbev import runtime
from polarbev.ops.registration import forward_op
from polarbev.reference.ring_conv2d import check_ring_conv2d_inputs, ring_conv2d_backward
from polarbev.reference.ring_conv2d import ring_conv2d as reference_ring_conv2d

KERNEL_IN_TRAINING = False
"""Whether backend ``auto`` runs the kernel when a gradient is wanted (training). Off: in training
the BatchNorms are not folded, so the kernel has no epilogue to fuse, and cuDNN's forward is the
faster one in the bf16-autocast training step of the BEV side (``polarbev bench ring-conv``, its
training cases; docs/ops.md)."""


AUTOCAST_DEVICES = ("cuda", "cpu")
"""Device types whose ``torch.autocast`` state the op follows."""


def _kernels() -> ModuleType:
    """``polarbev.kernels.ring_conv2d``, imported on the first kernel call (so that
    ``TRITON_INTERPRET`` may still be set after polarbev is imported)."""
    return importlib.import_module("polarbev.kernels.ring_conv2d")


def _wants_gradient(*tensors: torch.Tensor | None) -> bool:
    """Whether autograd will record a call on ``tensors`` (grad mode on and one of them requires grad)."""
    return torch.is_grad_enabled() and any(tensor is not None and tensor.requires_grad for tensor in tensors)


def _autocast(*tensors: torch.Tensor | None) -> list[torch.Tensor | None]:
    """Under ``torch.autocast`` for the tensors' device, the floating-point ones in the autocast dtype
    (what autocast does for ``conv2d``, residual included); unchanged otherwise."""
    first = tensors[0]
    if not isinstance(first, torch.Tensor):
        return list(tensors)
    device = first.device.type
    # a fixed list rather than torch.amp.is_autocast_available, which torch.compile cannot trace
    if device not in AUTOCAST_DEVICES or not torch.is_autocast_enabled(device):
        return list(tensors)
    dtype = torch.get_autocast_dtype(device)
    return [t.to(dtype) if isinstance(t, torch.Tensor) and t.is_floating_point() else t for t in tensors]


def ring_conv2d(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    stride: int = 1,
    residual: torch.Tensor | None = None,
    relu: bool = False,
    circular: bool = True,
    use_kernel: bool = True,
) -> torch.Tensor:
    """Ring convolution of a (B, C_in, A, R) map: (B, C_out, A_out, R_out).

    Arguments and result as :func:`polarbev.reference.ring_conv2d`. Backend ``auto`` runs the
    registered op (Triton kernel) on CUDA tensors when no gradient is wanted and ``use_kernel`` (a
    per-layer choice: the inference engine times both paths of every layer shape on its GPU and
    keeps the faster, :mod:`polarbev.inference.ring_conv_choice`), and in training as
    :data:`KERNEL_IN_TRAINING` says; backend ``triton`` always runs it; ``reference`` never. Under
    ``torch.autocast`` every floating-point argument is cast to the autocast dtype first.

    Raises:
        ValueError: an argument of the wrong shape, dtype or device, or a wrap wider than the angular axis.
    """
    x, weight, bias, residual = _autocast(x, weight, bias, residual)
    use_op = runtime.use_kernels(x)
    if use_op and runtime.backend() == "auto":
        use_op = KERNEL_IN_TRAINING if _wants_gradient(x, weight, bias, residual) else use_kernel
    if use_op:
        return torch.ops.polarbev.ring_conv2d(x, weight, bias, stride, residual, relu, circular)
    return reference_ring_conv2d(x, weight, bias, stride=stride, residual=residual, relu=relu, circular=circular)


@forward_op("polarbev::ring_conv2d")
def _ring_conv2d_op(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: int,
    residual: torch.Tensor | None,
    relu: bool,
    circular: bool,
) -> torch.Tensor:
    check_ring_conv2d_inputs(x, weight, bias, stride, residual, circular)
    if runtime.kernels_run_on(x):
        return _kernels().ring_conv2d_forward(
            x, weight, bias, stride, residual, relu, circular, poison=runtime.poison_outputs()
        )
    out = reference_ring_conv2d(x, weight, bias, stride=stride, residual=residual, relu=relu, circular=circular)
    return out.contiguous(memory_format=torch.channels_last)  # the kernel's layout, as the fake states


@_ring_conv2d_op.register_fake
def _(x, weight, bias, stride, residual, relu, circular):
    check_ring_conv2d_inputs(x, weight, bias, stride, residual, circular)
    batch, _, num_angular, num_radial = x.shape
    shape = (batch, weight.shape[0], (num_angular - 1) // stride + 1, (num_radial - 1) // stride + 1)
    return x.new_empty(shape).contiguous(memory_format=torch.channels_last)


def _setup_context(ctx, inputs, output) -> None:
    x, weight, bias, stride, residual, relu, circular = inputs
    ctx.save_for_backward(x, weight, output if relu else None)
    ctx.stride, ctx.circular = stride, circular
    ctx.has_bias, ctx.has_residual = bias is not None, residual is not None


def _backward(ctx, grad_out):
    x, weight, output = ctx.saved_tensors
    if output is not None:
        grad_out = torch.where(output > 0, grad_out, 0)
    needs = (ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.has_bias and ctx.needs_input_grad[2])
    grad_x, grad_weight, grad_bias = ring_conv2d_backward(grad_out, x, weight, ctx.stride, ctx.circular, needs)
    grad_residual = grad_out if ctx.has_residual and ctx.needs_input_grad[4] else None
    return grad_x, grad_weight, grad_bias, None, grad_residual, None, None


_ring_conv2d_op.register_autograd(_backward, setup_context=_setup_context)
