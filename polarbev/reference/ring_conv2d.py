"""Pure-torch reference of ``ring_conv2d``: circular padding on the angular axis (dim -2),
zero padding on the radial axis (dim -1), convolution, then the fused epilogue."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from polarbev.reference.checks import expect_same_device, expect_shape


def check_ring_conv2d_inputs(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: int, residual: torch.Tensor | None
) -> None:
    """The one argument check of ``ring_conv2d``: shapes as in :func:`ring_conv2d`, odd kernel sizes,
    ``stride`` >= 1, one device; a ``ValueError`` naming the argument otherwise."""
    op = "ring_conv2d"
    batch, in_channels, num_angular, num_radial = expect_shape(
        op, "x", x, [("B", None), ("C_in", None), ("A", None), ("R", None)]
    )
    out_channels, _, kernel_h, kernel_w = expect_shape(
        op, "weight", weight, [("C_out", None), ("C_in", in_channels), ("kh", None), ("kw", None)]
    )
    if kernel_h % 2 == 0 or kernel_w % 2 == 0:
        raise ValueError(f"{op}: weight must have odd kernel sizes, got {kernel_h}x{kernel_w}")
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"{op}: stride must be a positive integer, got {stride!r}")
    if bias is not None:
        expect_shape(op, "bias", bias, [("C_out", out_channels)])
    if residual is not None:
        out_size = [(num_angular - 1) // stride + 1, (num_radial - 1) // stride + 1]
        dims = [("B", batch), ("C_out", out_channels), ("A_out", out_size[0]), ("R_out", out_size[1])]
        expect_shape(op, "residual", residual, dims)
    expect_same_device(op, ("x", x), ("weight", weight), ("bias", bias), ("residual", residual))


def circular_pad_angular(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Wrap ``pad`` rows of the angular axis (dim -2) around each side: (..., A, R) -> (..., A + 2 pad, R).

    Built from slices and a concatenation (not ``F.pad(mode='circular')``) so that it exports
    to every ONNX opset and works for ``pad`` up to the axis length.
    """
    if pad == 0:
        return x
    size = x.shape[-2]
    if pad > size:
        raise ValueError(f"circular padding of {pad} rows needs an angular axis of at least {pad}, got {size}")
    return torch.cat([x[..., size - pad :, :], x, x[..., :pad, :]], dim=-2)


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
    check_ring_conv2d_inputs(x, weight, bias, stride, residual)
    kernel_h, kernel_w = weight.shape[-2:]
    pad_h, pad_w = kernel_h // 2, kernel_w // 2
    if circular:
        out = F.conv2d(circular_pad_angular(x, pad_h), weight, bias, stride=stride, padding=(0, pad_w))
    else:
        out = F.conv2d(x, weight, bias, stride=stride, padding=(pad_h, pad_w))
    if residual is not None:
        out = out + residual
    return torch.relu(out) if relu else out
