"""Image resize/crop, intrinsics, lidar2img and pose helpers (SPEC section 1), and the synthetic rig."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pyquaternion import Quaternion

from polarbev.config import CAMERA_NAMES, IMAGE_448x960, ImageConfig
from polarbev.data.synthetic.rig import RIG
from polarbev.data.transforms import (
    adjust_intrinsics,
    flat_pose_matrix,
    lidar2img,
    load_image,
    pose_matrix,
    quaternion_matrices,
    resize_crop_for,
)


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


def test_load_image_normalises_rgb_and_names_missing_files(tmp_path) -> None:
    bgr = np.zeros((225, 400, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10, 128, 250  # blue, green, red
    path = tmp_path / "image.png"
    cv2.imwrite(str(path), bgr)
    image = ImageConfig(height=64, width=128)
    tensor, resize = load_image(path, image)
    assert tensor.shape == (3, 64, 128) and tensor.dtype == np.float32
    expected = (np.array([250, 128, 10]) / 255.0 - np.array(image.mean)) / np.array(image.std)
    np.testing.assert_allclose(tensor[:, 10, 20], expected, rtol=1e-5)
    assert resize.crop_top == 8
    with pytest.raises(FileNotFoundError, match=r"nothing\.jpg does not exist"):
        load_image(tmp_path / "nothing.jpg", image)
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(FileNotFoundError, match="is not a readable image"):
        load_image(tmp_path / "broken.jpg", image)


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
