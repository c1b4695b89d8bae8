"""Deep supervision: the authors' per-iteration heads, their losses, and where they are skipped."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from polarbev import PolarBEV
from polarbev import config as cfg
from polarbev.geometry import ring_rig_lidar2img
from polarbev.losses import PolarBEVLoss, centerness_mse, offset_l1, topk_cross_entropy
from polarbev.model.auxiliary import CellMLP


def tiny_inputs(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    images = torch.randn(batch, 6, 3, 64, 128, generator=generator)
    lidar2img = ring_rig_lidar2img(6, (64, 128), math.radians(70)).unsqueeze(0).repeat(batch, 1, 1, 1)
    return images, lidar2img


@pytest.mark.parametrize("iterations", [1, 2, 3, 6])
def test_heads_of_the_authors_shape_follow_every_iteration_but_the_last(iterations):
    config = cfg.with_iterations(cfg.PolarBEVConfig(), iterations)
    with torch.device("meta"):
        model = PolarBEV(config)
    assert len(model.auxiliary_heads) == iterations - 1
    channels = config.model.feature_channels
    for heads in model.auxiliary_heads:
        for name, out_channels in (("segmentation", 2), ("offset", 2), ("centerness", 1)):
            mlp = getattr(heads, name)
            assert [type(layer) for layer in mlp] == [nn.Linear, nn.LayerNorm, nn.ReLU, nn.Linear]
            assert (mlp[0].in_features, mlp[0].out_features, mlp[3].out_features) == (channels, channels, out_channels)
        # per task: C*C + C (linear), 2C (LayerNorm), C*k + k (output); k = 2 + 2 + 1 over the three
        expected = 3 * (channels * channels + 3 * channels) + (channels + 1) * 5
        assert sum(p.numel() for p in heads.parameters()) == expected


def test_cell_mlp_acts_on_the_channels_of_every_cell():
    torch.manual_seed(0)
    mlp = CellMLP(6, 3)
    x = torch.randn(2, 6, 5, 4)
    linear1, norm, _, linear2 = mlp
    cells = x.permute(0, 2, 3, 1).reshape(-1, 6)
    hidden = F.relu(F.layer_norm(cells @ linear1.weight.T + linear1.bias, (6,), norm.weight, norm.bias))
    expected = (hidden @ linear2.weight.T + linear2.bias).reshape(2, 5, 4, 3).permute(0, 3, 1, 2)
    torch.testing.assert_close(mlp(x), expected)


@pytest.mark.parametrize("grid", ["polar", "rectangular"])
def test_training_forward_returns_the_predictions_and_eval_skips_them(grid):
    torch.manual_seed(0)
    config = cfg.with_iterations(cfg.tiny(), 3)
    if grid == "rectangular":
        config = cfg.rectangular_grid(config)
    model = PolarBEV(config).train()
    images, lidar2img = tiny_inputs(2, seed=1)
    outputs = model(images, lidar2img)
    assert len(outputs["auxiliary"]) == 2
    for predictions in outputs["auxiliary"]:
        assert predictions["segmentation"].shape == outputs["segmentation"].shape
        assert predictions["offset"].shape == outputs["offset"].shape
        centerness = predictions["centerness"]
        assert centerness.shape == outputs["centerness"].shape
        assert ((centerness >= 0) & (centerness <= 1)).all()
    # each iteration's predictions are its own: the two iterations' maps differ
    first, second = (predictions["segmentation"] for predictions in outputs["auxiliary"])
    assert not torch.allclose(first, second)
    with torch.no_grad():
        assert model.eval()(images, lidar2img)["auxiliary"] == []


def test_the_depth_based_model_has_no_auxiliary_heads():
    model = PolarBEV(cfg.depth_transform(cfg.tiny())).train()
    assert model.config.model.auxiliary_heads and len(model.auxiliary_heads) == 0
    images, lidar2img = tiny_inputs(1, seed=2)
    assert model(images, lidar2img)["auxiliary"] == []


def test_loss_of_the_model_includes_each_iterations_three_terms_at_half_weight():
    """The criterion's total on a real model's outputs equals the formula written out by hand, and the
    deep-supervision terms train the heads and the iteration they follow."""
    torch.manual_seed(0)
    model = PolarBEV(cfg.with_iterations(cfg.tiny(), 3)).train()
    images, lidar2img = tiny_inputs(2, seed=3)
    outputs = model(images, lidar2img)
    generator = torch.Generator().manual_seed(4)
    shape = outputs["segmentation"].shape
    offset_target = torch.randn(shape, generator=generator)
    offset_target[:, :, : shape[2] // 2] = 255
    targets = {
        "segmentation": torch.randint(0, 2, (shape[0], *shape[2:]), generator=generator),
        "centerness": torch.rand(shape[0], 1, *shape[2:], generator=generator),
        "offset": offset_target,
    }
    criterion = PolarBEVLoss()
    with torch.no_grad():
        criterion.w_s.fill_(0.3)
        criterion.w_c.fill_(-0.2)
        criterion.w_o.fill_(0.1)
    total, parts = criterion(outputs, targets)

    weights = torch.tensor([1.0, 2.0])

    def task_sum(name: str, loss) -> torch.Tensor:
        maps = [outputs[name]] + [predictions[name] for predictions in outputs["auxiliary"]]
        values = [loss(prediction, targets[name]) for prediction in maps]
        return values[0] + 0.5 * sum(values[1:])

    segmentation = task_sum("segmentation", lambda p, t: topk_cross_entropy(p, t, weights, 0.25))
    centerness = task_sum("centerness", centerness_mse)
    offset = task_sum("offset", offset_l1)
    expected = (
        math.exp(-0.3) * segmentation
        + 0.5 * math.exp(0.2) * centerness
        + 0.5 * math.exp(-0.1) * offset
        + 0.5 * (0.3 - 0.2 + 0.1)
    )
    torch.testing.assert_close(total, expected)
    for name in ("segmentation", "centerness", "offset"):
        assert parts[f"{name}_aux"] > 0
    total.backward()
    for index, heads in enumerate(model.auxiliary_heads):
        for name in ("segmentation", "offset", "centerness"):
            assert getattr(heads, name)[0].weight.grad.abs().sum() > 0, f"iteration {index + 1} {name} head"
    unused = [name for name, parameter in model.named_parameters() if parameter.grad is None]
    assert not unused, f"parameters outside the graph break DDP: {unused}"
