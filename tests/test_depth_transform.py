"""The depth-based (Lift-Splat) view transform: frustum geometry, cell assignment, the splat's wiring,
and the depth model end to end (eager, gradients, inference engine)."""

import math
from dataclasses import replace

import pytest
import torch

from polarbev import PolarBEV
from polarbev import config as cfg
from polarbev.geometry import cartesian_cell_centres, polar_cell_centres, ring_rig_lidar2img
from polarbev.inference import optimize
from polarbev.model.depth_transform import DepthViewTransform, bin_depths, frustum_points, grid_cells
from polarbev.ops.testing import fresh_generator


def small_depth_config(kind: str = "polar") -> cfg.PolarBEVConfig:
    """The tiny model with the depth transform and 8 bins of 5 m (2..42 m), on either grid."""
    config = cfg.with_model(cfg.tiny(), view_transform="depth", depth_bins=(2.0, 42.0, 5.0), num_cameras=3)
    return cfg.rectangular_grid(config) if kind == "rectangular" else config


def test_bins_are_the_centres_of_two_to_fifty_metres_in_one_metre_steps():
    depths = bin_depths(cfg.ModelConfig().depth_bins)
    assert depths.shape == (48,) and cfg.ModelConfig().num_depth_bins == 48
    torch.testing.assert_close(depths[[0, -1]], torch.tensor([2.5, 49.5]))


def test_frustum_points_project_back_onto_their_pixel_centres_at_their_depth():
    lidar2img = ring_rig_lidar2img(3, (64, 128)).unsqueeze(0)
    depths = torch.tensor([2.5, 11.0, 40.0])
    points = frustum_points(lidar2img, depths, (8, 16), stride=8)  # (1, 3, 3, 8, 16, 3)
    assert points.shape == (1, 3, 3, 8, 16, 3)
    homogeneous = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)
    projected = torch.einsum("bnij,bndhwj->bndhwi", lidar2img, homogeneous)
    depth = projected[..., 2]
    torch.testing.assert_close(depth, depths.reshape(1, 1, 3, 1, 1).expand_as(depth), rtol=1e-5, atol=1e-4)
    u, v = projected[..., 0] / depth, projected[..., 1] / depth
    expected_u = ((torch.arange(16) + 0.5) * 8).float().expand_as(u)
    expected_v = ((torch.arange(8) + 0.5) * 8).float().reshape(8, 1).expand_as(v)
    torch.testing.assert_close(u, expected_u, rtol=0, atol=1e-3)
    torch.testing.assert_close(v, expected_v, rtol=0, atol=1e-3)


def test_polar_cells_of_bin_centres_are_their_own_cells_and_far_or_high_points_are_dropped():
    config = small_depth_config()
    angular, radial = config.query_shape
    centres = polar_cell_centres(angular, radial, config.max_radius)
    points = torch.cat([centres, torch.zeros(len(centres), 1)], dim=1)
    torch.testing.assert_close(grid_cells(points, config), torch.arange(angular * radial, dtype=torch.int32))
    outside = torch.tensor([[config.max_radius + 0.1, 0.0, 0.0], [1.0, 1.0, 10.5], [1.0, 1.0, -10.5]])
    assert grid_cells(outside, config).tolist() == [-1, -1, -1]


def test_rectangular_cells_of_cell_centres_are_their_own_cells_and_points_off_the_grid_are_dropped():
    config = small_depth_config("rectangular")
    centres = cartesian_cell_centres(config.bev).reshape(-1, 2)
    points = torch.cat([centres, torch.full((len(centres), 1), 0.5)], dim=1)
    size_x, size_y = config.bev.shape
    torch.testing.assert_close(grid_cells(points, config), torch.arange(size_x * size_y, dtype=torch.int32))
    outside = torch.tensor([[config.bev.x_range[1] + 0.1, 0.0, 0.0], [0.0, config.bev.y_range[0] - 0.1, 0.0]])
    assert grid_cells(outside, config).tolist() == [-1, -1]


def naive_splat(encoded: torch.Tensor, lidar2img: torch.Tensor, config: cfg.PolarBEVConfig) -> torch.Tensor:
    """The splatted content (B, C, A, R) by loops over every frustum point, with its own geometry:
    the ray through the pixel centre from the inverse of K [R | t], the polar bin by atan2 and hypot."""
    batch, cameras, height, width, _ = encoded.shape
    channels = config.model.feature_channels
    stride = config.image.height // height
    angular, radial = config.query_shape
    depths = bin_depths(config.model.depth_bins).double()
    out = torch.zeros(batch, channels, angular * radial, dtype=torch.float64)
    low, high = config.model.z_range
    for b in range(batch):
        for n in range(cameras):
            inverse = torch.linalg.inv(lidar2img[b, n].double())
            for h in range(height):
                for w in range(width):
                    probabilities = torch.softmax(encoded[b, n, h, w, channels:].double(), dim=0)
                    pixel = torch.tensor([(w + 0.5) * stride, (h + 0.5) * stride, 1.0], dtype=torch.float64)
                    for k, depth in enumerate(depths.tolist()):
                        x, y, z, _ = (inverse @ torch.cat([pixel * depth, torch.ones(1, dtype=torch.float64)])).tolist()
                        a = math.floor((math.atan2(y, x) + math.pi) / (2 * math.pi) * angular) % angular
                        r = math.floor(math.hypot(x, y) / config.max_radius * radial)
                        if r < radial and low <= z <= high:
                            out[b, :, a * radial + r] += probabilities[k] * encoded[b, n, h, w, :channels].double()
    return out.reshape(batch, channels, angular, radial)


def test_the_transform_splats_softmax_weighted_features_into_the_cells_of_their_points():
    generator, seed = fresh_generator()
    config = replace(small_depth_config(), image=cfg.ImageConfig(height=16, width=32))
    transform = DepthViewTransform(config, circular=True)
    transform.blocks = torch.nn.Identity()  # the splat alone
    channels, bins = config.model.feature_channels, config.model.num_depth_bins
    encoded = torch.randn(2, 3, 2, 4, channels + bins, generator=generator, dtype=torch.float64).float()
    lidar2img = ring_rig_lidar2img(3, (16, 32)).expand(2, -1, -1, -1).clone()
    lidar2img[1] = ring_rig_lidar2img(3, (16, 32), first_yaw=0.4)
    content = transform(encoded, lidar2img, (16, 32))
    expected = naive_splat(encoded, lidar2img, config)
    assert expected.abs().sum() > 0, "the case must put points into the grid"
    error = float((content.double() - expected).norm() / expected.norm())
    assert error < 1e-5, f"relative error {error:.2e} (seed {seed})"


@pytest.mark.parametrize("kind", ["polar", "rectangular"])
def test_depth_model_forward_backward_and_outputs(kind):
    torch.manual_seed(0)
    config = small_depth_config(kind)
    model = PolarBEV(config)
    assert model.queries is None and len(model.iterations) == 0 and model.depth_transform is not None
    lidar2img = ring_rig_lidar2img(3, (64, 128)).unsqueeze(0).repeat(2, 1, 1, 1)
    outputs = model(torch.randn(2, 3, 3, 64, 128), lidar2img)
    assert outputs["segmentation"].shape == (2, 2, *config.bev.shape)
    assert outputs["heights"].shape == (2, 0, *config.query_shape)
    assert torch.isfinite(outputs["segmentation"]).all()
    outputs["segmentation"].square().mean().backward()
    depth_head = model.image_encoder.fuse[-1].weight.grad
    assert depth_head is not None and depth_head[config.model.feature_channels :].abs().sum() > 0, (
        "the depth logits must get a gradient through the splat"
    )
    assert model.depth_transform.blocks[0][0].weight.grad.abs().sum() > 0


def test_inference_engine_of_the_depth_model_equals_the_eager_model():
    torch.manual_seed(0)
    model = PolarBEV(small_depth_config()).eval()
    images = torch.randn(1, 3, 3, 64, 128)
    lidar2img = ring_rig_lidar2img(3, (64, 128)).unsqueeze(0)
    with torch.no_grad():
        expected = model(images, lidar2img)
    outputs = optimize(model, images, lidar2img)(images, lidar2img)
    scale = expected["segmentation"].abs().max()
    assert float((outputs["segmentation"] - expected["segmentation"]).abs().max() / scale) < 1e-4
    assert outputs["heights"].shape == (1, 0, *model.grid_shape)
