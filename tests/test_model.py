"""The PolarBEV network: shapes, size, ablations, and errors on bad input."""

import functools
import logging
import math

import pytest
import torch
import torch.nn.functional as F

from polarbev import PolarBEV
from polarbev import config as cfg
from polarbev.geometry import ring_rig_lidar2img
from polarbev.model.pretrained import RANDOM_INIT_WARNING
from polarbev.model.ring_layers import ring_resize
from polarbev.model.summary import format_breakdown, parameter_breakdown
from polarbev.model.validation import check_inputs


def meta_model(config: cfg.PolarBEVConfig) -> PolarBEV:
    with torch.device("meta"):
        return PolarBEV(config)


def paper_config(setting, size, iterations: int, cameras: int = 6) -> cfg.PolarBEVConfig:
    config = cfg.with_iterations(setting(size()), iterations)
    return cfg.with_model(config, num_cameras=cameras)


@pytest.mark.parametrize("cameras", [1, 6])
@pytest.mark.parametrize("size", [cfg.fast_224x480, cfg.large_448x960], ids=["224x480", "448x960"])
@pytest.mark.parametrize("iterations", [1, 2, 3, 6])
@pytest.mark.parametrize("setting", [cfg.setting1, cfg.setting2], ids=["setting1", "setting2"])
def test_output_shapes(setting, size, iterations, cameras):
    config = paper_config(setting, size, iterations, cameras)
    height, width = config.image.height, config.image.width
    with torch.device("meta"):
        outputs = PolarBEV(config)(torch.empty(2, cameras, 3, height, width), torch.empty(2, cameras, 4, 4))
    grid_x, grid_y = config.bev.shape
    assert outputs["segmentation"].shape == (2, 2, grid_x, grid_y)
    assert outputs["offset"].shape == (2, 2, grid_x, grid_y)
    assert outputs["centerness"].shape == (2, 1, grid_x, grid_y)
    assert outputs["polar"]["segmentation"].shape == (2, 2, 400, 100)
    assert outputs["heights"].shape == (2, iterations, 400, 100)
    # deep supervision (training mode, the default of a new module) after iterations 1..T-1
    assert len(outputs["auxiliary"]) == iterations - 1
    for predictions in outputs["auxiliary"]:
        assert {name: value.shape for name, value in predictions.items()} == {
            "segmentation": (2, 2, grid_x, grid_y),
            "offset": (2, 2, grid_x, grid_y),
            "centerness": (2, 1, grid_x, grid_y),
        }


def test_real_forward_of_the_default_model_one_camera():
    torch.manual_seed(0)
    config = cfg.with_model(cfg.PolarBEVConfig(), num_cameras=1)
    model = PolarBEV(config).eval()
    lidar2img = ring_rig_lidar2img(1, (224, 480)).unsqueeze(0)
    with torch.no_grad():
        outputs = model(torch.randn(1, 1, 3, 224, 480), lidar2img)
    assert outputs["segmentation"].shape == (1, 2, 200, 200)
    assert torch.isfinite(outputs["segmentation"]).all()
    assert ((outputs["centerness"] >= 0) & (outputs["centerness"] <= 1)).all()
    torch.testing.assert_close(outputs["heights"][:, 0], torch.full((1, 400, 100), 1.0), msg="flat surface at z_hypo")


def test_parameter_count_matches_the_paper():
    counts = {t: parameter_breakdown(meta_model(cfg.with_iterations(None, t)))["total"] / 1e6 for t in (1, 2, 3, 6)}
    assert counts[2] == pytest.approx(7.4, abs=0.05)
    for iterations, paper in ((1, 7.3), (3, 7.5), (6, 7.8)):
        assert counts[iterations] == pytest.approx(paper, abs=0.05)
    assert counts[1] < counts[2] < counts[3] < counts[6]
    table = format_breakdown(parameter_breakdown(meta_model(cfg.PolarBEVConfig())))
    print(table)
    assert "image_encoder" in table and "bev_encoder" in table


@pytest.mark.parametrize(
    "variant",
    [
        cfg.rectangular_grid,
        cfg.zero_padding,
        cfg.per_cell_embedding,
        cfg.masked_sum,
        functools.partial(cfg.auxiliary_heads, enabled=False),
    ],
    ids=["rectangular", "zero_padding", "per_cell_embedding", "masked_sum", "no_auxiliary_heads"],
)
def test_ablations_train_end_to_end(variant):
    """Every ablation runs forward and backward on the tiny preset, and the loss reaches the heights."""
    torch.manual_seed(0)
    config = variant(cfg.tiny())
    model = PolarBEV(config).train()
    lidar2img = ring_rig_lidar2img(6, (64, 128), math.radians(70)).unsqueeze(0).repeat(2, 1, 1, 1)
    outputs = model(torch.randn(2, 6, 3, 64, 128), lidar2img)
    assert outputs["segmentation"].shape == (2, 2, 80, 80)
    expected_aux = config.model.num_iterations - 1 if config.model.auxiliary_heads else 0
    assert len(outputs["auxiliary"]) == expected_aux
    heads = [outputs[name] for name in ("segmentation", "offset", "centerness")]
    heads += [value for predictions in outputs["auxiliary"] for value in predictions.values()]
    sum(head.square().mean() for head in heads).backward()
    assert model.surface.offset.weight.grad.abs().sum() > 0, "the surface must learn through the sampled heights"
    assert model.image_encoder.fuse[-1].weight.grad.abs().sum() > 0
    unused = [name for name, parameter in model.named_parameters() if parameter.grad is None]
    assert not unused, f"parameters outside the graph break DDP: {unused}"


def test_ring_resize_matches_interpolate_without_wrap_and_rolls_with_it():
    x = torch.randn(2, 3, 10, 7)
    torch.testing.assert_close(
        ring_resize(x, (20, 13), wrap=False), F.interpolate(x, size=(20, 13), mode="bilinear", align_corners=False)
    )
    rolled = ring_resize(x.roll(3, dims=-2), (20, 13), wrap=True)
    torch.testing.assert_close(rolled, ring_resize(x, (20, 13), wrap=True).roll(6, dims=-2))


@pytest.fixture(scope="module")
def tiny_model():
    return PolarBEV(cfg.tiny()).eval()


@pytest.mark.parametrize(
    ("images", "lidar2img", "message"),
    [
        (torch.zeros(1, 6, 3, 64, 100), torch.zeros(1, 6, 4, 4), r"\(B, 6, 3, 64, 128\) for this model, got"),
        (torch.zeros(6, 3, 64, 128), torch.zeros(1, 6, 4, 4), r"images must be \(B, 6, 3, 64, 128\)"),
        (torch.zeros(1, 6, 3, 64, 128), torch.zeros(1, 6, 3, 4), r"lidar2img must be \(B, N, 4, 4\)"),
        (torch.zeros(1, 6, 3, 64, 128), torch.zeros(1, 5, 4, 4), "camera/batch mismatch"),
        (torch.zeros(1, 5, 3, 64, 128), torch.zeros(1, 5, 4, 4), "built for 6 cameras"),
    ],
)
def test_bad_shapes_are_rejected_with_the_expected_shape(tiny_model, images, lidar2img, message):
    with pytest.raises(ValueError, match=message):
        tiny_model(images, lidar2img)


def nan_calibration() -> torch.Tensor:
    """A (1, 6, 4, 4) ring-rig calibration with one NaN entry, in camera 4."""
    lidar2img = ring_rig_lidar2img(6, (64, 128)).unsqueeze(0).clone()
    lidar2img[0, 4, 1, 2] = float("nan")
    return lidar2img


def test_non_finite_calibration_is_rejected_under_debug_checks(tiny_model, monkeypatch):
    monkeypatch.setenv("POLARBEV_DEBUG", "1")
    with pytest.raises(ValueError, match=r"lidar2img has non-finite entries at \(batch, camera\) \[\[0, 4\]\]"):
        tiny_model(torch.zeros(1, 6, 3, 64, 128), nan_calibration())


def test_without_debug_checks_only_cpu_calibration_is_read_and_only_for_non_finite_entries(monkeypatch):
    """On the CPU reading values costs no device sync, so non-finite entries are refused there; the
    costlier projection faults (a zero depth row) wait for POLARBEV_DEBUG=1 on every device."""
    monkeypatch.delenv("POLARBEV_DEBUG", raising=False)
    images = torch.zeros(1, 6, 3, 64, 128)
    with pytest.raises(ValueError, match=r"lidar2img has non-finite entries at \(batch, camera\) \[\[0, 4\]\]"):
        check_inputs(images, nan_calibration(), cfg.tiny())
    flat = ring_rig_lidar2img(6, (64, 128)).unsqueeze(0).clone()
    flat[0, 2, 2, :3] = 0.0  # a zero depth row: finite, passes unseen without debug checks
    check_inputs(images, flat, cfg.tiny())
    monkeypatch.setenv("POLARBEV_DEBUG", "1")
    with pytest.raises(ValueError, match="zero depth row"):
        check_inputs(images, flat, cfg.tiny())


def test_pretrained_weights_load_from_a_local_file(tmp_path, caplog):
    from efficientnet_pytorch import EfficientNet

    config = cfg.tiny()
    source = EfficientNet.from_name(config.model.encoder_name)
    path = tmp_path / "efficientnet.pth"
    torch.save(source.state_dict(), path)
    with caplog.at_level(logging.INFO, logger="polarbev"):
        model = PolarBEV(cfg.with_model(config, pretrained_encoder=str(path)))
    assert "loaded pretrained encoder weights" in caplog.text
    encoder = model.image_encoder
    torch.testing.assert_close(encoder.stem[0].weight, source._conv_stem.weight)
    last = encoder.last_block
    torch.testing.assert_close(encoder.blocks[last]._project_conv.weight, source._blocks[last]._project_conv.weight)
    other = tmp_path / "b4.pth"
    torch.save(EfficientNet.from_name("efficientnet-b4").state_dict(), other)
    with pytest.raises(ValueError, match=r"b4\.pth (lacks|does not fit)"):
        PolarBEV(cfg.with_model(config, pretrained_encoder=str(other)))


def test_missing_pretrained_path_and_random_init_warning(tmp_path, caplog):
    with pytest.raises(FileNotFoundError, match=r"nope\.pth"):
        PolarBEV(cfg.with_model(cfg.tiny(), pretrained_encoder=str(tmp_path / "nope.pth")))
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"corrupt\.pth"):
        PolarBEV(cfg.with_model(cfg.tiny(), pretrained_encoder=str(corrupt)))
    with caplog.at_level(logging.WARNING, logger="polarbev"):
        PolarBEV(cfg.tiny())
    assert [r.message for r in caplog.records].count(RANDOM_INIT_WARNING) == 1


def test_a_cast_of_the_whole_model_keeps_the_geometry_float32():
    model = PolarBEV(cfg.tiny(), weights_from_checkpoint=True).eval()
    cells, indices = model.cells.clone(), model.cartesian_indices.clone()
    model.to(torch.bfloat16)
    assert model.cells.dtype == torch.bfloat16  # what the cast does to every floating buffer
    images = torch.randn(1, 6, 3, 64, 128, dtype=torch.bfloat16)
    with torch.no_grad():
        model(images, ring_rig_lidar2img(6, (64, 128)).unsqueeze(0))
    assert torch.equal(model.cells, cells) and torch.equal(model.cartesian_indices, indices)


def previous_pipeline_normalisation(pixels: torch.Tensor, image: cfg.ImageConfig) -> torch.Tensor:
    """What load_image returned before images stayed uint8: float32 numpy normalisation of RGB pixels."""
    rgb = pixels.numpy().astype("float32") / 255.0
    mean = torch.tensor(image.mean).numpy().reshape(3, 1, 1)
    std = torch.tensor(image.std).numpy().reshape(3, 1, 1)
    return torch.from_numpy((rgb - mean) / std)


def test_uint8_images_give_the_outputs_of_the_float_pipeline(tiny_model):
    config = tiny_model.config
    pixels = torch.randint(0, 256, (2, 6, 3, 64, 128), generator=torch.Generator().manual_seed(3), dtype=torch.uint8)
    normalised = previous_pipeline_normalisation(pixels, config.image)
    assert torch.equal(tiny_model.normalize(pixels, torch.float32), normalised)
    lidar2img = ring_rig_lidar2img(6, (64, 128)).expand(2, -1, -1, -1)
    with torch.no_grad():
        expected, got = tiny_model(normalised, lidar2img), tiny_model(pixels, lidar2img)
    for name in ("segmentation", "offset", "centerness", "heights"):
        torch.testing.assert_close(got[name], expected[name], rtol=1e-5, atol=1e-5)
    half = PolarBEV(config, weights_from_checkpoint=True).to(torch.bfloat16)
    with torch.no_grad():
        half(pixels[:1], lidar2img[:1])  # a cast rounds the pixel statistics; the forward restores them
    assert half.pixel_mean.dtype == torch.float32
    assert torch.equal(half.normalize(pixels, torch.bfloat16), normalised.to(torch.bfloat16))


def test_every_batchnorm_of_the_model_has_the_authors_momentum():
    model = meta_model(cfg.PolarBEVConfig())
    momenta = {module.momentum for module in model.modules() if isinstance(module, torch.nn.BatchNorm2d)}
    assert momenta == {0.1}
