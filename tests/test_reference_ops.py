"""The pure-torch references of the fused ops: gradients and defining properties."""

import math

import pytest
import torch
import torch.nn.functional as F

from polarbev import reference
from polarbev.geometry import camera_from_bev, pinhole_intrinsics, polar_cell_centres, ring_rig_lidar2img


def rotation_about_z(angle: float) -> torch.Tensor:
    rotation = torch.eye(4, dtype=torch.float64)
    cos, sin = math.cos(angle), math.sin(angle)
    rotation[:2, :2] = torch.tensor([[cos, -sin], [sin, cos]], dtype=torch.float64)
    return rotation


def test_polar_sample_gradcheck_features_heights_weights():
    generator = torch.Generator().manual_seed(0)
    image_size = (32, 48)
    lidar2img = ring_rig_lidar2img(2, image_size, math.radians(100)).double().unsqueeze(0)
    # Points a few metres out in front of each camera, so that all are visible.
    angles = torch.tensor([0.1, -0.3, 0.25, math.pi + 0.2, math.pi - 0.35])
    radii = torch.tensor([6.0, 9.0, 7.5, 8.0, 5.5])
    cells = torch.stack([radii * torch.cos(angles), radii * torch.sin(angles)], -1).double()
    features = torch.randn(1, 2, 4, 6, 3, dtype=torch.float64, generator=generator, requires_grad=True)
    heights = (torch.rand(1, 5, dtype=torch.float64, generator=generator) - 0.5).requires_grad_()
    weights = torch.rand(1, 5, 2, dtype=torch.float64, generator=generator).requires_grad_()

    def sample(features, heights, weights):
        return reference.polar_sample(features, lidar2img, cells, heights, weights, image_size=image_size)

    out = sample(features, heights, weights)
    assert out.abs().sum() > 0
    assert torch.autograd.gradcheck(sample, (features, heights, weights))
    grad_z = torch.autograd.grad(out.sum(), heights)[0]
    assert (grad_z != 0).all(), "every visible point must pass a gradient to its height"


def test_polar_to_cartesian_gradcheck():
    generator = torch.Generator().manual_seed(1)
    polar = torch.randn(2, 3, 8, 5, dtype=torch.float64, generator=generator, requires_grad=True)
    indices = torch.rand(4, 6, 2, dtype=torch.float64, generator=generator) * torch.tensor([8.0, 6.0]) - 0.5
    assert torch.autograd.gradcheck(lambda p: reference.polar_to_cartesian(p, indices), (polar,))


def test_ring_conv_gradcheck():
    generator = torch.Generator().manual_seed(2)
    x = torch.randn(1, 2, 6, 5, dtype=torch.float64, generator=generator, requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, dtype=torch.float64, generator=generator, requires_grad=True)
    bias = torch.randn(3, dtype=torch.float64, generator=generator, requires_grad=True)
    assert torch.autograd.gradcheck(lambda *a: reference.ring_conv2d(*a), (x, weight, bias))


@pytest.mark.parametrize(("kernel", "stride"), [(3, 1), (3, 2), (7, 2), (1, 1)])
def test_ring_conv_equals_plain_conv_on_tiled_map(kernel, stride):
    x = torch.randn(2, 3, 12, 7)
    weight = torch.randn(4, 3, kernel, kernel)
    bias = torch.randn(4)
    tiled = torch.cat([x, x, x], dim=-2)
    plain = F.conv2d(tiled, weight, bias, stride=stride, padding=kernel // 2)
    angular = x.shape[-2]
    expected = plain[:, :, angular // stride : 2 * angular // stride]
    out = reference.ring_conv2d(x, weight, bias, stride=stride)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_ring_conv_epilogue_and_zero_padding_mode():
    x = torch.randn(1, 2, 6, 5)
    weight = torch.randn(2, 2, 3, 3)
    residual = torch.randn(1, 2, 6, 5)
    out = reference.ring_conv2d(x, weight, residual=residual, relu=True)
    expected = torch.relu(reference.ring_conv2d(x, weight) + residual)
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(reference.ring_conv2d(x, weight, circular=False), F.conv2d(x, weight, padding=1))


def test_polar_to_cartesian_hits_bin_centres_and_wraps():
    polar = torch.randn(1, 2, 8, 5)
    indices = torch.tensor([[[3.0, 2.0], [7.0, 4.0], [7.5, 1.0], [-0.5, 1.0], [2.0, -3.0], [2.0, 9.0]]])
    out = reference.polar_to_cartesian(polar, indices)[0, :, 0]
    torch.testing.assert_close(out[:, 0], polar[0, :, 3, 2])
    torch.testing.assert_close(out[:, 1], polar[0, :, 7, 4])
    wrapped = 0.5 * (polar[0, :, 7, 1] + polar[0, :, 0, 1])
    torch.testing.assert_close(out[:, 2], wrapped)
    torch.testing.assert_close(out[:, 3], wrapped)
    torch.testing.assert_close(out[:, 4], polar[0, :, 2, 0], msg="radial index clamps at the centre")
    torch.testing.assert_close(out[:, 5], polar[0, :, 2, 4], msg="radial index clamps at the rim")


def coordinate_features(feat_h: int, feat_w: int, stride: int) -> torch.Tensor:
    """(1, 1, Hf, Wf, 2) features whose channels are the pixel (u, v) of each feature centre.

    Bilinear sampling of a linear function is exact, so sampling returns the projected pixel."""
    rows, cols = torch.meshgrid(torch.arange(feat_h), torch.arange(feat_w), indexing="ij")
    return torch.stack([(cols + 0.5) * stride, (rows + 0.5) * stride], -1).double()[None, None]


def test_point_lands_on_the_hand_computed_pixel():
    image_size, stride = (64, 96), 8
    intrinsics = pinhole_intrinsics(image_size, math.radians(90))  # fx = fy = 48, cx = 48, cy = 32
    lidar2img = (intrinsics @ camera_from_bev(0.0, (0.0, 0.0, 1.5)))[None, None]
    # Point 10 m ahead, 2 m left, 1 m up; camera at 1.5 m: camera coords (-2, 0.5, 10).
    cells = torch.tensor([[10.0, 2.0]], dtype=torch.float64)
    heights = torch.tensor([[1.0]], dtype=torch.float64)
    expected_u, expected_v = 48 * (-2 / 10) + 48, 48 * (0.5 / 10) + 32
    features = coordinate_features(8, 12, stride)
    out = reference.polar_sample(features, lidar2img, cells, heights, image_size=image_size)
    torch.testing.assert_close(out[0, 0], torch.tensor([expected_u, expected_v], dtype=torch.float64))


def test_points_behind_or_off_image_contribute_nothing():
    image_size = (64, 96)
    lidar2img = (pinhole_intrinsics(image_size, math.radians(90)) @ camera_from_bev(0.0))[None, None]
    cells = torch.tensor([[-10.0, 0.0], [10.0, 30.0], [10.0, -30.0], [0.0, 0.0], [10.0, 0.0]], dtype=torch.float64)
    heights = torch.tensor([[0.0, 0.0, 0.0, 0.0, 30.0]], dtype=torch.float64)
    features = torch.ones(1, 1, 8, 12, 4, dtype=torch.float64)
    out = reference.polar_sample(features, lidar2img, cells, heights, image_size=image_size)
    assert torch.equal(out, torch.zeros_like(out))


def test_rotating_the_rig_by_k_bins_rolls_the_samples():
    num_angular, num_radial, k = 24, 6, 5
    image_size = (48, 64)
    cells = polar_cell_centres(num_angular, num_radial, 30.0, torch.float64)
    rig = ring_rig_lidar2img(3, image_size, math.radians(110), first_yaw=0.4).double()
    rotated = rig @ torch.linalg.inv(rotation_about_z(2 * math.pi * k / num_angular))
    generator = torch.Generator().manual_seed(3)
    features = torch.randn(1, 3, 6, 8, 5, dtype=torch.float64, generator=generator)
    heights = torch.randn(1, num_angular, num_radial, dtype=torch.float64, generator=generator)
    weights = torch.rand(1, num_angular, num_radial, 3, dtype=torch.float64, generator=generator)

    def sample(lidar2img, heights, weights):
        out = reference.polar_sample(
            features, lidar2img[None], cells, heights.reshape(1, -1), weights.reshape(1, -1, 3), image_size=image_size
        )
        return out.reshape(num_angular, num_radial, -1)

    base = sample(rig, heights, weights)
    turned = sample(rotated, heights.roll(k, dims=1), weights.roll(k, dims=1))
    assert base.abs().sum() > 0
    torch.testing.assert_close(turned, base.roll(k, dims=0), rtol=1e-9, atol=1e-9)
