"""polarbev.viz: denormalisation, BEV orientation, colourings and the saved figures."""

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
from matplotlib.figure import Figure

from polarbev.config import BEVGridConfig, preset
from polarbev.viz import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    QualitativeSample,
    camera_grid_figure,
    denormalize,
    instance_rgb,
    offset_rgb,
    plot_training_curves,
    qualitative_figure,
    save_figure,
    semantic_rgb,
    show_bev,
)
from polarbev.viz.bev import BACKGROUND

BEV = BEVGridConfig(x_range=(-10.0, 10.0), y_range=(-10.0, 10.0), resolution=1.0)


def test_denormalize_inverts_the_imagenet_normalisation():
    rgb = torch.rand(2, 3, 8, 16)
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    restored = denormalize((rgb - mean) / std)
    assert restored.shape == (2, 8, 16, 3)
    np.testing.assert_allclose(restored, rgb.permute(0, 2, 3, 1).numpy(), atol=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, H, W\)"):
        denormalize(torch.zeros(4, 8, 16))
    pixels = torch.randint(0, 256, (2, 3, 8, 16), dtype=torch.uint8)
    np.testing.assert_array_equal(denormalize(pixels), pixels.permute(0, 2, 3, 1).numpy() / np.float32(255))


def test_show_bev_puts_forward_up_and_left_left():
    """A cell far ahead-left ([x max, y max]) must appear top-left; data coordinates are metres."""
    marked = np.zeros(BEV.shape)
    marked[-1, -1] = 1.0
    figure = Figure(figsize=(2, 2), dpi=50)
    axis = figure.subplots()
    show_bev(axis, marked, BEV)
    shown = axis.images[0].get_array()
    assert shown[0, 0] == 1.0 and shown.sum() == 1.0
    assert axis.get_xlim() == (10.0, -10.0) and axis.get_ylim() == (-10.0, 10.0)
    with pytest.raises(ValueError, match=r"\(20, 20\)"):
        show_bev(axis, np.zeros((5, 5)), BEV)


def test_colourings_separate_classes_instances_and_directions():
    segmentation = np.zeros(BEV.shape, np.int64)
    segmentation[2, 3], segmentation[4, 5] = 1, 255
    rgb = semantic_rgb(segmentation)
    assert len({tuple(rgb[0, 0]), tuple(rgb[2, 3]), tuple(rgb[4, 5])}) == 3
    instances = np.arange(BEV.shape[0] * BEV.shape[1]).reshape(BEV.shape) % 12
    colours = instance_rgb(instances).reshape(-1, 3)
    assert len({tuple(c) for c in colours}) == 12  # 11 ids + background
    offset = np.zeros((2, *BEV.shape), np.float32)
    offset[0, 0, 0], offset[1, 0, 1], offset[:, 0, 2] = 1.0, 1.0, 255.0  # forward, left, ignored
    wheel = offset_rgb(offset)
    assert not np.allclose(wheel[0, 0], wheel[0, 1]) and np.allclose(wheel[0, 2], BACKGROUND)


def test_camera_grid_and_training_curves_write_pngs(tmp_path):
    images = torch.randn(6, 3, 16, 32)
    path = save_figure(camera_grid_figure(images, mirror_back=True, width_inches=6, dpi=50), tmp_path / "cams.png")
    assert mpimg.imread(path).shape[1] == 300
    rows = [
        {"step": step, "loss": 1.0 / (step + 1), "val_iou": step / 10 if step % 3 == 0 else None} for step in range(9)
    ]
    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps(row) for row in rows) + "\n")
    for source in (rows, log):
        curves = mpimg.imread(plot_training_curves(source, tmp_path / "curves.png", dpi=50))
        assert curves.shape[:2] == (150, 400) and curves[..., :3].std() > 0.01
    with pytest.raises(ValueError, match="no numeric metrics"):
        plot_training_curves([{"step": 1}], tmp_path / "empty.png")


def test_qualitative_figure_has_the_expected_size_and_content(tmp_path):
    config = preset("tiny")
    bev = config.bev
    segmentation = np.zeros(bev.shape, np.int64)
    segmentation[50:58, 30:34] = 1
    centerness = np.zeros(bev.shape)
    centerness[54, 32] = 1.0
    offset = np.zeros((2, *bev.shape))
    sample = QualitativeSample(
        torch.randn(6, 3, 64, 128), segmentation, segmentation, segmentation, segmentation, centerness, offset, "demo"
    )
    figure = qualitative_figure([sample, sample], bev, polar_grid=(64, 24, config.max_radius), dpi=40)
    width, height = figure.get_size_inches() * 40
    image = mpimg.imread(save_figure(figure, tmp_path / "q.png"))
    assert image.shape[:2] == (round(height), round(width))
    assert image[..., :3].std() > 0.05
    with pytest.raises(ValueError, match="at least one sample"):
        qualitative_figure([], bev)
