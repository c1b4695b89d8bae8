"""Image preparation and camera geometry for the network input (SPEC section 1).

Pixel coordinates are continuous with pixel edges at integers, so resizing by ``s`` maps
u -> s * u and the intrinsics follow as fx, fy, cx, cy * s, then cy -= crop_top.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pyquaternion import Quaternion

from polarbev.config import ImageConfig


@dataclass(frozen=True)
class ResizeCrop:
    """Resize of a raw image to ``resized_width`` x ``resized_height`` (factor ``scale``), then the top
    ``crop_top`` rows removed."""

    scale: float
    resized_width: int
    resized_height: int
    crop_top: int


def resize_crop_for(actual_width: int, actual_height: int, image: ImageConfig) -> ResizeCrop:
    """The resize/crop taking a raw ``actual_width`` x ``actual_height`` image to ``image``'s input size.

    The scale is set by the width (``image.width / actual_width``); the height is cropped from the top.
    ``ValueError`` when the resized image is shorter than the input.
    """
    scale = image.width / actual_width
    resized_height = round(actual_height * scale)
    crop_top = resized_height - image.height
    if crop_top < 0:
        raise ValueError(
            f"a {actual_width}x{actual_height} image resized to width {image.width} is {resized_height} rows high, "
            f"fewer than the {image.height} rows of the network input"
        )
    return ResizeCrop(scale, image.width, resized_height, crop_top)


def adjust_intrinsics(intrinsics: np.ndarray, resize: ResizeCrop) -> np.ndarray:
    """Intrinsics (3, 3) of the raw image -> intrinsics (3, 3) of the resized and cropped image."""
    adjusted = np.array(intrinsics, dtype=np.float64, copy=True)
    adjusted[:2] *= resize.scale
    adjusted[1, 2] -= resize.crop_top
    return adjusted


def load_image(path: str | Path, image: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """Read an image file and make it a network input.

    Returns the ImageNet-normalised image, float32 (3, H, W) RGB, and the resize/crop applied
    (computed from the file's actual size). ``FileNotFoundError`` names a missing or unreadable file.
    """
    raw = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if raw is None:
        reason = "does not exist" if not Path(path).exists() else "is not a readable image"
        raise FileNotFoundError(f"camera image {path} {reason}")
    resize = resize_crop_for(raw.shape[1], raw.shape[0], image)
    interpolation = cv2.INTER_AREA if resize.scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(raw, (resize.resized_width, resize.resized_height), interpolation=interpolation)
    rgb = resized[resize.crop_top :, :, ::-1].astype(np.float32) / 255.0
    normalised = (rgb - np.asarray(image.mean, np.float32)) / np.asarray(image.std, np.float32)
    return np.ascontiguousarray(normalised.transpose(2, 0, 1)), resize


def lidar2img(intrinsics: np.ndarray, cam_from_bev: np.ndarray) -> np.ndarray:
    """(4, 4) map of a homogeneous BEV-frame point to (u * d, v * d, d, 1): ``intrinsics`` (3, 3) of the
    network input padded to 4 x 4, times ``cam_from_bev`` (4, 4)."""
    padded = np.eye(4)
    padded[:3, :3] = intrinsics
    return padded @ cam_from_bev


def quaternion_matrices(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices (M, 3, 3) of unit quaternions (M, 4) given as (w, x, y, z)."""
    q = np.asarray(quaternions, np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def pose_matrix(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(4, 4) ``parent_from_child`` of a pose given as translation (3,) and quaternion (w, x, y, z)."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrices(np.asarray(quaternion))[0]
    matrix[:3, 3] = translation
    return matrix


def flat_pose_matrix(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(4, 4) ``world_from_bev``: the pose reduced to its translation and yaw (the BEV frame).

    The yaw is pyquaternion's ``yaw_pitch_roll[0]``, the convention of the devkit's
    ``use_flat_vehicle_coordinates`` and of FIERY; for ego poses (pitch and roll of a degree or two)
    it differs from the heading of the ego x axis by a few thousandths of a degree.
    """
    yaw = Quaternion(np.asarray(quaternion, np.float64)).yaw_pitch_roll[0]
    matrix = np.eye(4)
    matrix[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    matrix[:3, 3] = translation
    return matrix


FOOTPRINT_SIGNS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)
"""(length, width) half-extent signs of a box footprint's corners, in order around the box:
front-left, rear-left, rear-right, front-right."""


def footprint_corners(centres: np.ndarray, lengths_widths: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """Footprint corners (M, 4, 2) of boxes with ground centres (M, 2), (length, width) (M, 2) and
    yaws (M,) radians; the length runs along the heading. Units follow the inputs."""
    centres = np.asarray(centres, np.float64).reshape(-1, 2)
    local = FOOTPRINT_SIGNS[None] * np.asarray(lengths_widths, np.float64).reshape(-1, 1, 2) / 2
    yaws = np.asarray(yaws, np.float64).reshape(-1, 1)
    cos, sin = np.cos(yaws), np.sin(yaws)
    x = centres[:, None, 0] + cos * local[..., 0] - sin * local[..., 1]
    y = centres[:, None, 1] + sin * local[..., 0] + cos * local[..., 1]
    return np.stack([x, y], -1)
