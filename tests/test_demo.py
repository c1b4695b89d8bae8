"""``polarbev demo`` end to end on CPU with small settings: dataset, short training, figure, scores."""

import matplotlib.image as mpimg
import numpy as np
import pytest

from polarbev.cli import main
from polarbev.demo import COMPLETE_MARKER, DatasetSpec, cache_root, spread_indices

pytestmark = pytest.mark.slow


def test_cache_root_prefers_the_option_then_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("POLARBEV_CACHE", str(tmp_path / "env"))
    assert cache_root() == tmp_path / "env"
    assert cache_root(tmp_path / "option") == tmp_path / "option"


def test_shown_samples_are_spread_over_the_split():
    assert spread_indices(10, 2) == [0, 9]
    assert spread_indices(10, 3) == [0, 4, 9]
    assert spread_indices(1, 3) == [0] and spread_indices(5, 1) == [0]


def test_demo_trains_predicts_and_draws_the_figure(tmp_path, capsys):
    output = tmp_path / "demo.png"
    args = ["demo", "--cache-dir", str(tmp_path / "cache"), "--output", str(output), "--device", "cpu"]
    args += ["--scenes", "2", "--samples-per-scene", "2", "--steps", "2", "--samples", "2", "--workers", "1"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "vehicle IoU" in printed and "PQ" in printed and "FPS" in printed
    image = mpimg.imread(output)[..., :3]
    # Two samples of 2 x 6 panels: 18.4 x 4.55 inches each at 100 dpi (tiny preset: 64 x 128 images, 80 x 80 BEV).
    assert image.shape == (910, 1840, 3)
    assert image.std() > 0.1
    colours = np.unique((image * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 500, "camera views, maps and overlays should give many distinct colours"

    spec = DatasetSpec(scenes=2, samples_per_scene=2)
    dataroot = tmp_path / "cache" / "synthetic-demo" / spec.key
    assert (dataroot / COMPLETE_MARKER).is_file()
    checkpoint = tmp_path / "cache" / "demo-runs" / spec.key / "last.pt"
    again = tmp_path / "again.png"
    rerun = ["demo", "--cache-dir", str(tmp_path / "cache"), "--output", str(again), "--checkpoint", str(checkpoint)]
    assert main([*rerun, "--scenes", "2", "--samples-per-scene", "2", "--samples", "1", "--device", "cpu"]) == 0
    assert "reusing the synthetic dataset" in capsys.readouterr().out
    assert mpimg.imread(again).shape[:2] == (455, 1840)
