"""Grid geometry: where the query cells are, and how the Cartesian grid reads the polar one.

Conventions (BEV frame, metres): x forward, y left, z up. Polar bin centres are
``rho_r = (r + 0.5) * R_max / D_rad`` and ``phi_a = -pi + (a + 0.5) * 2 pi / D_ang`` with
``phi = atan2(y, x)``. Flattened cell index ``p = a * D_rad + r`` (row-major over the
(D_ang, D_rad) map), so a (B, P, C) tensor reshapes to (B, D_ang, D_rad, C).
"""

from __future__ import annotations

import math

import torch

from polarbev.config import BEVGridConfig, PolarBEVConfig


def cartesian_cell_centres(bev: BEVGridConfig, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Centres of the Cartesian cells, shape (X, Y, 2) as (x, y) metres."""
    num_x, num_y = bev.shape
    xs = bev.x_range[0] + (torch.arange(num_x, dtype=torch.float64) + 0.5) * bev.resolution
    ys = bev.y_range[0] + (torch.arange(num_y, dtype=torch.float64) + 0.5) * bev.resolution
    grid_x, grid_y = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([grid_x, grid_y], dim=-1).to(dtype)


def polar_bin_centres(
    num_angular: int, num_radial: int, max_radius: float, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Angles (D_ang,) in radians and radii (D_rad,) in metres of the polar bin centres."""
    angles = -math.pi + (torch.arange(num_angular, dtype=torch.float64) + 0.5) * (2 * math.pi / num_angular)
    radii = (torch.arange(num_radial, dtype=torch.float64) + 0.5) * (max_radius / num_radial)
    return angles.to(dtype), radii.to(dtype)


def polar_cell_centres(
    num_angular: int, num_radial: int, max_radius: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Centres of the polar cells in the BEV plane, shape (D_ang * D_rad, 2) as (x, y) metres."""
    angles, radii = polar_bin_centres(num_angular, num_radial, max_radius, torch.float64)
    x = radii[None, :] * torch.cos(angles)[:, None]
    y = radii[None, :] * torch.sin(angles)[:, None]
    return torch.stack([x, y], dim=-1).reshape(-1, 2).to(dtype)


def query_cell_centres(config: PolarBEVConfig, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The (x, y) metres of every query cell, shape (P, 2), P = prod(config.query_shape)."""
    if config.grid.kind == "rectangular":
        return cartesian_cell_centres(config.bev, dtype).reshape(-1, 2)
    return polar_cell_centres(config.grid.num_angular, config.grid.num_radial, config.max_radius, dtype)


def cartesian_to_polar_indices(
    bev: BEVGridConfig, num_angular: int, num_radial: int, max_radius: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Fractional polar indices of every Cartesian cell centre, shape (X, Y, 2).

    Channel 0 is the angular index ``(phi + pi) / (2 pi) * D_ang - 0.5`` (in [-0.5, D_ang - 0.5),
    read modulo D_ang), channel 1 the radial index ``rho / R_max * D_rad - 0.5``. Integer values
    land exactly on bin centres; this is the ``sample_indices`` argument of
    :func:`polarbev.ops.polar_to_cartesian`.
    """
    centres = cartesian_cell_centres(bev, torch.float64)
    rho = torch.linalg.vector_norm(centres, dim=-1)
    phi = torch.atan2(centres[..., 1], centres[..., 0])
    angular = (phi + math.pi) / (2 * math.pi) * num_angular - 0.5
    radial = rho / max_radius * num_radial - 0.5
    return torch.stack([angular, radial], dim=-1).to(dtype)


def camera_from_bev(yaw: float, position: tuple[float, float, float] = (0.0, 0.0, 1.5)) -> torch.Tensor:
    """(4, 4) float64 rigid transform BEV frame -> camera frame (x right, y down, z forward) of a
    level camera at ``position`` metres whose optical axis points at ``yaw`` radians from +x."""
    cos, sin = math.cos(yaw), math.sin(yaw)
    forward = torch.tensor([cos, sin, 0.0], dtype=torch.float64)
    right = torch.tensor([sin, -cos, 0.0], dtype=torch.float64)
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    rotation = torch.stack([right, down, forward])  # rows: camera axes in BEV coordinates
    transform = torch.eye(4, dtype=torch.float64)
    transform[:3, :3] = rotation
    transform[:3, 3] = -rotation @ torch.tensor(position, dtype=torch.float64)
    return transform


def pinhole_intrinsics(image_size: tuple[int, int], horizontal_fov: float) -> torch.Tensor:
    """(4, 4) float64 intrinsics (3x3 in the top-left) of a centred pinhole camera.

    ``image_size`` is (H, W) pixels, ``horizontal_fov`` radians; square pixels.
    """
    height, width = image_size
    focal = (width / 2) / math.tan(horizontal_fov / 2)
    intrinsics = torch.eye(4, dtype=torch.float64)
    intrinsics[0, 0] = intrinsics[1, 1] = focal
    intrinsics[0, 2], intrinsics[1, 2] = width / 2, height / 2
    return intrinsics


def ring_rig_lidar2img(
    num_cameras: int,
    image_size: tuple[int, int],
    horizontal_fov: float = math.radians(70.0),
    height: float = 1.5,
    first_yaw: float = 0.0,
) -> torch.Tensor:
    """(num_cameras, 4, 4) float32 ``lidar2img`` of level cameras spread evenly in yaw around the
    ego origin at ``height`` metres: a stand-in rig for benchmarks, tests and examples."""
    intrinsics = pinhole_intrinsics(image_size, horizontal_fov)
    matrices = [
        intrinsics @ camera_from_bev(first_yaw + 2 * math.pi * index / num_cameras, (0.0, 0.0, height))
        for index in range(num_cameras)
    ]
    return torch.stack(matrices).float()


PROJECTION_FAULTS = (
    "non-finite entries",
    "a zero depth row (lidar2img[2, :3] = 0: every point at the same depth)",
    "a singular 3x3 block (lidar2img[:3, :3] cannot separate points)",
)
"""What :func:`projection_faults` reports, in the order of its last axis."""

ZERO_DEPTH_ROW = 1e-6
"""A depth row ``lidar2img[2, :3]`` whose entries are all at most this (per metre) counts as zero."""

SINGULAR_RATIO = 1e-5
"""A 3x3 block with ``|det| <= SINGULAR_RATIO * (product of its row norms)`` counts as singular.
The ratio is at most 1 (Hadamard) and free of scale; a pinhole ``K @ [R | t]`` has
``fx / hypot(fx, cx) * fy / hypot(fy, cy)``, about 0.3 or more for any real camera."""


def projection_faults(lidar2img: torch.Tensor) -> torch.Tensor:
    """Which ``lidar2img`` matrices (..., 4, 4) cannot project BEV points into an image: (..., 3) bool.

    The last axis follows :data:`PROJECTION_FAULTS`: non-finite entries; a zero depth row (the depth
    does not vary with the point, so every point lies at one depth: none visible when it is 0);
    a singular 3x3 block (distinct points land on one pixel). Only rows 0-2 project (row 3 is
    unused), and a matrix shows at most one fault: the first that applies. Elementwise work only,
    on the tensor's device; nothing is read back.
    """
    block = lidar2img[..., :3, :3].to(torch.promote_types(lidar2img.dtype, torch.float32))
    finite = torch.isfinite(lidar2img).flatten(-2).all(-1)
    zero_depth = finite & (block[..., 2, :].abs().amax(-1) <= ZERO_DEPTH_ROW)
    det = (block[..., 0, :] * torch.linalg.cross(block[..., 1, :], block[..., 2, :], dim=-1)).sum(-1)
    bound = block.norm(dim=-1).prod(-1)
    singular = finite & ~zero_depth & ~(det.abs() > SINGULAR_RATIO * bound)
    return torch.stack([~finite, zero_depth, singular], dim=-1)


def describe_projection_faults(faults: torch.Tensor) -> list[tuple[str, list[list[int]]]]:
    """``(fault, indices)`` for each fault of :func:`projection_faults`'s output present in ``faults``:
    the indices (over its leading axes) of the matrices that have it. Reads the tensor back."""
    return [
        (name, faults[..., index].nonzero().tolist())
        for index, name in enumerate(PROJECTION_FAULTS)
        if bool(faults[..., index].any())
    ]
