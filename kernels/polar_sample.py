"""Triton kernels of ``polar_sample``: projection, visibility mask, bilinear taps on channels-last
features and the weighted sum over cameras, fused; forward and backward.

Math and signatures are those of :func:`polarbev.reference.polar_sample`. One program owns
``BLOCK_P`` points of one batch element and all ``C`` channels, loops over the cameras, and keeps
everything per point in registers: no (B, N, P, C) intermediate exists in either direction.

- Forward: one writer per output row, no atomics.
- Backward: the gradients of the heights (through the perspective division) and of the camera
  weights are reduced in registers and written once. The feature gradient is scattered with
  float32 atomics (``_polar_sample_bwd_kernel``), or, in deterministic mode, each tap's
  (pixel, weight) pair is written (``_polar_sample_bwd_taps_kernel``) and
  :mod:`polarbev.kernels.segment_gather` sums them in a fixed order.

Kernels launch through ``triton.autotune`` (tuned per cameras, channels and dtypes);
``camera_weights=None`` reaches them as a ``None`` pointer, which ``triton.heuristics`` turns
into the constexpr ``HAS_WEIGHTS``.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch.library import wrap_triton

from ._common import new_output, tuning_configs
from .segment_gather import gather_by_key

# BLOCK_P points x BLOCK_C (= next power of two of C) channels per program; the tuner picks per
# (N, C, dtype). Candidates chosen from the compiled kernels' sm_90 register and spill counts: at C = 64
# they fit the register file without spilling (the backward holds g and four tap tiles at once, so
# it takes fewer points per warp than the forward). The last two forward candidates (fewer warps per
# program, so the whole-block test that skips an unseen camera is cheaper) were added with that skip;
# the tuner keeps them only where they are faster.
_FORWARD_CONFIGS = [
    triton.Config({"BLOCK_P": 32}, num_warps=4),
    triton.Config({"BLOCK_P": 16}, num_warps=2),
    triton.Config({"BLOCK_P": 64}, num_warps=4),
    triton.Config({"BLOCK_P": 128}, num_warps=8),
    triton.Config({"BLOCK_P": 16}, num_warps=1),
    triton.Config({"BLOCK_P": 32}, num_warps=2),
]
_BACKWARD_CONFIGS = [
    triton.Config({"BLOCK_P": 32}, num_warps=4),
    triton.Config({"BLOCK_P": 16}, num_warps=2),
    triton.Config({"BLOCK_P": 32}, num_warps=8),
    triton.Config({"BLOCK_P": 64}, num_warps=8),
]


@triton.jit
def _project(m_ptr, x, y, z, img_h, img_w, sx, sy, MIN_DEPTH: tl.constexpr):
    """Project points (x, y, z) [BLOCK_P] through one camera's 4x4 ``lidar2img`` at ``m_ptr``; points
    at depth <= ``MIN_DEPTH`` (metres) are invisible.

    Returns the visibility mask, the feature coordinates (fx, fy) (-2 where invisible) and their
    derivatives d fx / d z, d fy / d z (pixels of the feature map per metre).
    """
    # inductor passes Python floats to the kernels it compiles as float64 scalars: keep the maths float32
    img_h, img_w = tl.cast(img_h, tl.float32), tl.cast(img_w, tl.float32)
    sx, sy = tl.cast(sx, tl.float32), tl.cast(sy, tl.float32)
    ud = tl.load(m_ptr + 0).to(tl.float32) * x + tl.load(m_ptr + 1).to(tl.float32) * y
    ud += tl.load(m_ptr + 2).to(tl.float32) * z + tl.load(m_ptr + 3).to(tl.float32)
    vd = tl.load(m_ptr + 4).to(tl.float32) * x + tl.load(m_ptr + 5).to(tl.float32) * y
    vd += tl.load(m_ptr + 6).to(tl.float32) * z + tl.load(m_ptr + 7).to(tl.float32)
    m22 = tl.load(m_ptr + 10).to(tl.float32)
    d = tl.load(m_ptr + 8).to(tl.float32) * x + tl.load(m_ptr + 9).to(tl.float32) * y
    d += m22 * z + tl.load(m_ptr + 11).to(tl.float32)
    front = d > MIN_DEPTH
    safe_d = tl.where(front, d, 1.0)
    u = ud / safe_d
    v = vd / safe_d
    visible = front & (u > 0) & (u < img_w) & (v > 0) & (v < img_h)
    fx = tl.where(visible, u * sx - 0.5, -2.0)
    fy = tl.where(visible, v * sy - 0.5, -2.0)
    dfx_dz = tl.where(visible, (tl.load(m_ptr + 2).to(tl.float32) - u * m22) / safe_d * sx, 0.0)
    dfy_dz = tl.where(visible, (tl.load(m_ptr + 6).to(tl.float32) - v * m22) / safe_d * sy, 0.0)
    return visible, fx, fy, dfx_dz, dfy_dz


@triton.jit
def _any(mask):
    """Whether any element of the [BLOCK_P] mask is set (a scalar, for a branch taken by the whole program)."""
    return tl.max(mask.to(tl.int32), axis=0) > 0


@triton.jit
def _load_points(cells_ptr, z_ptr, b, offs_p, pmask, P):
    """(x, y, z) [BLOCK_P] float32 of the points ``offs_p`` of batch element ``b``."""
    x = tl.load(cells_ptr + 2 * offs_p, mask=pmask, other=0.0).to(tl.float32)
    y = tl.load(cells_ptr + 2 * offs_p + 1, mask=pmask, other=0.0).to(tl.float32)
    z = tl.load(z_ptr + b * P + offs_p, mask=pmask, other=0.0).to(tl.float32)
    return x, y, z


@triton.jit
def _camera_weight(cw_ptr, b, n, offs_p, visible, P, N, HAS_WEIGHTS: tl.constexpr):
    """[BLOCK_P] weight of camera ``n``: ``camera_weights[b, p, n]`` (or 1), zero where invisible."""
    if HAS_WEIGHTS:
        w = tl.load(cw_ptr + (b * P + offs_p) * N + n, mask=visible, other=0.0).to(tl.float32)
    else:
        w = tl.where(visible, 1.0, 0.0)
    return w


@triton.jit
def _tap_grid(fx, fy, visible, Hf, Wf):
    """Integer corner (x0, y0), fractions (ax, ay) and the in-map masks of the two columns and rows."""
    x0f = tl.floor(fx)
    y0f = tl.floor(fy)
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    ok_x0 = visible & (x0 >= 0)
    ok_x1 = visible & (x0 + 1 < Wf)
    ok_y0 = visible & (y0 >= 0)
    ok_y1 = visible & (y0 + 1 < Hf)
    return x0, y0, fx - x0f, fy - y0f, ok_x0, ok_x1, ok_y0, ok_y1


@triton.jit
def _load_tap(cam_ptr, iy, ix, ok, Wf, C, offs_c, cmask):
    """[BLOCK_P, BLOCK_C] float32 features of one camera at pixels (iy, ix), zero where not ``ok``."""
    ptrs = cam_ptr + ((iy * Wf + ix) * C)[:, None] + offs_c[None, :]
    # the feature maps (a few MB) are read again by neighbouring points: keep them in L2
    return tl.load(ptrs, mask=ok[:, None] & cmask[None, :], other=0.0, eviction_policy="evict_last").to(tl.float32)


@triton.jit
def _scatter_tap(
    gfeat_ptr, keys_ptr, tapw_ptr, cam, entry, iy, ix, ok, tap_w, g, pmask, Hf, Wf, C, num_pixels, offs_c, cmask,
    ATOMIC: tl.constexpr,
):  # fmt: skip
    """Route ``tap_w * g`` to feature pixel (iy, ix) of camera ``cam``.

    ATOMIC: float32 atomic add into ``gfeat`` (B*N*Hf*Wf, C). Otherwise: store the tap's flat pixel
    index (``num_pixels``, a sentinel, where not ``ok``) and its weight at ``entry`` for a later gather.
    """
    pixel = (cam * Hf + iy) * Wf + ix
    if ATOMIC:
        ptrs = gfeat_ptr + pixel.to(tl.int64)[:, None] * C + offs_c[None, :]
        tl.atomic_add(ptrs, tap_w[:, None] * g, mask=ok[:, None] & cmask[None, :], sem="relaxed")
    else:
        tl.store(keys_ptr + entry, tl.where(ok, pixel, num_pixels), mask=pmask)
        tl.store(tapw_ptr + entry, tl.where(ok, tap_w, 0.0), mask=pmask)


@triton.jit
def _mark_no_taps(keys_ptr, tapw_ptr, entry, pmask, num_pixels):
    """Deterministic mode, a camera no point of the block sees: its four tap entries get the sentinel
    pixel ``num_pixels`` and weight zero."""
    for tap in tl.static_range(4):
        tl.store(keys_ptr + entry + tap, tl.full(entry.shape, num_pixels, tl.int32), mask=pmask)
        tl.store(tapw_ptr + entry + tap, tl.zeros(entry.shape, tl.float32), mask=pmask)


_WEIGHTS = triton.heuristics({"HAS_WEIGHTS": lambda args: args["cw_ptr"] is not None})
"""``HAS_WEIGHTS``: whether camera weights were given (``cw_ptr`` is None without them)."""


@triton.autotune(configs=tuning_configs(_FORWARD_CONFIGS), key=["N", "C"])
@_WEIGHTS
@triton.jit
def _polar_sample_fwd_kernel(
    feat_ptr, l2i_ptr, cells_ptr, z_ptr, cw_ptr, out_ptr, P, N, Hf, Wf, C, img_h, img_w, sx, sy,
    MIN_DEPTH: tl.constexpr, HAS_WEIGHTS: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr,
):  # fmt: skip
    """out[b, p, :] = sum_n w[b, p, n] * mask * bilinear(features[b, n], fx, fy); grid (cdiv(P, BLOCK_P), B)."""
    b = tl.program_id(1)
    offs_p = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    pmask = offs_p < P
    offs_c = tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    x, y, z = _load_points(cells_ptr, z_ptr, b, offs_p, pmask, P)
    acc = tl.zeros((BLOCK_P, BLOCK_C), dtype=tl.float32)
    for n in range(N):
        cam = b * N + n
        visible, fx, fy, _, _ = _project(l2i_ptr + cam * 16, x, y, z, img_h, img_w, sx, sy, MIN_DEPTH)
        visible = visible & pmask
        if _any(visible):  # most cameras see none of a block's points: skip their taps
            w = _camera_weight(cw_ptr, b, n, offs_p, visible, P, N, HAS_WEIGHTS)
            x0, y0, ax, ay, ok_x0, ok_x1, ok_y0, ok_y1 = _tap_grid(fx, fy, visible, Hf, Wf)
            cam_ptr = feat_ptr + cam.to(tl.int64) * Hf * Wf * C
            acc += (w * (1 - ax) * (1 - ay))[:, None] * _load_tap(cam_ptr, y0, x0, ok_y0 & ok_x0, Wf, C, offs_c, cmask)
            acc += (w * ax * (1 - ay))[:, None] * _load_tap(cam_ptr, y0, x0 + 1, ok_y0 & ok_x1, Wf, C, offs_c, cmask)
            acc += (w * (1 - ax) * ay)[:, None] * _load_tap(cam_ptr, y0 + 1, x0, ok_y1 & ok_x0, Wf, C, offs_c, cmask)
            acc += (w * ax * ay)[:, None] * _load_tap(cam_ptr, y0 + 1, x0 + 1, ok_y1 & ok_x1, Wf, C, offs_c, cmask)
    rows = (b * P + offs_p).to(tl.int64)
    out_ptrs = out_ptr + rows[:, None] * C + offs_c[None, :]
    # the output is written once and not read here: stream it past L2
    tl.store(
        out_ptrs, acc.to(out_ptr.dtype.element_ty), mask=pmask[:, None] & cmask[None, :], eviction_policy="evict_first"
    )


@triton.jit
def _polar_sample_bwd_body(
    grad_ptr, feat_ptr, l2i_ptr, cells_ptr, z_ptr, cw_ptr, gfeat_ptr, gz_ptr, gcw_ptr, keys_ptr, tapw_ptr,
    P, N, Hf, Wf, C, num_pixels, img_h, img_w, sx, sy,
    MIN_DEPTH: tl.constexpr, HAS_WEIGHTS: tl.constexpr, ATOMIC: tl.constexpr, BLOCK_P: tl.constexpr,
    BLOCK_C: tl.constexpr,
):  # fmt: skip
    """Gradients of :func:`_polar_sample_fwd_kernel` for ``BLOCK_P`` points; grid (cdiv(P, BLOCK_P), B).

    Per camera: the four tap tiles give four dot products with the output gradient g [BLOCK_P, C],
    from which d out/d w (the bilinear sample . g) and d out/d z (the bilinear derivative along the
    projected motion of the point as z changes) follow without leaving registers. ATOMIC: the
    feature gradient is added into ``gfeat_ptr``; otherwise the taps go to ``keys_ptr``/``tapw_ptr``.
    """
    b = tl.program_id(1)
    offs_p = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    pmask = offs_p < P
    offs_c = tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    x, y, z = _load_points(cells_ptr, z_ptr, b, offs_p, pmask, P)
    rows = (b * P + offs_p).to(tl.int64)
    g = tl.load(grad_ptr + rows[:, None] * C + offs_c[None, :], mask=pmask[:, None] & cmask[None, :], other=0.0)
    g = g.to(tl.float32)
    grad_z = tl.zeros((BLOCK_P,), dtype=tl.float32)
    for n in range(N):
        cam = b * N + n
        visible, fx, fy, dfx_dz, dfy_dz = _project(l2i_ptr + cam * 16, x, y, z, img_h, img_w, sx, sy, MIN_DEPTH)
        visible = visible & pmask
        entry = ((cam * P).to(tl.int64) + offs_p) * 4
        sample_dot = tl.zeros((BLOCK_P,), dtype=tl.float32)
        if _any(visible):  # most cameras see none of a block's points: skip their taps
            w = _camera_weight(cw_ptr, b, n, offs_p, visible, P, N, HAS_WEIGHTS)
            x0, y0, ax, ay, ok_x0, ok_x1, ok_y0, ok_y1 = _tap_grid(fx, fy, visible, Hf, Wf)
            cam_ptr = feat_ptr + cam.to(tl.int64) * Hf * Wf * C
            ok00 = ok_y0 & ok_x0
            ok01 = ok_y0 & ok_x1
            ok10 = ok_y1 & ok_x0
            ok11 = ok_y1 & ok_x1
            d00 = tl.sum(_load_tap(cam_ptr, y0, x0, ok00, Wf, C, offs_c, cmask) * g, axis=1)
            d01 = tl.sum(_load_tap(cam_ptr, y0, x0 + 1, ok01, Wf, C, offs_c, cmask) * g, axis=1)
            d10 = tl.sum(_load_tap(cam_ptr, y0 + 1, x0, ok10, Wf, C, offs_c, cmask) * g, axis=1)
            d11 = tl.sum(_load_tap(cam_ptr, y0 + 1, x0 + 1, ok11, Wf, C, offs_c, cmask) * g, axis=1)
            w00 = (1 - ax) * (1 - ay)
            w01 = ax * (1 - ay)
            w10 = (1 - ax) * ay
            w11 = ax * ay
            sample_dot = tl.where(visible, w00 * d00 + w01 * d01 + w10 * d10 + w11 * d11, 0.0)
            d_dfx = (1 - ay) * (d01 - d00) + ay * (d11 - d10)
            d_dfy = (1 - ax) * (d10 - d00) + ax * (d11 - d01)
            grad_z += w * (d_dfx * dfx_dz + d_dfy * dfy_dz)
            # fmt: off
            _scatter_tap(gfeat_ptr, keys_ptr, tapw_ptr, cam, entry, y0, x0, ok00, w * w00, g, pmask,
                         Hf, Wf, C, num_pixels, offs_c, cmask, ATOMIC)
            _scatter_tap(gfeat_ptr, keys_ptr, tapw_ptr, cam, entry + 1, y0, x0 + 1, ok01, w * w01, g, pmask,
                         Hf, Wf, C, num_pixels, offs_c, cmask, ATOMIC)
            _scatter_tap(gfeat_ptr, keys_ptr, tapw_ptr, cam, entry + 2, y0 + 1, x0, ok10, w * w10, g, pmask,
                         Hf, Wf, C, num_pixels, offs_c, cmask, ATOMIC)
            _scatter_tap(gfeat_ptr, keys_ptr, tapw_ptr, cam, entry + 3, y0 + 1, x0 + 1, ok11, w * w11, g, pmask,
                         Hf, Wf, C, num_pixels, offs_c, cmask, ATOMIC)
            # fmt: on
        elif not ATOMIC:
            _mark_no_taps(keys_ptr, tapw_ptr, entry, pmask, num_pixels)
        if HAS_WEIGHTS:
            tl.store(gcw_ptr + rows * N + n, sample_dot.to(gcw_ptr.dtype.element_ty), mask=pmask)
    tl.store(gz_ptr + rows, grad_z.to(gz_ptr.dtype.element_ty), mask=pmask)


@triton.autotune(configs=tuning_configs(_BACKWARD_CONFIGS), key=["N", "C"], reset_to_zero=["gfeat_ptr"])
@_WEIGHTS
@triton.jit
def _polar_sample_bwd_kernel(
    grad_ptr, feat_ptr, l2i_ptr, cells_ptr, z_ptr, cw_ptr, gfeat_ptr, gz_ptr, gcw_ptr,
    P, N, Hf, Wf, C, img_h, img_w, sx, sy,
    MIN_DEPTH: tl.constexpr, HAS_WEIGHTS: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr,
):  # fmt: skip
    """Atomic backward: the feature gradient is added into ``gfeat`` (B*N*Hf*Wf, C) float32 zeros."""
    _polar_sample_bwd_body(
        grad_ptr, feat_ptr, l2i_ptr, cells_ptr, z_ptr, cw_ptr, gfeat_ptr, gz_ptr, gcw_ptr, None, None,
        P, N, Hf, Wf, C, 0, img_h, img_w, sx, sy, MIN_DEPTH, HAS_WEIGHTS, True, BLOCK_P, BLOCK_C,
    )  # fmt: skip


@triton.autotune(configs=tuning_configs(_BACKWARD_CONFIGS), key=["N", "C"])
@_WEIGHTS
@triton.jit
def _polar_sample_bwd_taps_kernel(
    grad_ptr, feat_ptr, l2i_ptr, cells_ptr, z_ptr, cw_ptr, gz_ptr, gcw_ptr, keys_ptr, tapw_ptr,
    P, N, Hf, Wf, C, num_pixels, img_h, img_w, sx, sy,
    MIN_DEPTH: tl.constexpr, HAS_WEIGHTS: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr,
):  # fmt: skip
    """Deterministic backward: each tap's flat feature pixel and weight go to ``keys``/``tapw``
    (B, N, P, 4), for :func:`polarbev.kernels.segment_gather.gather_by_key`."""
    _polar_sample_bwd_body(
        grad_ptr, feat_ptr, l2i_ptr, cells_ptr, z_ptr, cw_ptr, None, gz_ptr, gcw_ptr, keys_ptr, tapw_ptr,
        P, N, Hf, Wf, C, num_pixels, img_h, img_w, sx, sy, MIN_DEPTH, HAS_WEIGHTS, False, BLOCK_P, BLOCK_C,
    )  # fmt: skip


SampleInputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]
"""``polar_sample``'s tensors: features (B, N, Hf, Wf, C) channels-last in float32/float16/bfloat16,
lidar2img (B, N, 4, 4) BEV point -> (u d, v d, d, 1) in input pixels, cells (P, 2) metres,
heights (B, P) metres, camera_weights (B, P, N) or None."""


def _prepared(inputs: SampleInputs) -> SampleInputs:
    """The kernels' tensor inputs: contiguous, lidar2img and cells in float32."""
    features, lidar2img, cells, heights, camera_weights = inputs
    weights = None if camera_weights is None else camera_weights.contiguous()
    return (
        features.contiguous(),
        lidar2img.float().contiguous(),
        cells.float().contiguous(),
        heights.contiguous(),
        weights,
    )


def _geometry(features: torch.Tensor, image_size: tuple[int, int]) -> tuple[float, float, float, float]:
    """The kernels' ``img_h, img_w`` (input pixels) and ``sx, sy`` (feature pixels per input pixel)."""
    height, width = image_size
    return float(height), float(width), features.shape[3] / width, features.shape[2] / height


def _grid(points: int, batch: int):
    def grid(meta: dict) -> tuple[int, int]:
        return (triton.cdiv(points, meta["BLOCK_P"]), batch)

    return grid


def polar_sample_forward(
    inputs: SampleInputs, image_size: tuple[int, int], *, min_depth: float, poison: bool = False
) -> torch.Tensor:
    """Fused forward of ``polar_sample`` (arguments checked by the caller).

    Args:
        inputs: (features, lidar2img, cells, heights, camera_weights or None), see :data:`SampleInputs`.
        image_size: (H, W) input pixels.
        min_depth: points at depth <= this (metres) are invisible.
        poison: NaN-fill the output before the kernel writes it.

    Returns:
        (B, P, C) in the dtype of ``features``.
    """
    inputs = _prepared(inputs)
    features, cells = inputs[0], inputs[2]
    batch, cameras, feat_h, feat_w, channels = features.shape
    points = cells.shape[0]
    out = new_output((batch, points, channels), features.dtype, features.device, poison)
    if out.numel() > 0:
        wrap_triton(_polar_sample_fwd_kernel)[_grid(points, batch)](
            *inputs, out, points, cameras, feat_h, feat_w, channels, *_geometry(features, image_size),
            MIN_DEPTH=min_depth, BLOCK_C=triton.next_power_of_2(channels),
        )  # fmt: skip
    return out


def polar_sample_backward(
    grad_out: torch.Tensor,
    inputs: SampleInputs,
    image_size: tuple[int, int],
    *,
    min_depth: float,
    deterministic: bool,
    poison: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Gradients of :func:`polar_sample_forward` with respect to features, heights and camera weights.

    Args:
        grad_out: (B, P, C) gradient of the output; the other arguments as in the forward.
        deterministic: sum the feature gradient in a fixed order (no atomics) instead of scattering
            it with float32 atomics; costs a sort of the B*N*P*4 taps and a gather pass.
        poison: NaN-fill every buffer the kernels must write before they run.

    Returns:
        grad_features (B, N, Hf, Wf, C), grad_heights (B, P), grad_camera_weights (B, P, N) or None,
        each in the dtype of its input.
    """
    inputs = _prepared(inputs)
    features, _, cells, heights, weights = inputs
    batch, cameras, feat_h, feat_w, channels = features.shape
    points = cells.shape[0]
    device = features.device
    grad_z = new_output(tuple(heights.shape), heights.dtype, device, poison)
    grad_w = None if weights is None else new_output(tuple(weights.shape), weights.dtype, device, poison)
    grid = _grid(points, batch)
    tensors = (grad_out.contiguous(), *inputs)
    sizes = (points, cameras, feat_h, feat_w, channels)
    geometry = _geometry(features, image_size)
    constexprs = {"MIN_DEPTH": min_depth, "BLOCK_C": triton.next_power_of_2(channels)}
    if not deterministic:
        grad_feat = torch.zeros(features.shape, dtype=torch.float32, device=device)
        if grad_z.numel() > 0:
            _polar_sample_bwd_kernel[grid](*tensors, grad_feat, grad_z, grad_w, *sizes, *geometry, **constexprs)
        return grad_feat.to(features.dtype), grad_z, grad_w
    num_pixels = batch * cameras * feat_h * feat_w
    keys = new_output((batch, cameras, points, 4), torch.int32, device, poison=False)
    tap_w = new_output((batch, cameras, points, 4), torch.float32, device, poison)
    if grad_z.numel() > 0:
        _polar_sample_bwd_taps_kernel[grid](
            *tensors, grad_z, grad_w, keys, tap_w, *sizes, num_pixels, *geometry, **constexprs
        )  # fmt: skip
    entries = torch.arange(keys.numel(), device=device)
    rows = (entries // (cameras * points * 4)) * points + (entries // 4) % points
    grad_feat = gather_by_key(
        keys.reshape(-1), rows, tap_w.reshape(-1), grad_out.reshape(-1, channels), num_pixels, poison=poison
    )
    return grad_feat.view(features.shape).to(features.dtype), grad_z, grad_w
