"""A small stand-in lidar sweep: ground rings plus points inside nearby objects.

It is not a ray caster; it exists so that the devkit's lidar code paths (``LidarPointCloud``,
``render_sample_data`` of LIDAR_TOP) work and ``num_lidar_pts`` means something. Files use
the nuScenes ``.pcd.bin`` layout: float32 rows (x, y, z, intensity, ring index) in the lidar frame.
"""

from __future__ import annotations

import numpy as np

RING_RADII = np.arange(2.5, 50.0, 1.5)
POINTS_PER_RING = 180
MAX_RANGE = 50.0


def lidar_sweep(
    rng: np.random.Generator,
    lidar_from_world: np.ndarray,
    centres: np.ndarray,
    yaws: np.ndarray,
    sizes: np.ndarray,
    annotated: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 5) float32 in the lidar frame and the number of points per object (K,).

    Args:
        lidar_from_world: (4, 4) pose of the world in the lidar frame.
        centres: (K, 3) world box centres; ``yaws`` (K,) radians; ``sizes`` (K, 3) (w, l, h) metres.
        annotated: (K,) which objects get points.
    """
    world_from_lidar = np.linalg.inv(lidar_from_world)
    lidar_position = world_from_lidar[:3, 3]
    angles = np.linspace(0, 2 * np.pi, POINTS_PER_RING, endpoint=False)
    radius, angle = np.meshgrid(RING_RADII, angles, indexing="ij")
    ground = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros_like(radius)], -1).reshape(-1, 3)
    ground[:, :2] += lidar_position[:2]
    chunks, counts = [ground], np.zeros(len(centres), np.int64)
    distance = np.linalg.norm(centres[:, :2] - lidar_position[:2], axis=1)
    for index in np.flatnonzero(annotated & (distance < MAX_RANGE)):
        width, length, height = sizes[index]
        count = int(np.clip(2000.0 * width * length / max(distance[index], 2.0) ** 2, 1, 300))
        local = rng.uniform(-0.5, 0.5, (count, 3)) * (length, width, height)
        cos, sin = np.cos(yaws[index]), np.sin(yaws[index])
        rotated = np.stack(
            [cos * local[:, 0] - sin * local[:, 1], sin * local[:, 0] + cos * local[:, 1], local[:, 2]], 1
        )
        chunks.append(rotated + centres[index])
        counts[index] = count
    world = np.concatenate(chunks)
    local_points = world @ lidar_from_world[:3, :3].T + lidar_from_world[:3, 3]
    intensity = rng.uniform(0, 100, (len(world), 1))
    ring = np.zeros((len(world), 1))
    return np.concatenate([local_points, intensity, ring], axis=1).astype(np.float32), counts
