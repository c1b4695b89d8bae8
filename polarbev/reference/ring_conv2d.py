"""Pure-torch reference of ``ring_conv2d``: circular padding on the angular axis (dim -2),
zero padding on the radial axis (dim -1), convolution, then the fused epilogue; and the backward
formula that the fused op shares (cuDNN's gradient convolutions on the padded input)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from polarbev.errors import InputValueError
from polarbev.reference.checks import expect_same_device, expect_shape


def check_ring_conv2d_inputs(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: int,
    residual: torch.Tensor | None,
    circular: bool = True,
) -> None:
    """The one argument check of ``ring_conv2d``: shapes as in :func:`ring_conv2d`, odd kernel sizes,
    ``stride`` >= 1, with ``circular`` an angular axis of at least the padding (kh // 2 rows), one
    device and one dtype; a ``ValueError`` naming the argument otherwise."""
    op = "ring_conv2d"
    batch, in_channels, num_angular, num_radial = expect_shape(
        op, "x", x, [("B", None), ("C_in", None), ("A", None), ("R", None)]
    )
    out_channels, _, kernel_h, kernel_w = expect_shape(
        op, "weight", weight, [("C_out", None), ("C_in", in_channels), ("kh", None), ("kw", None)]
    )
    if kernel_h % 2 == 0 or kernel_w % 2 == 0:
        raise InputValueError(f"{op}: weight must have odd kernel sizes, got {kernel_h}x{kernel_w}")
    if circular and kernel_h // 2 > num_angular:
        raise InputValueError(
            f"{op}: a {kernel_h}x{kernel_w} ring convolution wraps {kernel_h // 2} rows and needs an angular axis "
            f"(x's dim -2) of at least {kernel_h // 2}, got {num_angular}"
        )
    if not isinstance(stride, int) or stride < 1:
        raise InputValueError(f"{op}: stride must be a positive integer, got {stride!r}")
    if bias is not None:
        expect_shape(op, "bias", bias, [("C_out", out_channels)])
    if residual is not None:
        out_size = [(num_angular - 1) // stride + 1, (num_radial - 1) // stride + 1]
        dims = [("B", batch), ("C_out", out_channels), ("A_out", out_size[0]), ("R_out", out_size[1])]
        expect_shape(op, "residual", residual, dims)
    expect_same_device(op, ("x", x), ("weight", weight), ("bias", bias), ("residual", residual))
    for name, tensor in (("weight", weight), ("bias", bias), ("residual", residual)):
        if tensor is not None and tensor.dtype != x.dtype:
            raise InputValueError(f"{op}: {name} must have x's dtype {x.dtype}, got {tensor.dtype}")


def circular_pad_angular(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Wrap ``pad`` rows of the angular axis (dim -2) around each side: (..., A, R) -> (..., A + 2 pad, R).

    Built from slices and a concatenation (not ``F.pad(mode='circular')``) so that it exports
    to every ONNX opset and works for ``pad`` up to the axis length.
    """
    if pad == 0:
        return x
    size = x.shape[-2]
    if pad > size:
        raise InputValueError(f"circular padding of {pad} rows needs an angular axis of at least {pad}, got {size}")
    return torch.cat([x[..., size - pad :, :], x, x[..., :pad, :]], dim=-2)


def padded_input(x: torch.Tensor, weight: torch.Tensor, circular: bool) -> tuple[torch.Tensor, tuple[int, int]]:
    """The input a plain convolution needs to compute the ring convolution, and its zero padding:
    with ``circular`` the (B, C, A + 2 (kh // 2), R) angularly wrapped copy and (0, kw // 2), otherwise
    ``x`` itself and (kh // 2, kw // 2)."""
    pad_h, pad_w = weight.shape[-2] // 2, weight.shape[-1] // 2
    if circular:
        return circular_pad_angular(x, pad_h), (0, pad_w)
    return x, (pad_h, pad_w)


def ring_conv2d(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    stride: int = 1,
    residual: torch.Tensor | None = None,
    relu: bool = False,
    circular: bool = True,
) -> torch.Tensor:
    """Ring convolution with 'same' padding and a fused epilogue.

    Args:
        x: (B, C_in, A, R) input map; A is the angular (wrapping) axis.
        weight: (C_out, C_in, kh, kw) with odd kh, kw.
        bias: (C_out,) or None (a folded BatchNorm becomes weight scale + bias).
        stride: spatial stride on both axes.
        residual: (B, C_out, A_out, R_out) added before the ReLU, or None.
        relu: apply ReLU last.
        circular: wrap the angular axis (False: zero padding on both axes).

    Returns:
        (B, C_out, A_out, R_out) with ``A_out = floor((A - 1) / stride) + 1``, likewise R_out.

    Raises:
        ValueError: an argument of the wrong shape or device (:func:`check_ring_conv2d_inputs`).
    """
    check_ring_conv2d_inputs(x, weight, bias, stride, residual, circular)
    padded, padding = padded_input(x, weight, circular)
    out = F.conv2d(padded, weight, bias, stride=stride, padding=padding)
    if residual is not None:
        out = out + residual
    return torch.relu(out) if relu else out


def ring_conv2d_backward(
    grad_out: torch.Tensor,
    x: torch.Tensor,
    weight: torch.Tensor,
    stride: int,
    circular: bool,
    needs: tuple[bool, bool, bool],
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Gradients of the convolution part of :func:`ring_conv2d` (the epilogue's ReLU already applied
    to ``grad_out`` by the caller; a residual's gradient is ``grad_out`` itself).

    Args:
        grad_out: (B, C_out, A_out, R_out) gradient of the pre-ReLU output.
        x, weight, stride, circular: as in the forward.
        needs: which of (x, weight, bias) want a gradient.

    Returns:
        (B, C_in, A, R), (C_out, C_in, kh, kw) and (C_out,) gradients, None where not needed. The
        wrapped rows' gradients are added back onto the rows they copy.
    """
    need_x, need_weight, need_bias = needs
    padded, padding = padded_input(x, weight, circular)
    grad_x = grad_weight = grad_bias = None
    if need_x:
        grad_padded = torch.nn.grad.conv2d_input(padded.shape, weight, grad_out, stride=stride, padding=padding)
        grad_x = _unwrap_angular(grad_padded, x.shape[-2]) if circular else grad_padded
    if need_weight:
        grad_weight = torch.nn.grad.conv2d_weight(padded, weight.shape, grad_out, stride=stride, padding=padding)
    if need_bias:
        grad_bias = grad_out.sum(dim=(0, 2, 3))
    return grad_x, grad_weight, grad_bias


def _unwrap_angular(grad_padded: torch.Tensor, size: int) -> torch.Tensor:
    """(..., A + 2 pad, R) gradient of a :func:`circular_pad_angular` copy -> (..., A, R) of its source."""
    pad = (grad_padded.shape[-2] - size) // 2
    grad = grad_padded[..., pad : pad + size, :].clone()
    grad[..., size - pad :, :] += grad_padded[..., :pad, :]
    grad[..., :pad, :] += grad_padded[..., pad + size :, :]
    return grad
