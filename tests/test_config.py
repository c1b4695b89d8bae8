"""Configuration presets and their validation."""

import math

import pytest

from polarbev import config as cfg


def test_default_is_the_speed_table_model():
    config = cfg.PolarBEVConfig()
    assert config.bev.shape == (200, 200)
    assert (config.image.height, config.image.width) == (224, 480)
    assert config.model.num_iterations == 2
    assert config.query_shape == (400, 100)
    assert config.max_radius == pytest.approx(50 * math.sqrt(2))


def test_settings_and_input_sizes():
    assert cfg.setting1().bev.shape == (400, 200)
    assert cfg.setting2().bev.shape == (200, 200)
    fast, large = cfg.fast_224x480().image, cfg.large_448x960().image
    assert (fast.scale, fast.resized_height, fast.crop_top) == (0.3, 270, 46)
    assert (large.scale, large.resized_height, large.crop_top) == (0.6, 540, 92)


def test_ablation_switches():
    assert cfg.rectangular_grid().query_shape == (200, 200)
    assert not cfg.rectangular_grid().wraps
    assert not cfg.zero_padding().wraps
    assert not cfg.per_cell_embedding().model.decomposed_embedding
    assert not cfg.masked_sum().model.learned_camera_weights
    assert cfg.auxiliary_heads().model.auxiliary_heads
    grid = cfg.with_polar_grid(num_angular=600, num_radial=142).grid
    assert (grid.num_angular, grid.num_radial) == (600, 142)


@pytest.mark.parametrize("name", sorted(cfg.PRESETS))
def test_presets_round_trip_through_dict(name):
    config = cfg.preset(name)
    assert cfg.PolarBEVConfig.from_dict(config.to_dict()) == config


def test_bad_values_are_named():
    with pytest.raises(ValueError, match=r"ImageConfig\.height must be a positive multiple of 8 .*, got 100"):
        cfg.ImageConfig(height=100, width=480)
    with pytest.raises(ValueError, match="z_hypothesis"):
        cfg.ModelConfig(z_hypothesis=20.0)
    with pytest.raises(ValueError, match="kind"):
        cfg.PolarGridConfig(kind="hexagonal")
    with pytest.raises(ValueError, match="unknown ModelConfig field 'iterations'; did you mean 'num_iterations'"):
        cfg.PolarBEVConfig.from_dict({"model": {"iterations": 3}})
    with pytest.raises(KeyError, match="unknown preset"):
        cfg.preset("setting3")


def test_label_rasterisation_is_part_of_the_grid_but_not_of_its_cells():
    exact = cfg.BEVGridConfig(rasterisation="exact")
    assert cfg.SETTING2.rasterisation == cfg.PolarBEVConfig().bev.rasterisation == "paper"
    assert exact != cfg.SETTING2 and exact.same_cells(cfg.SETTING2) and not exact.same_cells(cfg.SETTING1)
    with pytest.raises(ValueError, match=r"BEVGridConfig\.rasterisation: expected one of 'paper', 'exact', got 'fi"):
        cfg.BEVGridConfig(rasterisation="fiery")
    # a configuration saved before the field existed loads with the paper's convention
    saved = cfg.PolarBEVConfig().to_dict()
    del saved["bev"]["rasterisation"]
    assert cfg.PolarBEVConfig.from_dict(saved).bev.rasterisation == "paper"
