"""Deterministic scatter-add as a sort followed by a gather: the feature gradient without atomics.

A backward kernel that would atomically add ``weight[e] * g[row[e], :]`` into ``out[key[e], :]``
instead writes (key, weight) per entry; here the entries are sorted by key (stably, so ties keep
their entry order) and one program per output row sums its segment in that fixed order. The
result is bit-identical from run to run on the same device and launch configuration.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import new_output

_BLOCK_E = 16
"""Entries of a segment summed per step: [BLOCK_E, BLOCK_C] tiles, reduced over entries in a fixed tree."""


@triton.jit
def _segment_gather_kernel(
    out_ptr, g_ptr, rows_ptr, w_ptr, offsets_ptr, C, BLOCK_E: tl.constexpr, BLOCK_C: tl.constexpr
):  # fmt: skip
    """out[s, c] = sum over e in [offsets[s], offsets[s+1]) of w[e] * g[rows[e], c]; grid (S, cdiv(C, BLOCK_C))."""
    seg = tl.program_id(0)
    offs_c = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    start = tl.load(offsets_ptr + seg)
    end = tl.load(offsets_ptr + seg + 1)
    acc = tl.zeros((BLOCK_C,), dtype=tl.float32)
    for first in range(start, end, BLOCK_E):
        offs_e = first + tl.arange(0, BLOCK_E)
        emask = offs_e < end
        rows = tl.load(rows_ptr + offs_e, mask=emask, other=0).to(tl.int64)
        w = tl.load(w_ptr + offs_e, mask=emask, other=0.0)
        tile = tl.load(g_ptr + rows[:, None] * C + offs_c[None, :], mask=emask[:, None] & cmask[None, :], other=0.0)
        acc += tl.sum(w[:, None] * tile.to(tl.float32), axis=0)
    tl.store(out_ptr + seg.to(tl.int64) * C + offs_c, acc, mask=cmask)


def gather_by_key(
    keys: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor, g: torch.Tensor, num_keys: int, *, poison: bool
) -> torch.Tensor:
    """Deterministic ``out.index_add_(0, keys, weights[:, None] * g[rows])``.

    Args:
        keys: (E,) int destination row of every entry, in [0, num_keys]; ``num_keys`` drops the entry.
        rows: (E,) int source row of ``g`` of every entry.
        weights: (E,) float32 weight of every entry.
        g: (M, C) source rows.
        num_keys: number of destination rows.
        poison: NaN-fill the output before the kernel writes it.

    Returns:
        (num_keys, C) float32.
    """
    channels = g.shape[1]
    sorted_keys, order = torch.sort(keys, stable=True)
    boundaries = torch.arange(num_keys + 1, device=keys.device, dtype=sorted_keys.dtype)
    offsets = torch.searchsorted(sorted_keys, boundaries).to(torch.int32)
    out = new_output((num_keys, channels), torch.float32, g.device, poison)
    if out.numel() == 0:
        return out
    block_c = min(triton.next_power_of_2(channels), 128)
    _segment_gather_kernel[(num_keys, triton.cdiv(channels, block_c))](
        out, g.contiguous(), rows[order].to(torch.int32), weights[order].contiguous(), offsets, channels,
        BLOCK_E=_BLOCK_E, BLOCK_C=block_c,
    )  # fmt: skip
    return out
