"""Triton kernels of ``polar_to_cartesian``: bilinear resampling of a (B, C, A, R) polar map at
fractional (angular, radial) indices, wrapping the angular axis; forward and backward.

Math and signatures are those of :func:`polarbev.reference.polar_to_cartesian` (taps as in
:func:`polarbev.reference.polar_to_cartesian.bilinear_taps`). The batch and channel axes are
flattened into one axis of B*C maps; a program owns ``BLOCK_M`` maps x ``BLOCK_S`` output cells,
so the taps of a cell are computed once and reused for all its maps.

- Forward: gathers, one writer per output element.
- Backward: float32 atomic adds into the polar gradient (``_polar_to_cartesian_bwd_kernel``), or,
  in deterministic mode, the taps are written out (``_polar_to_cartesian_bwd_taps_kernel``) and
  :mod:`polarbev.kernels.segment_gather` sums them in a fixed order.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch.library import wrap_triton

from ._common import new_output, tuning_configs
from .segment_gather import gather_by_key

_CONFIGS = [
    triton.Config({"BLOCK_M": 16, "BLOCK_S": 64}, num_warps=4),
    triton.Config({"BLOCK_M": 8, "BLOCK_S": 128}, num_warps=4),
    triton.Config({"BLOCK_M": 32, "BLOCK_S": 64}, num_warps=8),
    triton.Config({"BLOCK_M": 4, "BLOCK_S": 256}, num_warps=4),
]


@triton.jit
def _polar_taps(idx_ptr, offs_s, smask, A, R, r_top):
    """Flat polar indices a * R + r and weights of the four taps of the output cells ``offs_s``, and
    whether both indices of each cell are finite (where not, the taps are (0, 0) with weight 0: a NaN
    or inf index must not become an index outside the map).

    ``r_top`` = max(R - 2, 0) is the largest lower radial tap (a float, so no specialisation bites).
    """
    r_top = tl.cast(r_top, tl.float32)  # inductor passes Python floats to the kernels it compiles as float64 scalars
    angular = tl.load(idx_ptr + 2 * offs_s, mask=smask, other=0.0)
    radial = tl.load(idx_ptr + 2 * offs_s + 1, mask=smask, other=0.0)
    finite = ((angular - angular) == 0) & ((radial - radial) == 0)  # false for NaN and for +-inf
    angular = tl.where(finite, angular, 0.0)
    radial = tl.minimum(tl.maximum(tl.where(finite, radial, 0.0), 0.0), R - 1.0)
    a_floor = tl.floor(angular)
    r_floor = tl.minimum(tl.floor(radial), r_top)
    wa = angular - a_floor
    wr = tl.minimum(tl.maximum(radial - r_floor, 0.0), 1.0)
    a0 = a_floor.to(tl.int32) % A
    a0 = tl.where(a0 < 0, a0 + A, a0)
    a1 = tl.where(a0 + 1 == A, 0, a0 + 1)
    r0 = r_floor.to(tl.int32)
    r1 = tl.minimum(r0 + 1, R - 1)
    return (
        a0 * R + r0, a0 * R + r1, a1 * R + r0, a1 * R + r1,
        tl.where(finite, (1 - wa) * (1 - wr), 0.0), (1 - wa) * wr, wa * (1 - wr), wa * wr, finite,
    )  # fmt: skip


@triton.jit
def _tile(offs_m, offs_s, M, S):
    """Row-major [BLOCK_M, BLOCK_S] offsets into a (M, S) array, and their mask."""
    mask = (offs_m < M)[:, None] & (offs_s < S)[None, :]
    return offs_m.to(tl.int64)[:, None] * S + offs_s[None, :], mask


@triton.autotune(configs=tuning_configs(_CONFIGS), key=["M", "S", "AR"])
@triton.jit
def _polar_to_cartesian_fwd_kernel(
    polar_ptr, idx_ptr, out_ptr, M, S, A, R, AR, r_top, BLOCK_M: tl.constexpr, BLOCK_S: tl.constexpr
):  # fmt: skip
    """out[m, s] = sum of the four taps of polar[m] at cell s; grid (cdiv(S, BLOCK_S), cdiv(M, BLOCK_M))."""
    offs_s = tl.program_id(0) * BLOCK_S + tl.arange(0, BLOCK_S)
    offs_m = tl.program_id(1) * BLOCK_M + tl.arange(0, BLOCK_M)
    k00, k01, k10, k11, w00, w01, w10, w11, finite = _polar_taps(idx_ptr, offs_s, offs_s < S, A, R, r_top)
    out_offs, mask = _tile(offs_m, offs_s, M, S)
    mask_taps = mask & finite[None, :]  # a cell of a non-finite index reads nothing and is 0
    maps = polar_ptr + offs_m.to(tl.int64)[:, None] * AR
    acc = w00[None, :] * tl.load(maps + k00[None, :], mask=mask_taps, other=0.0).to(tl.float32)
    acc += w01[None, :] * tl.load(maps + k01[None, :], mask=mask_taps, other=0.0).to(tl.float32)
    acc += w10[None, :] * tl.load(maps + k10[None, :], mask=mask_taps, other=0.0).to(tl.float32)
    acc += w11[None, :] * tl.load(maps + k11[None, :], mask=mask_taps, other=0.0).to(tl.float32)
    tl.store(out_ptr + out_offs, acc.to(out_ptr.dtype.element_ty), mask=mask)


@triton.autotune(configs=tuning_configs(_CONFIGS), key=["M", "S", "AR"], reset_to_zero=["grad_polar_ptr"])
@triton.jit
def _polar_to_cartesian_bwd_kernel(
    grad_ptr, idx_ptr, grad_polar_ptr, M, S, A, R, AR, r_top, BLOCK_M: tl.constexpr, BLOCK_S: tl.constexpr
):  # fmt: skip
    """grad_polar[m, tap(s)] += weight(s) * grad[m, s] with float32 atomics; grid as the forward."""
    offs_s = tl.program_id(0) * BLOCK_S + tl.arange(0, BLOCK_S)
    offs_m = tl.program_id(1) * BLOCK_M + tl.arange(0, BLOCK_M)
    k00, k01, k10, k11, w00, w01, w10, w11, finite = _polar_taps(idx_ptr, offs_s, offs_s < S, A, R, r_top)
    grad_offs, mask = _tile(offs_m, offs_s, M, S)
    mask = mask & finite[None, :]  # a cell of a non-finite index passes no gradient
    g = tl.load(grad_ptr + grad_offs, mask=mask, other=0.0).to(tl.float32)
    maps = grad_polar_ptr + offs_m.to(tl.int64)[:, None] * AR
    tl.atomic_add(maps + k00[None, :], w00[None, :] * g, mask=mask, sem="relaxed")
    tl.atomic_add(maps + k01[None, :], w01[None, :] * g, mask=mask, sem="relaxed")
    tl.atomic_add(maps + k10[None, :], w10[None, :] * g, mask=mask, sem="relaxed")
    tl.atomic_add(maps + k11[None, :], w11[None, :] * g, mask=mask, sem="relaxed")


@triton.jit
def _polar_to_cartesian_bwd_taps_kernel(idx_ptr, keys_ptr, weights_ptr, S, A, R, r_top, BLOCK_S: tl.constexpr):
    """keys[s, t], weights[s, t]: the four taps of every output cell, for the deterministic backward."""
    offs_s = tl.program_id(0) * BLOCK_S + tl.arange(0, BLOCK_S)
    smask = offs_s < S
    k00, k01, k10, k11, w00, w01, w10, w11, _ = _polar_taps(idx_ptr, offs_s, smask, A, R, r_top)
    tl.store(keys_ptr + 4 * offs_s, k00, mask=smask)
    tl.store(keys_ptr + 4 * offs_s + 1, k01, mask=smask)
    tl.store(keys_ptr + 4 * offs_s + 2, k10, mask=smask)
    tl.store(keys_ptr + 4 * offs_s + 3, k11, mask=smask)
    tl.store(weights_ptr + 4 * offs_s, w00, mask=smask)
    tl.store(weights_ptr + 4 * offs_s + 1, w01, mask=smask)
    tl.store(weights_ptr + 4 * offs_s + 2, w10, mask=smask)
    tl.store(weights_ptr + 4 * offs_s + 3, w11, mask=smask)


def _grid(maps: int, cells: int):
    def grid(meta: dict) -> tuple[int, int]:
        return (triton.cdiv(cells, meta["BLOCK_S"]), triton.cdiv(maps, meta["BLOCK_M"]))

    return grid


def _polar_sizes(num_angular: int, num_radial: int) -> tuple[int, int, int, float]:
    """The kernels' ``A, R, AR`` and ``r_top`` = max(R - 2, 0), the largest lower radial tap, as a float."""
    return num_angular, num_radial, num_angular * num_radial, float(max(num_radial - 2, 0))


def polar_to_cartesian_forward(
    polar: torch.Tensor, sample_indices: torch.Tensor, *, poison: bool = False
) -> torch.Tensor:
    """Fused forward of ``polar_to_cartesian`` (arguments checked by the caller).

    Args:
        polar: (B, C, A, R) float32/float16/bfloat16 polar map.
        sample_indices: (X, Y, 2) fractional (angular, radial) index of every output cell.
        poison: NaN-fill the output before the kernel writes it.

    Returns:
        (B, C, X, Y) in the dtype of ``polar``.
    """
    batch, channels, num_angular, num_radial = polar.shape
    out_x, out_y = sample_indices.shape[:2]
    out = new_output((batch, channels, out_x, out_y), polar.dtype, polar.device, poison)
    if out.numel() > 0:
        maps, cells = batch * channels, out_x * out_y
        wrap_triton(_polar_to_cartesian_fwd_kernel)[_grid(maps, cells)](
            polar.contiguous(), sample_indices.float().contiguous(), out, maps, cells,
            *_polar_sizes(num_angular, num_radial),
        )  # fmt: skip
    return out


def polar_to_cartesian_backward(
    grad_out: torch.Tensor,
    sample_indices: torch.Tensor,
    polar_shape: tuple[int, int, int, int],
    *,
    deterministic: bool,
    poison: bool = False,
) -> torch.Tensor:
    """Gradient of :func:`polar_to_cartesian_forward` with respect to the polar map.

    Args:
        grad_out: (B, C, X, Y) gradient of the output.
        sample_indices: (X, Y, 2) as in the forward.
        polar_shape: (B, C, A, R).
        deterministic: fixed-order sum (sort of the X*Y*4 taps and a gather) instead of atomics.
        poison: NaN-fill every buffer the kernels must write before they run.

    Returns:
        (B, C, A, R) float32.
    """
    batch, channels, num_angular, num_radial = polar_shape
    maps, cells = batch * channels, grad_out.shape[2] * grad_out.shape[3]
    indices = sample_indices.float().contiguous()
    device = grad_out.device
    num_angular, num_radial, num_taps, r_top = _polar_sizes(num_angular, num_radial)
    if not deterministic:
        grad = torch.zeros(polar_shape, dtype=torch.float32, device=device)
        if grad_out.numel() > 0:
            _polar_to_cartesian_bwd_kernel[_grid(maps, cells)](
                grad_out.contiguous(), indices, grad, maps, cells, num_angular, num_radial, num_taps, r_top
            )
        return grad
    keys = new_output((cells, 4), torch.int32, device, poison=False)
    weights = new_output((cells, 4), torch.float32, device, poison)
    block_s = 256
    _polar_to_cartesian_bwd_taps_kernel[(triton.cdiv(cells, block_s),)](
        indices, keys, weights, cells, num_angular, num_radial, r_top, block_s
    )
    rows = torch.arange(cells * 4, device=device) // 4
    by_cell = grad_out.reshape(maps, cells).t()  # (X*Y, B*C)
    grad = gather_by_key(keys.reshape(-1), rows, weights.reshape(-1), by_cell, num_taps, poison=poison)
    return grad.t().contiguous().view(polar_shape)
