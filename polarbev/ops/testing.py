"""Random inputs for testing and benchmarking the fused ops, hard cases included.

``polar_sample_case`` draws a camera rig, polar cells and heights such that the batch holds
points behind cameras, outside the image, exactly on the image border (where the strict mask
must say "invisible") and just inside it (where bilinear taps fall off the feature map). Away
from those deliberate points no projection lies within rounding distance of a place where
the sampled function or its height derivative jumps (the image border, integer feature
coordinates): there a float32 kernel and a float64 reference may rightly disagree.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from polarbev import runtime
from polarbev.geometry import ring_rig_lidar2img
from polarbev.reference.polar_sample import MIN_DEPTH, project_points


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


def relative_error(out: torch.Tensor, ref: torch.Tensor) -> float:
    """‖out − ref‖ / ‖ref‖ in float64 (NaN anywhere in ``out`` gives NaN)."""
    out, ref = out.double().cpu(), ref.double().cpu()
    return float((out - ref).norm() / ref.norm().clamp_min(1e-300))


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
