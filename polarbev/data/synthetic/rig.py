"""The synthetic sensor rig: six nuScenes-like cameras and a roof lidar.

Frames follow nuScenes: the ego frame is x forward, y left, z up (metres); a camera frame
is x right, y down, z along the optical axis. Extrinsics are sensor-to-ego
(translation, rotation quaternion w, x, y, z), as in the ``calibrated_sensor`` table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_ROTATION = Quaternion(axis=(0.0, 0.0, 1.0), angle=-math.pi / 2)
"""Sensor-to-ego pose of the lidar; like nuScenes, its x axis points to the right of the car."""

LIDAR_PERIOD_US = 50_000
"""The lidar spins at 20 Hz; each camera fires when the sweep crosses its optical axis."""

# Camera axes expressed in the ego frame: camera x (right) -> ego -y, y (down) -> ego -z, z -> ego x.
_EGO_FROM_FORWARD_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig: where it sits on the car and how wide it sees.

    Attributes:
        channel: the nuScenes channel name.
        yaw_deg: heading of the optical axis in the ego frame (0 = forward, + = left).
        fov_deg: horizontal field of view.
        translation: position in the ego frame, metres.
        pitch_deg: downward tilt of the optical axis.
    """

    channel: str
    yaw_deg: float
    fov_deg: float
    translation: tuple[float, float, float]
    pitch_deg: float = 0.0

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """Pinhole intrinsics (3, 3) for a ``width`` x ``height`` image (principal point placed as in
        nuScenes: slightly right of centre and below the middle row)."""
        focal = (width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        return np.array([[focal, 0.0, 0.51 * width], [0.0, focal, 0.545 * height], [0.0, 0.0, 1.0]])

    def rotation(self) -> Quaternion:
        """Sensor-to-ego rotation."""
        yaw = Quaternion(axis=(0.0, 0.0, 1.0), angle=math.radians(self.yaw_deg))
        pitch = Quaternion(axis=(0.0, 1.0, 0.0), angle=math.radians(self.pitch_deg))
        return yaw * pitch * Quaternion(matrix=_EGO_FROM_FORWARD_CAMERA)

    def time_offset_us(self) -> int:
        """Trigger time relative to the lidar sweep start (the sample timestamp), microseconds."""
        turn = ((self.yaw_deg + 90.0) % 360.0) / 360.0
        return round(turn * LIDAR_PERIOD_US) - LIDAR_PERIOD_US // 2


RIG: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT_LEFT", 55.0, 70.0, (1.52, 0.49, 1.51), 0.5),
    CameraSpec("CAM_FRONT", 0.0, 65.0, (1.70, 0.0, 1.51), 0.5),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, 70.0, (1.55, -0.49, 1.52), 0.5),
    CameraSpec("CAM_BACK_LEFT", 110.0, 70.0, (1.03, 0.48, 1.56), 0.5),
    CameraSpec("CAM_BACK", 180.0, 110.0, (0.03, 0.0, 1.57), 1.0),
    CameraSpec("CAM_BACK_RIGHT", -110.0, 70.0, (1.04, -0.48, 1.57), 0.5),
)
"""The six cameras in :data:`polarbev.data.nuscenes_names.CAMERA_NAMES` order."""
