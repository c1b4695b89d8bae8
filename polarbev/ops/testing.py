"""Random inputs for testing and benchmarking the fused ops, hard cases included.

``polar_sample_case`` draws a camera rig, polar cells and heights such that the batch holds
points behind cameras, outside the image, exactly on the image border (where the strict mask
must say "invisible") and just inside it (where bilinear taps fall off the feature map). Away
from those deliberate points no projection lies within rounding distance of a place where
the sampled function or its height derivative jumps (the image border, integer feature
coordinates): there a float32 kernel and a float64 reference may rightly disagree.

``depth_splat_case`` draws frustum point cells with empty cells, cells of one point, one hot cell of
several kernel chunks and dropped points (-1), or, with ``rig=True``, the cells of a camera ring's
frustum on the polar grid.

``away_from_the_relu_kink`` keeps a ring convolution's ReLU decisions out of rounding's reach, so
that gradients through its ReLU can be compared across precisions.

``polar_sample_tolerances``, ``polar_to_cartesian_tolerances`` and ``ring_conv2d_tolerances`` give
each output of a kernel its elementwise bound against the float64 reference
(:mod:`polarbev.ops.tolerance`): the terms each element sums, counted per element, and their
magnitude, from the reference on the absolute values of the inputs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from polarbev import runtime
from polarbev.geometry import ring_rig_lidar2img
from polarbev.ops.tolerance import UNIT_ROUNDOFF, Tolerance, rounding_tolerance
from polarbev.reference.depth_splat import SplatIntervals, splat_intervals
from polarbev.reference.polar_sample import MIN_DEPTH, project_points, visibility_mask
from polarbev.reference.polar_sample import polar_sample as polar_sample_reference
from polarbev.reference.polar_to_cartesian import bilinear_taps
from polarbev.reference.polar_to_cartesian import polar_to_cartesian as polar_to_cartesian_reference
from polarbev.reference.ring_conv2d import ring_conv2d as ring_conv2d_reference


def fresh_generator() -> tuple[torch.Generator, int]:
    """A generator seeded from ``POLARBEV_TEST_SEED`` when set (to replay a failure), else at random; and its seed.

    Tests put the seed into their failure messages, so ``POLARBEV_TEST_SEED=<seed>`` replays a failing draw.
    """
    seed = runtime.test_seed()
    if seed is None:
        seed = int.from_bytes(os.urandom(4), "little")
    return torch.Generator().manual_seed(seed), seed


@dataclass
class PolarSampleCase:
    """Inputs of ``polar_sample``; tensors float32 unless ``features`` was asked in another dtype.

    features (B, N, Hf, Wf, C), lidar2img (B, N, 4, 4), cells (P, 2) metres, heights (B, P) metres,
    camera_weights (B, P, N) or None, image_size (H, W) pixels.
    """

    features: torch.Tensor
    lidar2img: torch.Tensor
    cells: torch.Tensor
    heights: torch.Tensor
    camera_weights: torch.Tensor | None
    image_size: tuple[int, int]

    def args(self) -> tuple:
        """Positional arguments of ``polar_sample`` (``image_size`` goes by keyword)."""
        return self.features, self.lidar2img, self.cells, self.heights, self.camera_weights

    def call(self, function: Callable) -> torch.Tensor:
        """``function`` (a ``polar_sample`` implementation) on this case."""
        return function(*self.args(), image_size=self.image_size)


def exact_front_camera(image_size: tuple[int, int]) -> torch.Tensor:
    """(4, 4) ``lidar2img`` of a camera at the origin looking along +x with a 90 degree field of view.

    Its entries are small integers, so for integer points with x = W / 2 the projection is exact
    in float32: ``u = W / 2 - y``, ``v = H / 2 - z``, ``depth = x``.
    """
    height, width = image_size
    focal = width / 2
    return torch.tensor(
        [[width / 2, -focal, 0, 0], [height / 2, 0, -focal, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.float32
    )


def border_points(image_size: tuple[int, int]) -> torch.Tensor:
    """(K, 3) points (x, y, z) whose projections by :func:`exact_front_camera` are exact hard cases."""
    height, width = image_size
    x = width / 2
    return torch.tensor(
        [
            [x, -x, 0],  # u = W: invisible
            [x, x, 0],  # u = 0: invisible
            [x, 0, -height / 2],  # v = H: invisible
            [x, 0, height / 2],  # v = 0: invisible
            [x, -x, height / 2],  # corner u = W, v = 0
            [x, x - 0.25, 0],  # u = 0.25: taps off the left edge of the feature map
            [x, -(x - 0.25), 0],  # u = W - 0.25: taps off the right edge
            [x, 0, height / 2 - 0.25],  # v = 0.25
            [x, 0, -(height / 2 - 0.25)],  # v = H - 0.25
            [-x, 0, 0],  # behind the camera
            [0, 3, 1],  # depth 0
        ],
        dtype=torch.float32,
    )


def _near_jump(case: PolarSampleCase, margin: float) -> torch.Tensor:
    """(B, P) bool: a projection within ``margin`` of the image border or of an integer feature coordinate."""
    height, width = case.image_size
    feat_h, feat_w = case.features.shape[2:4]
    u, v, depth = project_points(case.lidar2img.double(), case.cells.double(), case.heights.double())
    fx, fy = u * feat_w / width - 0.5, v * feat_h / height - 0.5
    near = torch.zeros_like(u, dtype=torch.bool)
    for coord, limit in ((u, width), (v, height)):
        near |= (coord.abs() < margin) | ((coord - limit).abs() < margin)
    for coord in (fx, fy):
        near |= (coord - coord.round()).abs() < margin
    return ((depth > MIN_DEPTH) & near).any(dim=1)


def polar_sample_case(
    batch: int,
    cameras: int,
    feature_size: tuple[int, int],
    channels: int,
    points: int,
    image_size: tuple[int, int],
    *,
    dtype: torch.dtype = torch.float32,
    weights: bool = True,
    hard_cases: bool = True,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> PolarSampleCase:
    """Draw a random ``polar_sample`` problem.

    Cameras: a level ring rig with random yaw per batch element; with ``hard_cases``, camera 0
    is :func:`exact_front_camera` and the first points are :func:`border_points`. Cells lie on
    a random polar layout out to 40 m; heights are uniform in [-3, 3] m.
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    rigs = [
        ring_rig_lidar2img(cameras, image_size, math.radians(80.0), first_yaw=float(torch.rand(1, generator=gen)) * 6)
        for _ in range(batch)
    ]
    lidar2img = torch.stack(rigs)
    radius = 0.5 + 39.5 * torch.rand(points, generator=gen)
    angle = 2 * math.pi * torch.rand(points, generator=gen)
    cells = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], dim=-1)
    heights = 6 * torch.rand(batch, points, generator=gen) - 3
    special = 0
    if hard_cases:
        lidar2img[:, 0] = exact_front_camera(image_size)
        fixed = border_points(image_size)[:points]
        special = fixed.shape[0]
        cells[:special] = fixed[:, :2]
        heights[:, :special] = fixed[:, 2]
    feat_h, feat_w = feature_size
    case = PolarSampleCase(
        features=torch.randn(batch, cameras, feat_h, feat_w, channels, generator=gen).to(dtype),
        lidar2img=lidar2img,
        cells=cells,
        heights=heights,
        camera_weights=torch.rand(batch, points, cameras, generator=gen) if weights else None,
        image_size=image_size,
    )
    for _ in range(20):
        redraw = _near_jump(case, margin=1e-3)
        redraw[:, :special] = False
        if not redraw.any():
            break
        case.heights[redraw] = 6 * torch.rand(int(redraw.sum()), generator=gen) - 3
    moved = {name: getattr(case, name) for name in ("features", "lidar2img", "cells", "heights", "camera_weights")}
    for name, tensor in moved.items():
        setattr(case, name, None if tensor is None else tensor.to(device))
    return case


def polar_to_cartesian_case(
    batch: int,
    channels: int,
    polar_size: tuple[int, int],
    output_size: tuple[int, int],
    *,
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """A random (B, C, A, R) polar map and (X, Y, 2) sample indices.

    Angular indices span [-2A, 2A) (several wraps, negatives included); radial ones [-2, R + 2)
    (beyond both clamps).
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    num_angular, num_radial = polar_size
    polar = torch.randn(batch, channels, num_angular, num_radial, generator=gen).to(dtype)
    angular = 4 * num_angular * torch.rand(*output_size, generator=gen) - 2 * num_angular
    radial = (num_radial + 4) * torch.rand(*output_size, generator=gen) - 2
    indices = torch.stack([angular, radial], dim=-1)
    return polar.to(device), indices.to(device)


@dataclass
class DepthSplatCase:
    """Inputs of ``depth_splat``: depth (B, N, D, Hf, Wf) and features (B, N, Hf, Wf, C) of one dtype,
    point_cells (B, N, D, Hf, Wf) int32 (-1: dropped), their intervals and the (A, R) grid."""

    depth: torch.Tensor
    features: torch.Tensor
    point_cells: torch.Tensor
    intervals: SplatIntervals
    grid_shape: tuple[int, int]

    def args(self) -> tuple:
        """Positional arguments of ``depth_splat``."""
        return self.depth, self.features, self.point_cells, self.intervals, self.grid_shape

    def call(self, function: Callable) -> torch.Tensor:
        """``function`` (a ``depth_splat`` implementation) on this case."""
        return function(*self.args())


def hard_point_cells(points: int, num_cells: int, dropped: float, generator: torch.Generator) -> torch.Tensor:
    """(points,) int64 cells of one sample's frustum points on a grid of ``num_cells`` (at least 4) cells.

    A quarter of the cells (at least one) get no point, an eighth (at least one) exactly one point;
    a fraction ``dropped`` of the points are -1; of the rest a fifth go to one hot cell (several
    chunks of any kernel block) and the others to the remaining cells with skewed odds, so that cell
    sizes range from one to many.
    """
    if num_cells < 4:
        raise ValueError(f"hard_point_cells needs at least 4 cells, got {num_cells}")
    cell_order = torch.randperm(num_cells, generator=generator)
    empty, single = max(1, num_cells // 4), max(1, num_cells // 8)
    singles, busy = cell_order[empty : empty + single], cell_order[empty + single :]
    cells = torch.full((points,), -1, dtype=torch.int64)
    point_order = torch.randperm(points, generator=generator)
    single = min(single, points)
    cells[point_order[:single]] = singles[:single]
    rest = point_order[single + int(dropped * points) :]
    hot = rest.numel() // 5
    cells[rest[:hot]] = busy[0]
    if rest.numel() > hot:
        odds = torch.rand(busy.numel(), generator=generator) ** 3 + 0.01
        cells[rest[hot:]] = busy[torch.multinomial(odds, rest.numel() - hot, replacement=True, generator=generator)]
    return cells


def rig_point_cells(
    batch: int,
    cameras: int,
    depth_bins: int,
    feature_size: tuple[int, int],
    grid_shape: tuple[int, int],
    *,
    max_radius: float = 50.0,
    depth_range: tuple[float, float] = (1.0, 50.0),
    height_range: tuple[float, float] = (-3.0, 5.0),
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """(B, N, D, Hf, Wf) int32 polar cells of a camera ring's frustum points: a realistic layout.

    Each sample's rig is :func:`polarbev.geometry.ring_rig_lidar2img` (images 8 times the feature
    size, random yaw); bin d of pixel (h, w) lies at depth ``linspace(*depth_range, D)[d]`` metres
    along the optical axis. The grid is (A, R) = angle in [0, 2 pi) x radius in [0, ``max_radius``)
    metres, cell ``a * R + r``; points beyond ``max_radius`` or outside ``height_range`` (metres) are -1.
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    feat_h, feat_w = feature_size
    num_angular, num_radial = grid_shape
    u = (torch.arange(feat_w, dtype=torch.float64) + 0.5) * 8
    v = (torch.arange(feat_h, dtype=torch.float64) + 0.5) * 8
    depth = torch.linspace(*depth_range, depth_bins, dtype=torch.float64).view(depth_bins, 1, 1)
    pixels = torch.stack(
        torch.broadcast_tensors(u.view(1, 1, -1) * depth, v.view(1, -1, 1) * depth, depth, torch.ones_like(depth)),
        dim=-1,
    )  # (D, Hf, Wf, 4): (u d, v d, d, 1)
    samples = []
    for _ in range(batch):
        yaw = 2 * math.pi * float(torch.rand(1, generator=gen))
        lidar2img = ring_rig_lidar2img(cameras, (feat_h * 8, feat_w * 8), first_yaw=yaw).double()
        points = torch.einsum("nij,dhwj->ndhwi", torch.linalg.inv(lidar2img), pixels)  # (N, D, Hf, Wf, 4)
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        angle = torch.remainder(torch.atan2(y, x), 2 * math.pi)
        a = torch.floor(angle / (2 * math.pi) * num_angular).long().clamp(0, num_angular - 1)
        r = torch.floor(torch.hypot(x, y) / max_radius * num_radial).long()
        inside = (r < num_radial) & (z >= height_range[0]) & (z <= height_range[1])
        samples.append(torch.where(inside, a * num_radial + r, -1))
    return torch.stack(samples).to(torch.int32)


def depth_splat_case(
    batch: int,
    cameras: int,
    depth_bins: int,
    feature_size: tuple[int, int],
    channels: int,
    grid_shape: tuple[int, int],
    *,
    dtype: torch.dtype = torch.float32,
    rig: bool = False,
    dropped: float = 0.3,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> DepthSplatCase:
    """Draw a random ``depth_splat`` problem: depth and features standard normal (in ``dtype``).

    Point cells per sample from :func:`hard_point_cells` (empty cells, cells of one point, a hot
    cell, a fraction ``dropped`` of -1) or, with ``rig``, :func:`rig_point_cells`. Pick odd sizes so
    that P = N*D*Hf*Wf is a multiple of no kernel block.
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    feat_h, feat_w = feature_size
    num_angular, num_radial = grid_shape
    if rig:
        point_cells = rig_point_cells(batch, cameras, depth_bins, feature_size, grid_shape, generator=gen)
    else:
        points = cameras * depth_bins * feat_h * feat_w
        cells = [hard_point_cells(points, num_angular * num_radial, dropped, gen) for _ in range(batch)]
        point_cells = torch.stack(cells).view(batch, cameras, depth_bins, feat_h, feat_w).to(torch.int32)
    depth = torch.randn(batch, cameras, depth_bins, feat_h, feat_w, generator=gen).to(dtype)
    features = torch.randn(batch, cameras, feat_h, feat_w, channels, generator=gen).to(dtype)
    point_cells = point_cells.to(device)
    return DepthSplatCase(
        depth=depth.to(device),
        features=features.to(device),
        point_cells=point_cells,
        intervals=splat_intervals(point_cells, num_angular * num_radial),
        grid_shape=(num_angular, num_radial),
    )


def away_from_the_relu_kink(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    residual: torch.Tensor,
    stride: int,
    circular: bool,
    margin: float = 1e-3,
) -> torch.Tensor:
    """``residual`` (B, C_out, A_out, R_out) moved by ``2 * margin`` where the pre-ReLU output of the
    ring convolution of these inputs, in float64, lies within ``margin`` of 0.

    A kernel and a float64 reference that disagree on the sign of an output send its gradient entry
    down one path and not the other, an O(1) difference. Away from the kink they agree on every
    ReLU decision. Pass the inputs already rounded to the kernel's dtype, so that the float64 check
    sees what the kernel sees; ``margin`` must exceed the kernel's accumulation error.
    """
    pre = ring_conv2d_reference(x.double(), weight.double(), bias.double(), stride=stride, circular=circular)
    near_zero = (pre + residual.double()).abs() < margin
    return torch.where(near_zero, residual + 2 * margin, residual)


def relative_error(out: torch.Tensor, ref: torch.Tensor) -> float:
    """‖out − ref‖ / ‖ref‖ in float64 (NaN anywhere in ``out`` gives NaN)."""
    out, ref = out.double().cpu(), ref.double().cpu()
    return float((out - ref).norm() / ref.norm().clamp_min(1e-300))


GEOMETRY_AMPLIFICATION = 2.0**10
"""G of the float32 projections and sample indices (floor ``G u_fp32 max|ref|``, see
:func:`polarbev.ops.tolerance.rounding_tolerance`). ``u = (u d) / d`` rounds ``u d`` (up to
(f + c_x) r ~ 530 px x r for points r metres out, at depths d >= r cos 40 deg) to about
3 x 530 / cos 40 deg ~ 2^11 u_fp32 pixels, 2^8 of a feature pixel at stride 8; a bilinear tap weight moves
by twice that. Measured: the float32 reference against float64 at the GPU tests' shapes (40 000
points, 28 x 60 features) stays within 112 u_fp32 max|ref| for every output of ``polar_sample``."""


def polar_sample_tap_counts(case: PolarSampleCase) -> torch.Tensor:
    """(B, N, Hf, Wf) float64: how many bilinear taps (of visible points, inside the feature map) reach
    each feature pixel, the number of terms the backward sums into that element of ``grad_features``."""
    batch, cameras, feat_h, feat_w, _ = case.features.shape
    height, width = case.image_size
    u, v, depth = project_points(case.lidar2img.double().cpu(), case.cells.double().cpu(), case.heights.double().cpu())
    visible = visibility_mask(u, v, depth, case.image_size)  # (B, N, P)
    fx, fy = u * feat_w / width - 0.5, v * feat_h / height - 0.5
    x0, y0 = torch.floor(fx).long(), torch.floor(fy).long()
    camera = torch.arange(batch * cameras).view(batch, cameras, 1).expand_as(x0)
    counts = torch.zeros(batch * cameras * feat_h * feat_w, dtype=torch.float64)
    for dy in (0, 1):
        for dx in (0, 1):
            x, y = x0 + dx, y0 + dy
            reach = visible & (x >= 0) & (x < feat_w) & (y >= 0) & (y < feat_h)
            pixel = (camera * feat_h + y) * feat_w + x
            counts += torch.bincount(pixel[reach], minlength=counts.numel()).double()
    return counts.view(batch, cameras, feat_h, feat_w)


def polar_sample_tolerances(
    case: PolarSampleCase, grad_out: torch.Tensor, expected: dict[str, torch.Tensor], roundings: int = 1
) -> dict[str, Tolerance]:
    """The elementwise bound of every output of :func:`polar_sample_outputs` (``expected``: the float64
    reference's) for a kernel that computes in float32 and rounds each output once into its dtype.

    Terms per element: ``out``, 4 taps of N cameras; ``grad_features``, its tap count
    (:func:`polar_sample_tap_counts`), each term ``w * tap weight * g`` added atomically in any order;
    ``grad_camera_weights``, 4 taps of C channels. Three roundings form a term. Magnitudes: the reference
    on |features| and |grad_out| (camera and tap weights are non-negative). ``grad_heights`` (through the
    perspective division) has no such magnitude: the floor alone. Floor: :data:`GEOMETRY_AMPLIFICATION`.
    """
    cameras, channels = case.features.shape[1], case.features.shape[4]
    absolute = replace(case, features=case.features.abs())
    magnitude = polar_sample_outputs(polar_sample_reference, absolute, grad_out.abs(), torch.float64)
    accumulated = {
        "out": (4 * cameras + 3, magnitude["out"]),
        "grad_features": (polar_sample_tap_counts(case).unsqueeze(-1) + 3, magnitude["grad_features"]),
        "grad_camera_weights": (4 * channels + 3, magnitude.get("grad_camera_weights")),
    }
    dtype_of = {"grad_heights": case.heights.dtype}
    if case.camera_weights is not None:
        dtype_of["grad_camera_weights"] = case.camera_weights.dtype
    return {
        key: rounding_tolerance(
            dtype_of.get(key, case.features.dtype),
            terms=accumulated.get(key, (0, 0.0))[0],
            magnitude=accumulated.get(key, (0, 0.0))[1],
            amplification=GEOMETRY_AMPLIFICATION,
            scale=float(value.abs().max()),
            roundings=roundings,
        )
        for key, value in expected.items()
    }


def polar_to_cartesian_tolerances(
    indices: torch.Tensor, polar: torch.Tensor, grad_out: torch.Tensor, expected: dict[str, torch.Tensor]
) -> dict[str, Tolerance]:
    """The elementwise bound of ``out`` and ``grad_polar`` of :func:`polar_to_cartesian_outputs`
    (``expected``: the float64 reference's) for a kernel computing in float32, one rounding per output.

    ``out`` sums 4 taps, ``grad_polar`` each polar cell's tap count over the Cartesian grid; three
    roundings form a term. The tap weights are exact (``a - floor(a)`` is exact in float32), so no
    floor beyond the terms' own magnitudes (the reference on |polar| and |grad_out|).
    """
    num_angular, num_radial = polar.shape[2:]
    a0, a1, r0, r1 = bilinear_taps(indices.double().cpu(), num_angular, num_radial)[:4]
    taps = torch.cat([(a * num_radial + r).flatten() for a in (a0, a1) for r in (r0, r1)])
    counts = torch.bincount(taps, minlength=num_angular * num_radial).double().view(num_angular, num_radial)
    magnitude = polar_to_cartesian_outputs(
        polar_to_cartesian_reference, polar.abs(), indices, grad_out.abs(), torch.float64
    )
    terms = {"out": 4 + 3, "grad_polar": counts + 3}
    return {key: rounding_tolerance(polar.dtype, terms=terms[key], magnitude=magnitude[key]) for key in expected}


def ring_conv2d_tolerances(
    inputs: dict[str, torch.Tensor | None],
    stride: int,
    circular: bool,
    grad_out: torch.Tensor | None = None,
    *,
    roundings: int = 1,
    input_roundoff: float = 0.0,
) -> dict[str, Tolerance]:
    """The elementwise bound of a ring convolution's output and, with ``grad_out``, of the gradient of
    each given input, against the float64 reference of the same rounded inputs.

    Args:
        inputs: {"x", "weight", "bias", "residual"}, the last two possibly None, all of one dtype.
        stride, circular: as in the convolution.
        grad_out: (B, C_out, A_out, R_out) gradient of the output, for the gradient bounds.
        roundings: how many times each output is rounded into the inputs' dtype.
        input_roundoff: the unit roundoff the multiplier rounds its float32 inputs to (TF32's), 0 for none.

    Terms: ``out`` C_in kh kw products plus bias and residual; ``grad_x`` C_out kh kw; ``grad_weight``
    and ``grad_bias`` B A_out R_out; ``grad_residual`` one; three float32 roundings each, two more
    input roundings per product where ``input_roundoff`` is set. Magnitudes: the reference (ReLU off,
    which only removes terms) on the absolute values of every input and of ``grad_out``.
    """
    given = {name: value for name, value in inputs.items() if value is not None}
    leaves = {name: value.detach().double().cpu().abs().requires_grad_() for name, value in given.items()}
    out = ring_conv2d_reference(
        leaves["x"], leaves["weight"], leaves.get("bias"), stride=stride, residual=leaves.get("residual"),
        relu=False, circular=circular,
    )  # fmt: skip
    magnitude = {"out": out.detach()}
    if grad_out is not None:
        grads = torch.autograd.grad(out, list(leaves.values()), grad_out.detach().double().cpu().abs())
        magnitude.update({f"grad_{name}": grad for name, grad in zip(leaves, grads, strict=True)})
    out_channels, in_channels, kernel_h, kernel_w = given["weight"].shape
    positions = out.shape[0] * out.shape[2] * out.shape[3]
    extra = 2 * input_roundoff / UNIT_ROUNDOFF[torch.float32]
    terms = {
        "out": in_channels * kernel_h * kernel_w * (1 + extra) + len(given) + 1,
        "grad_x": out_channels * kernel_h * kernel_w * (1 + extra) + 3,
        "grad_weight": positions * (1 + extra) + 3,
        "grad_bias": positions + 3,
        "grad_residual": 3,
    }
    dtype = given["x"].dtype
    return {
        key: rounding_tolerance(dtype, terms=terms[key], magnitude=value, roundings=roundings)
        for key, value in magnitude.items()
    }


def polar_sample_outputs(
    function, case: PolarSampleCase, grad_out: torch.Tensor, dtype: torch.dtype | None = None
) -> dict[str, torch.Tensor]:
    """Output and every input gradient of ``function`` (a ``polar_sample`` implementation) on ``case``.

    The differentiable inputs (features, heights, camera weights) are cast to ``dtype`` when given
    (float64 for a reference); ``grad_out`` (B, P, C) is the gradient of the output.

    Returns:
        {"out", "grad_features", "grad_heights", "grad_camera_weights" (when the case has weights)}.
    """

    def leaf(tensor: torch.Tensor) -> torch.Tensor:
        return (tensor if dtype is None else tensor.to(dtype)).detach().requires_grad_()

    features, heights = leaf(case.features), leaf(case.heights)
    weights = None if case.camera_weights is None else leaf(case.camera_weights)
    lidar2img, cells = (
        (case.lidar2img, case.cells) if dtype is None else (case.lidar2img.to(dtype), case.cells.to(dtype))
    )
    out = function(features, lidar2img, cells, heights, weights, image_size=case.image_size)
    out.backward(grad_out.to(out.dtype))
    result = {"out": out.detach(), "grad_features": features.grad, "grad_heights": heights.grad}
    if weights is not None:
        result["grad_camera_weights"] = weights.grad
    return result


def polar_to_cartesian_outputs(
    function, polar: torch.Tensor, indices: torch.Tensor, grad_out: torch.Tensor, dtype: torch.dtype | None = None
) -> dict[str, torch.Tensor]:
    """Output and polar gradient of ``function`` (a ``polar_to_cartesian`` implementation): {"out", "grad_polar"}."""
    leaf = (polar if dtype is None else polar.to(dtype)).detach().requires_grad_()
    out = function(leaf, indices if dtype is None else indices.to(dtype))
    out.backward(grad_out.to(out.dtype))
    return {"out": out.detach(), "grad_polar": leaf.grad}


def depth_splat_outputs(
    function, case: DepthSplatCase, grad_out: torch.Tensor, dtype: torch.dtype | None = None
) -> dict[str, torch.Tensor]:
    """Output and the depth and feature gradients of ``function`` (a ``depth_splat`` implementation)
    on ``case``, the differentiable inputs cast to ``dtype`` when given; ``grad_out`` (B, C, A, R).

    Returns:
        {"out", "grad_depth", "grad_features"}.
    """

    def leaf(tensor: torch.Tensor) -> torch.Tensor:
        return (tensor if dtype is None else tensor.to(dtype)).detach().requires_grad_()

    depth, features = leaf(case.depth), leaf(case.features)
    out = function(depth, features, case.point_cells, case.intervals, case.grid_shape)
    out.backward(grad_out.to(out.dtype))
    return {"out": out.detach(), "grad_depth": depth.grad, "grad_features": features.grad}


def check_deterministic_polar_sample(
    case: PolarSampleCase, grad_out: torch.Tensor, tolerance: float, seed: int
) -> None:
    """Assert that ``ops.polar_sample`` in deterministic mode repeats bit for bit and stays within
    ``tolerance`` (relative) of the atomic mode; leaves deterministic mode on (callers reset it)."""
    from polarbev import ops

    ops.set_deterministic(False)
    atomic = polar_sample_outputs(ops.polar_sample, case, grad_out)
    ops.set_deterministic(True)
    first = polar_sample_outputs(ops.polar_sample, case, grad_out)
    second = polar_sample_outputs(ops.polar_sample, case, grad_out)
    for key in first:
        assert torch.equal(first[key], second[key]), key
        assert relative_error(first[key], atomic[key]) <= tolerance, f"{key} seed={seed}"


BadCall = tuple[Callable[[Callable], object], str]
"""A call of an op implementation with one argument wrong, and the start of the error it must raise."""


def bad_polar_sample_calls(device: torch.device | str = "cpu") -> dict[str, BadCall]:
    """Every argument of ``polar_sample`` wrong in turn (B = 2, N = 3, P = 7, C = 6), with the expected message."""
    case = polar_sample_case(2, 3, (4, 5), 6, 7, (24, 40), hard_cases=False, device=device)

    def with_(**changes: object) -> Callable[[Callable], object]:
        return lambda function: replace(case, **changes).call(function)

    op = "polar_sample: "
    return {
        "features_4d": (with_(features=case.features[0]), op + "features must be (B, N, Hf, Wf, C), got (3, 4, 5, 6)"),
        "features_int": (with_(features=case.features.long()), op + "features must be floating point"),
        "lidar2img_cameras": (
            with_(lidar2img=case.lidar2img[:, :2]),
            op + "lidar2img must be (B, N, 4, 4) = (2, 3, 4, 4), got (2, 2, 4, 4)",
        ),
        "lidar2img_batch": (
            with_(lidar2img=case.lidar2img[:1]),
            op + "lidar2img must be (B, N, 4, 4) = (2, 3, 4, 4), got (1, 3, 4, 4)",
        ),
        "lidar2img_3x4": (
            with_(lidar2img=case.lidar2img[:, :, :3]),
            op + "lidar2img must be (B, N, 4, 4) = (2, 3, 4, 4), got (2, 3, 3, 4)",
        ),
        "cells_3": (with_(cells=torch.cat([case.cells, case.cells[:, :1]], 1)), op + "cells must be (P, 2) = (?, 2)"),
        "heights_batch": (with_(heights=case.heights[:1]), op + "heights must be (B, P) = (2, 7), got (1, 7)"),
        "heights_points": (with_(heights=case.heights[:, :6]), op + "heights must be (B, P) = (2, 7), got (2, 6)"),
        "heights_int": (with_(heights=case.heights.long()), op + "heights must be floating point"),
        "camera_weights_cameras": (
            with_(camera_weights=case.camera_weights[..., :2]),
            op + "camera_weights must be (B, P, N) = (2, 7, 3), got (2, 7, 2)",
        ),
        "camera_weights_2d": (
            with_(camera_weights=case.camera_weights[..., 0]),
            op + "camera_weights must be (B, P, N) = (2, 7, 3), got (2, 7)",
        ),
        "cells_device": (with_(cells=torch.empty(7, 2, device="meta")), op + "cells must be on features's device"),
        "image_size_one": (with_(image_size=(24,)), op + "image_size must be (H, W), two positive integers"),
        "image_size_zero": (with_(image_size=(0, 40)), op + "image_size must be (H, W), two positive integers"),
    }


def bad_polar_to_cartesian_calls(device: torch.device | str = "cpu") -> dict[str, BadCall]:
    """Every argument of ``polar_to_cartesian`` wrong in turn, with the expected message."""
    polar, indices = polar_to_cartesian_case(2, 3, (8, 5), (6, 4), device=device)

    def call(polar: torch.Tensor, indices: torch.Tensor) -> Callable[[Callable], object]:
        return lambda function: function(polar, indices)

    op = "polar_to_cartesian: "
    return {
        "polar_3d": (call(polar[0], indices), op + "polar must be (B, C, D_ang, D_rad), got (3, 8, 5)"),
        "polar_int": (call(polar.long(), indices), op + "polar must be floating point"),
        "indices_3": (call(polar, torch.cat([indices, indices[..., :1]], -1)), op + "sample_indices must be (X, Y, 2)"),
        "indices_2d": (call(polar, indices[0]), op + "sample_indices must be (X, Y, 2) = (?, ?, 2), got (4, 2)"),
        "indices_device": (call(polar, indices.to("meta")), op + "sample_indices must be on polar's device"),
    }


def bad_depth_splat_calls(device: torch.device | str = "cpu") -> dict[str, BadCall]:
    """Every argument of ``depth_splat`` wrong in turn (B = 2, N = 3, D = 5, Hf = 4, Wf = 6, C = 7,
    (A, R) = (5, 4)), with the expected message."""
    case = depth_splat_case(2, 3, 5, (4, 6), 7, (5, 4), device=device)
    order, cell_starts = case.intervals

    def with_(**changes: object) -> Callable[[Callable], object]:
        return lambda function: replace(case, **changes).call(function)

    op = "depth_splat: "
    return {
        "depth_4d": (with_(depth=case.depth[0]), op + "depth must be (B, N, D, Hf, Wf), got (3, 5, 4, 6)"),
        "depth_int": (with_(depth=case.depth.long()), op + "depth must be floating point"),
        "features_size": (
            with_(features=case.features[:, :, :3]),
            op + "features must be (B, N, Hf, Wf, C) = (2, 3, 4, 6, ?), got (2, 3, 3, 6, 7)",
        ),
        "features_cameras": (
            with_(features=case.features[:, :2]),
            op + "features must be (B, N, Hf, Wf, C) = (2, 3, 4, 6, ?), got (2, 2, 4, 6, 7)",
        ),
        "features_dtype": (
            with_(features=case.features.half()),
            op + "features must have depth's dtype torch.float32, got torch.float16",
        ),
        "point_cells_int64": (with_(point_cells=case.point_cells.long()), op + "point_cells must be int32"),
        "point_cells_bins": (
            with_(point_cells=case.point_cells[:, :, :4]),
            op + "point_cells must be (B, N, D, Hf, Wf) = (2, 3, 5, 4, 6), got (2, 3, 4, 4, 6)",
        ),
        "grid_shape_one": (with_(grid_shape=(5,)), op + "grid_shape must be (A, R), two positive integers"),
        "grid_shape_zero": (with_(grid_shape=(0, 4)), op + "grid_shape must be (A, R), two positive integers"),
        "intervals_tensor": (
            with_(intervals=order),
            op + "intervals must be SplatIntervals(order, cell_starts) from splat_intervals",
        ),
        "order_length": (
            with_(intervals=SplatIntervals(order[:-1], cell_starts)),
            op + "intervals.order must be (B*N*D*Hf*Wf) = (720), got (719,)",
        ),
        "order_int64": (
            with_(intervals=SplatIntervals(order.long(), cell_starts)),
            op + "intervals.order must be int32",
        ),
        "cell_starts_grid": (
            with_(intervals=splat_intervals(case.point_cells, 19)),
            op + "intervals.cell_starts must be (B*A*R + 1) = (41), got (39,)",
        ),
        "point_cells_device": (
            with_(point_cells=case.point_cells.to("meta")),
            op + "point_cells must be on depth's device",
        ),
    }
