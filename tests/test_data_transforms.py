"""Image resize/crop, intrinsics, lidar2img and pose helpers (SPEC section 1), and the synthetic rig."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pyquaternion import Quaternion

from polarbev.config import CAMERA_NAMES, IMAGE_448x960, ImageConfig
from polarbev.data.synthetic import write_synthetic_dataset
from polarbev.data.synthetic.rig import RIG
from polarbev.data.transforms import (
    ResizeCrop,
    adjust_intrinsics,
    flat_pose_matrix,
    jpeg_size,
    lidar2img,
    load_image,
    pose_matrix,
    quaternion_matrices,
    reduction_for,
    resize_crop_for,
)
from polarbev.errors import DatasetError


@pytest.mark.parametrize(
    ("actual", "image", "expected"),
    [
        ((1600, 900), ImageConfig(), (0.3, 270, 46)),
        ((1600, 900), IMAGE_448x960, (0.6, 540, 92)),
        ((400, 225), ImageConfig(), (1.2, 270, 46)),
        ((400, 225), ImageConfig(height=64, width=128), (0.32, 72, 8)),
    ],
)
def test_resize_crop_uses_the_actual_image_size(actual, image, expected) -> None:
    resize = resize_crop_for(*actual, image)
    assert (resize.scale, resize.resized_height, resize.crop_top) == pytest.approx(expected)
    assert resize.resized_width == image.width


def test_too_short_images_are_rejected() -> None:
    with pytest.raises(ValueError, match="400x150 image"):
        resize_crop_for(400, 150, ImageConfig())


def test_intrinsics_follow_the_resize_and_crop() -> None:
    K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    adjusted = adjust_intrinsics(K, resize_crop_for(1600, 900, ImageConfig()))
    expected = np.array([[379.92, 0.0, 244.89], [0.0, 379.92, 147.45 - 46], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(adjusted, expected, rtol=0, atol=1e-9)
    assert K[0, 0] == 1266.4, "the input must not be modified"


def test_lidar2img_maps_to_pixels_times_depth() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0.0, 240.0], [0.0, 310.0, 100.0], [0.0, 0.0, 1.0]])
    cam_from_bev = pose_matrix(rng.normal(size=3), Quaternion(rng.normal(size=4)).normalised.elements)
    matrix = lidar2img(K, cam_from_bev)
    points = np.concatenate([rng.normal(size=(10, 3)) * 10, np.ones((10, 1))], axis=1)
    camera = points @ cam_from_bev.T
    projected = points @ matrix.T
    np.testing.assert_allclose(projected[:, 2], camera[:, 2])
    np.testing.assert_allclose(projected[:, :2] / projected[:, 2:3], (camera[:, :3] @ K.T)[:, :2] / camera[:, 2:3])
    np.testing.assert_allclose(projected[:, 3], 1.0)


def test_quaternions_and_flat_poses_agree_with_pyquaternion() -> None:
    rng = np.random.default_rng(1)
    quaternions = [Quaternion(rng.normal(size=4)).normalised for _ in range(8)]
    matrices = quaternion_matrices(np.array([q.elements for q in quaternions]))
    for q, matrix in zip(quaternions, matrices, strict=True):
        np.testing.assert_allclose(matrix, q.rotation_matrix, atol=1e-12)
        flat = flat_pose_matrix(np.array([1.0, 2.0, 3.0]), q.elements)
        yaw = q.yaw_pitch_roll[0]
        np.testing.assert_allclose(flat[:3, :3], Quaternion(axis=(0, 0, 1), angle=yaw).rotation_matrix, atol=1e-12)
        np.testing.assert_allclose(flat[:3, 3], [1.0, 2.0, 3.0])


def test_load_image_gives_uint8_rgb_and_names_missing_files(tmp_path) -> None:
    bgr = np.zeros((225, 400, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10, 128, 250  # blue, green, red
    path = tmp_path / "image.png"
    cv2.imwrite(str(path), bgr)
    image = ImageConfig(height=64, width=128)
    tensor, resize = load_image(path, image)
    assert tensor.shape == (3, 64, 128) and tensor.dtype == np.uint8 and tensor.flags.c_contiguous
    np.testing.assert_array_equal(tensor[:, 10, 20], [250, 128, 10])
    assert resize.crop_top == 8
    with pytest.raises(FileNotFoundError, match=r"nothing\.jpg does not exist"):
        load_image(tmp_path / "nothing.jpg", image)
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(DatasetError, match=r"broken\.jpg is not a readable image"):
        load_image(tmp_path / "broken.jpg", image)
    (tmp_path / "truncated.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF")
    with pytest.raises(DatasetError, match=r"truncated\.jpg is not a readable image"):
        load_image(tmp_path / "truncated.jpg", image)


def reference_load(path, image: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """The full-size decode load_image did before reduced JPEG decodes: cv2.imread, resize, crop (uint8 RGB)."""
    raw = cv2.imread(str(path), cv2.IMREAD_COLOR)
    resize = resize_crop_for(raw.shape[1], raw.shape[0], image)
    interpolation = cv2.INTER_AREA if resize.scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(raw, (resize.resized_width, resize.resized_height), interpolation=interpolation)
    return np.ascontiguousarray(resized[resize.crop_top :, :, ::-1].transpose(2, 0, 1)), resize


def textured_jpeg(path, width: int, height: int, seed: int = 0) -> None:
    """A camera-like JPEG (quality 90, 4:2:0): smooth colour gradients, blurred noise and sharp-edged boxes."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:height, 0:width] / max(width, height)
    base = np.stack([120 + 80 * np.sin(6 * u), 100 + 60 * np.cos(5 * v), 90 + 70 * u * v], -1)
    noise = cv2.GaussianBlur(rng.normal(0, 40, (height, width, 3)), (0, 0), 2.0)
    bgr = np.clip(base + noise, 0, 255).astype(np.uint8)
    for _ in range(12):
        x, y = rng.integers(0, width - 100), rng.integers(0, height - 60)
        bgr[y : y + 60, x : x + 100] = rng.integers(0, 256, 3)
    cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])


REDUCED_DECODE_MEAN_LEVELS = 1.0
"""Largest mean |reduced decode - full-size decode| in uint8 levels over an input image (measured:
0.2-0.4 on the synthetic renders, 0.2-0.6 on the textured test JPEGs)."""
REDUCED_DECODE_P99_LEVELS = 10
"""Largest 99th percentile of that difference (measured: 3-7 on the renders, 1-4 on the textured
JPEGs). Single pixels at sharp coloured edges differ by up to ~35 levels (the 4:2:0 chroma is
upsampled at another scale), so the maximum is not bounded."""


@pytest.mark.parametrize(
    ("size", "image", "reduction"),
    [
        ((1600, 900), ImageConfig(), 2),
        ((1600, 900), ImageConfig(height=64, width=128), 4),
        ((1920, 1080), ImageConfig(height=64, width=128), 8),
        ((1600, 900), IMAGE_448x960, 1),
        ((1599, 901), ImageConfig(), 1),
        ((1920, 1080), ImageConfig(), 4),
    ],
)
def test_reduced_jpeg_decodes_match_a_full_size_decode(tmp_path, size, image, reduction) -> None:
    path = tmp_path / "camera.jpg"
    textured_jpeg(path, *size)
    assert jpeg_size(path.read_bytes()) == size
    assert reduction_for(*size, resize_crop_for(*size, image)) == reduction
    got, resize = load_image(path, image)
    expected, expected_resize = reference_load(path, image)
    assert resize == expected_resize and got.shape == expected.shape == (3, image.height, image.width)
    assert got.dtype == np.uint8 and got.flags.c_contiguous
    difference = np.abs(got.astype(np.int16) - expected)
    if reduction == 1:
        assert difference.max() == 0, "a full-size decode is the reference's"
    assert difference.mean() < REDUCED_DECODE_MEAN_LEVELS
    assert np.percentile(difference, 99) <= REDUCED_DECODE_P99_LEVELS


@pytest.mark.parametrize(("width", "height"), [(1600, 900), (1920, 1080), (3200, 1800)])
def test_reduced_decodes_keep_the_pixel_geometry(tmp_path, width, height) -> None:
    """A bright blob at full-size (x, y) lands at ``adjust_intrinsics``' (s x, s y - crop_top) in the input."""
    v, u = np.mgrid[0:height, 0:width] + 0.5
    centres = [(0.3 * width + 0.37, 0.6 * height + 0.11), (0.7 * width + 0.77, 0.75 * height + 0.5)]
    sigma = width / 130
    blobs = sum(np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * sigma**2)) for x, y in centres)
    cv2.imwrite(str(tmp_path / "blobs.jpg"), np.repeat((255 * blobs).astype(np.uint8)[..., None], 3, -1))
    image = ImageConfig()
    assert reduction_for(width, height, resize_crop_for(width, height, image)) > 1
    got, resize = load_image(tmp_path / "blobs.jpg", image)
    green = got[1].astype(np.float64)
    rows, columns = np.mgrid[0 : image.height, 0 : image.width] + 0.5
    intrinsics = adjust_intrinsics(np.eye(3), resize)
    for x, y in centres:
        expected_u, expected_v = intrinsics[:2] @ [x, y, 1.0]
        weights = green * (np.hypot(columns - expected_u, rows - expected_v) < 4 * sigma * resize.scale)
        centroid = ((weights * columns).sum() / weights.sum(), (weights * rows).sum() / weights.sum())
        np.testing.assert_allclose(centroid, (expected_u, expected_v), atol=0.02)


def test_synthetic_renders_decode_like_a_full_size_decode(tmp_path) -> None:
    root = write_synthetic_dataset(tmp_path / "synthetic", 1, 1, image_size=(1600, 900), progress=False)
    paths = sorted((root / "samples").glob("CAM_*/*.jpg"))
    assert len(paths) == 6
    for path in paths:
        got, resize = load_image(path, ImageConfig())
        expected, expected_resize = reference_load(path, ImageConfig())
        assert resize == expected_resize
        difference = np.abs(got.astype(np.int16) - expected)
        assert difference.mean() < REDUCED_DECODE_MEAN_LEVELS
        assert np.percentile(difference, 99) <= REDUCED_DECODE_P99_LEVELS


def test_rig_is_nuscenes_like() -> None:
    assert tuple(spec.channel for spec in RIG) == CAMERA_NAMES
    yaws = {spec.channel: spec.yaw_deg for spec in RIG}
    assert yaws == {
        "CAM_FRONT_LEFT": 55.0,
        "CAM_FRONT": 0.0,
        "CAM_FRONT_RIGHT": -55.0,
        "CAM_BACK_LEFT": 110.0,
        "CAM_BACK": 180.0,
        "CAM_BACK_RIGHT": -110.0,
    }
    for spec in RIG:
        K = spec.intrinsics(1600, 900)
        fov = 2 * math.degrees(math.atan(800 / K[0, 0]))
        assert fov == pytest.approx(110.0 if spec.channel == "CAM_BACK" else spec.fov_deg)
        assert 64 <= fov <= 71 or spec.channel == "CAM_BACK"
        np.testing.assert_allclose(spec.intrinsics(400, 225), np.diag([0.25, 0.25, 1.0]) @ K)
        # The optical axis (camera z) points along the yaw, level up to the small downward pitch.
        axis = spec.rotation().rotation_matrix[:, 2]
        assert math.degrees(math.atan2(axis[1], axis[0])) == pytest.approx(
            spec.yaw_deg if spec.yaw_deg != 180 else 180.0, abs=1e-6
        )
        assert -0.03 < axis[2] < 0.0
