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
from polarbev.errors import DatasetError, MissingInputError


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


DECODE_FLAGS: dict[int, int] = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
"""Decode reduction r -> ``cv2.imdecode`` flag: a JPEG decoded at 1/r scale by libjpeg's scaled IDCT
(other formats would be decoded at full size and then shrunk by OpenCV, so only JPEGs get r > 1)."""

_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""JPEG start-of-frame markers (SOF0..SOF15 less DHT, JPG and DAC): the segment holding the image size."""


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) pixels from the frame header of the JPEG file ``data``, None when ``data`` is
    not a JPEG or its frame header is not found (the caller then decodes it at full size)."""
    if data[:2] != b"\xff\xd8":
        return None
    position = 2
    while position + 9 <= len(data):
        if data[position] != 0xFF:
            return None
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte before a marker
            position += 1
        elif marker in _JPEG_FRAME_MARKERS:
            height = int.from_bytes(data[position + 5 : position + 7], "big")
            width = int.from_bytes(data[position + 7 : position + 9], "big")
            return width, height
        elif 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            position += 2
        else:
            position += 2 + int.from_bytes(data[position + 2 : position + 4], "big")
    return None


def reduction_for(width: int, height: int, resize: ResizeCrop) -> int:
    """The largest JPEG decode reduction r of :data:`DECODE_FLAGS` (1: none) for a ``width`` x
    ``height`` image resized as ``resize``: r divides both sides, so that the 1/r decode is exactly
    (width / r) x (height / r) with decoded pixel i covering full-size pixels [r i, r (i + 1)), and
    the decoded image is at least the resized size in both axes."""
    for factor in (8, 4, 2):
        if (
            width % factor == 0
            and height % factor == 0
            and width // factor >= resize.resized_width
            and height // factor >= resize.resized_height
        ):
            return factor
    return 1


JPEG_END = b"\xff\xd9"
"""The JPEG end-of-image marker; a file cut short lacks it (libjpeg then fills the missing rows with grey)."""

JPEG_TAIL = 1024
"""Bytes at the end of a JPEG file searched for :data:`JPEG_END` (room for padding after it)."""


def load_image(
    path: str | Path, image: ImageConfig, record_size: tuple[int, int] | None = None
) -> tuple[np.ndarray, ResizeCrop]:
    """Read an image file and make it a network input.

    Returns the image, uint8 (3, H, W) RGB (contiguous; the model normalises it, see
    :meth:`polarbev.PolarBEV.forward`), and the resize/crop applied (computed from the file's actual
    size). A JPEG is decoded at 1/2, 1/4 or 1/8 scale where :func:`reduction_for` allows, then
    resized to the resized size (``INTER_AREA`` when shrinking) and cropped: the same map from
    full-size pixel coordinates to input pixels as a full-size decode, so :func:`adjust_intrinsics`
    holds unchanged; the pixels differ from a full-size decode by under one level on average
    (0.2-0.6 measured, a few levels at the 99th percentile; tests/test_data_transforms.py).

    ``record_size`` (width, height) pixels is the size the image's calibration was made for (its
    ``sample_data`` record): a file of another size would be calibrated wrongly, so it is refused.

    Raises:
        MissingInputError: the file does not exist.
        DatasetError: the file is not a readable image, a JPEG without its end marker (cut short), or
            not of ``record_size``; the message names the file.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise MissingInputError(f"camera image {path} does not exist") from None
    except OSError as error:
        raise DatasetError(f"camera image {path} cannot be read: {error.strerror}") from None
    size = jpeg_size(data)
    if size is not None and JPEG_END not in data[-JPEG_TAIL:]:
        raise DatasetError(
            f"camera image {path} is a JPEG without its end-of-image marker ({len(data)} bytes): the file is cut short"
        )
    if size is not None and record_size is not None and size != tuple(record_size):
        raise _size_mismatch(path, size, record_size)
    factor = reduction_for(*size, resize_crop_for(*size, image)) if size is not None else 1
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), DECODE_FLAGS[factor]) if data else None
    if raw is not None and factor > 1 and raw.shape[:2] != (size[1] // factor, size[0] // factor):
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # e.g. an EXIF rotation: full size
        factor = 1
    if raw is None:
        raise DatasetError(f"camera image {path} is not a readable image ({len(data)} bytes)")
    actual = (raw.shape[1] * factor, raw.shape[0] * factor)
    if record_size is not None and actual != tuple(record_size):
        raise _size_mismatch(path, actual, record_size)
    resize = resize_crop_for(*actual, image)
    target = (resize.resized_width, resize.resized_height)
    if (raw.shape[1], raw.shape[0]) != target:
        interpolation = cv2.INTER_AREA if raw.shape[1] > resize.resized_width else cv2.INTER_LINEAR
        raw = cv2.resize(raw, target, interpolation=interpolation)
    return np.ascontiguousarray(raw[resize.crop_top :, :, ::-1].transpose(2, 0, 1)), resize


def _size_mismatch(path: str | Path, actual: tuple[int, int], record_size: tuple[int, int]) -> DatasetError:
    return DatasetError(
        f"camera image {path} is {actual[0]}x{actual[1]} pixels, but its sample_data record says "
        f"{record_size[0]}x{record_size[1]}; expected the size its calibration (camera_intrinsic) was made for"
    )


def lidar2img(intrinsics: np.ndarray, cam_from_bev: np.ndarray) -> np.ndarray:
    """(..., 4, 4) map of a homogeneous BEV-frame point to (u * d, v * d, d, 1): ``intrinsics`` (..., 3, 3)
    of the network input padded to 4 x 4, times ``cam_from_bev`` (..., 4, 4)."""
    intrinsics = np.asarray(intrinsics, np.float64)
    padded = np.broadcast_to(np.eye(4), (*intrinsics.shape[:-2], 4, 4)).copy()
    padded[..., :3, :3] = intrinsics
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


def pose_matrices(translations: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """(M, 4, 4) ``parent_from_child`` of M poses given as translations (M, 3) and quaternions (M, 4)
    (w, x, y, z)."""
    translations = np.asarray(translations, np.float64).reshape(-1, 3)
    matrices = np.zeros((len(translations), 4, 4))
    matrices[:, :3, :3] = quaternion_matrices(quaternions)
    matrices[:, :3, 3] = translations
    matrices[:, 3, 3] = 1.0
    return matrices


def rigid_inverse(matrices: np.ndarray) -> np.ndarray:
    """Inverses (..., 4, 4) of rigid transforms (..., 4, 4) ``[R t; 0 1]``: ``[R^T -R^T t; 0 1]``."""
    rotations_t = np.swapaxes(matrices[..., :3, :3], -1, -2)
    inverse = np.zeros_like(matrices)
    inverse[..., :3, :3] = rotations_t
    inverse[..., :3, 3] = -(rotations_t @ matrices[..., :3, 3:])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def pose_matrix(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(4, 4) ``parent_from_child`` of a pose given as translation (3,) and quaternion (w, x, y, z)."""
    return pose_matrices(translation, quaternion)[0]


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
