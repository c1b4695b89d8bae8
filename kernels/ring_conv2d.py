"""Triton kernel of ``ring_conv2d``: an implicit-GEMM convolution that wraps the angular axis and
zero-pads the radial one while it loads, with the epilogue (bias, residual add, ReLU) fused.

Math and signature are those of :func:`polarbev.reference.ring_conv2d`. The convolution is a GEMM
of ``M = B * A_out * R_out`` output cells by ``C_out`` channels over ``K = kh * kw * C_in``: a
program owns ``BLOCK_M`` cells x ``BLOCK_N`` channels and walks K one (tap, ``BLOCK_K`` input
channels) chunk at a time, so no padded or unfolded copy of the input exists. Activations are
read and written channels-last (cell-major, channels contiguous), which makes every chunk a
contiguous row per cell. Products run on the tensor cores (``tl.dot``; TF32 for float32 inputs
when ``torch.backends.cudnn.allow_tf32`` is set, as cuDNN does) and accumulate in float32.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch.library import wrap_triton

from ._common import new_output, tuning_configs

_CONFIGS = [
    triton.Config({"BLOCK_M": 128, "BLOCK_N": 64, "BLOCK_K": 32}, num_warps=4, num_stages=4),
    triton.Config({"BLOCK_M": 128, "BLOCK_N": 128, "BLOCK_K": 32}, num_warps=8, num_stages=3),
    triton.Config({"BLOCK_M": 64, "BLOCK_N": 64, "BLOCK_K": 64}, num_warps=4, num_stages=3),
]
"""Tile candidates: 128-cell tiles fill the tensor cores on the many-cell maps (400x100, 200x50),
64-cell tiles keep enough programs in flight on the small ones (100x25, 50x13); BLOCK_N 64 suits
C_out = 64 and 128 suits 128/192/256. Few candidates on purpose: every one is compiled for each
kernel size, stride and epilogue the model uses."""


_OPTIONAL_INPUTS = triton.heuristics(
    {
        "HAS_BIAS": lambda args: args["bias_ptr"] is not None,
        "HAS_RESIDUAL": lambda args: args["residual_ptr"] is not None,
    }
)
"""``HAS_BIAS`` / ``HAS_RESIDUAL``: whether a bias / residual was given (its pointer is None without)."""


@triton.autotune(configs=tuning_configs(_CONFIGS), key=["M", "C_in", "C_out", "KH", "KW", "STRIDE"])
@_OPTIONAL_INPUTS
@triton.jit
def _ring_conv2d_fwd_kernel(
    x_ptr, w_ptr, bias_ptr, residual_ptr, out_ptr,
    M, A, R, A_out, R_out, C_in, C_out,
    w_stride_o, w_stride_c, w_stride_h, w_stride_w,
    KH: tl.constexpr, KW: tl.constexpr, STRIDE: tl.constexpr, CIRCULAR: tl.constexpr,
    HAS_BIAS: tl.constexpr, HAS_RESIDUAL: tl.constexpr, RELU: tl.constexpr, PRECISION: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr,
):  # fmt: skip
    """out[m, n] = epilogue(sum_k x_tap[m, k] * w[k, n]); grid (cdiv(M, BLOCK_M), cdiv(C_out, BLOCK_N)).

    ``x`` is (B, A, R, C_in) contiguous, ``out`` and ``residual`` (B, A_out, R_out, C_out) contiguous;
    ``w`` is (C_out, C_in, KH, KW) with the strides given (contiguous or channels-last alike).
    """
    offs_m = tl.program_id(0) * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_n = tl.program_id(1) * BLOCK_N + tl.arange(0, BLOCK_N)
    m_mask = offs_m < M
    n_mask = offs_n < C_out
    r_out = offs_m % R_out
    a_out = (offs_m // R_out) % A_out
    batch = offs_m // (R_out * A_out)
    k_chunks = tl.cdiv(C_in, BLOCK_K)
    acc = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
    for step in range(KH * KW * k_chunks):
        tap = step // k_chunks
        dh = tap // KW
        dw = tap % KW
        offs_k = (step % k_chunks) * BLOCK_K + tl.arange(0, BLOCK_K)
        k_mask = offs_k < C_in
        a = a_out * STRIDE + dh - KH // 2
        r = r_out * STRIDE + dw - KW // 2
        valid = m_mask & (r >= 0) & (r < R)
        if CIRCULAR:
            a = tl.where(a < 0, a + A, a)
            a = tl.where(a >= A, a - A, a)
        else:
            valid = valid & (a >= 0) & (a < A)
        rows = ((batch * A + a) * R + r).to(tl.int64) * C_in
        x_tile = tl.load(x_ptr + rows[:, None] + offs_k[None, :], mask=valid[:, None] & k_mask[None, :], other=0.0)
        w_offs = offs_k[:, None] * w_stride_c + offs_n[None, :] * w_stride_o + dh * w_stride_h + dw * w_stride_w
        w_tile = tl.load(w_ptr + w_offs, mask=k_mask[:, None] & n_mask[None, :], other=0.0)
        acc = tl.dot(x_tile, w_tile, acc, input_precision=PRECISION)
    if HAS_BIAS:
        acc += tl.load(bias_ptr + offs_n, mask=n_mask, other=0.0).to(tl.float32)[None, :]
    out_offs = offs_m.to(tl.int64)[:, None] * C_out + offs_n[None, :]
    out_mask = m_mask[:, None] & n_mask[None, :]
    if HAS_RESIDUAL:
        acc += tl.load(residual_ptr + out_offs, mask=out_mask, other=0.0).to(tl.float32)
    if RELU:
        acc = tl.maximum(acc, 0.0)
    tl.store(out_ptr + out_offs, acc.to(out_ptr.dtype.element_ty), mask=out_mask)


def _cells_last(tensor: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> its (B, H, W, C) contiguous form (a view when ``tensor`` is channels-last already)."""
    return tensor.permute(0, 2, 3, 1).contiguous()


def dot_precision(dtype: torch.dtype) -> str:
    """``tl.dot``'s input precision for inputs of ``dtype``: TF32 for float32 while cuDNN may use it
    (``torch.backends.cudnn.allow_tf32``, on by default), exact otherwise (half types always)."""
    return "tf32" if dtype == torch.float32 and torch.backends.cudnn.allow_tf32 else "ieee"


def ring_conv2d_forward(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: int,
    residual: torch.Tensor | None,
    relu: bool,
    circular: bool,
    *,
    poison: bool = False,
) -> torch.Tensor:
    """Fused forward of ``ring_conv2d`` (arguments checked by the caller).

    Args:
        x: (B, C_in, A, R) float32/float16/bfloat16, any memory format (channels-last avoids a copy).
        weight: (C_out, C_in, kh, kw), odd kh and kw, in the dtype of ``x`` (any strides).
        bias: (C_out,) or None.
        stride: spatial stride on both axes.
        residual: (B, C_out, A_out, R_out) added before the ReLU, or None.
        relu: apply ReLU last.
        circular: wrap the angular axis (dim -2); zero padding on it otherwise.
        poison: NaN-fill the output before the kernel writes it.

    Returns:
        (B, C_out, A_out, R_out) in the dtype of ``x``, channels-last, with
        ``A_out = (A - 1) // stride + 1`` and likewise ``R_out``.
    """
    batch, in_channels, num_angular, num_radial = x.shape
    out_channels, _, kernel_h, kernel_w = weight.shape
    out_angular, out_radial = (num_angular - 1) // stride + 1, (num_radial - 1) // stride + 1
    out = new_output((batch, out_angular, out_radial, out_channels), x.dtype, x.device, poison)
    cells = batch * out_angular * out_radial
    if cells > 0 and out_channels > 0:

        def grid(meta: dict) -> tuple[int, int]:
            return (triton.cdiv(cells, meta["BLOCK_M"]), triton.cdiv(out_channels, meta["BLOCK_N"]))

        wrap_triton(_ring_conv2d_fwd_kernel)[grid](
            _cells_last(x), weight, None if bias is None else bias.contiguous(),
            None if residual is None else _cells_last(residual), out,
            cells, num_angular, num_radial, out_angular, out_radial, in_channels, out_channels,
            *weight.stride(),
            KH=kernel_h, KW=kernel_w, STRIDE=stride, CIRCULAR=circular, RELU=relu,
            PRECISION=dot_precision(x.dtype),
        )  # fmt: skip
    return out.permute(0, 3, 1, 2)
