"""The ``ablation/*`` presets: each builds, runs forward and backward, and has the paper's size."""

from dataclasses import replace

import pytest
import torch

from polarbev import PolarBEV
from polarbev import config as cfg
from polarbev.geometry import ring_rig_lidar2img
from polarbev.model.summary import parameter_breakdown

ABLATION_PRESETS = sorted(name for name in cfg.PRESETS if name.startswith("ablation/"))

PAPER_PARAMETERS_M = {
    "ablation/T1": 7.3,
    "ablation/T2": 7.4,
    "ablation/T3": 7.5,
    "ablation/T6": 7.8,
    **{f"ablation/ang{bins}": 7.5 for bins in (50, 100, 200, 400, 600)},
    **{f"ablation/rad{bins}": 7.5 for bins in (50, 100, 142)},
}
"""Millions of parameters in the paper's iteration table (7.3 / 7.4 / 7.5 / 7.8 M) and resolution
table (7.5 / 7.6 M, which row has which is not given; every row of ours, 7.46-7.53 M, is checked against
7.5), within 0.05 M (deep-supervision heads included)."""


def test_every_ablation_row_has_a_preset_on_the_papers_ablation_base():
    assert {f"ablation/{row}" for row in cfg.ABLATION_VARIANTS} == set(ABLATION_PRESETS)
    base = cfg.preset("ablation/polar")
    assert base.bev == cfg.SETTING2 and base.image == cfg.IMAGE_224x480
    assert base.model.num_iterations == 3 and base.query_shape == (400, 100)
    for alias in ("ablation/ang400", "ablation/rad100", "ablation/T3"):
        assert cfg.preset(alias) == base
    assert cfg.preset("ablation/rectangular").grid.kind == "rectangular"
    assert cfg.preset("ablation/depth").model.view_transform == "depth"
    assert not cfg.preset("ablation/no_ring_conv").wraps
    assert not cfg.preset("ablation/no_ped").model.decomposed_embedding
    assert cfg.preset("ablation/ang50").query_shape == (50, 100)
    assert cfg.preset("ablation/rad142").query_shape == (400, 142)
    assert cfg.preset("ablation/T6").model.num_iterations == 6


def test_ablation_rows_apply_to_any_base():
    small = cfg.ablation_config("ang200", cfg.tiny())
    assert small.query_shape == (200, 100) and small.image == cfg.tiny().image
    with pytest.raises(KeyError, match="unknown ablation row"):
        cfg.ablation_config("ang300")


@pytest.mark.parametrize("name", sorted(PAPER_PARAMETERS_M))
def test_parameter_counts_match_the_papers_tables(name):
    with torch.device("meta"):
        model = PolarBEV(cfg.preset(name))
    millions = parameter_breakdown(model)["total"] / 1e6
    assert abs(millions - PAPER_PARAMETERS_M[name]) <= 0.05, f"{name}: {millions:.3f} M"


def distinct_presets() -> list[str]:
    """One preset name per distinct configuration (aliases of the base run once)."""
    seen: dict[cfg.PolarBEVConfig, str] = {}
    for name in ABLATION_PRESETS:
        seen.setdefault(cfg.preset(name), name)
    return sorted(seen.values())


@pytest.mark.parametrize("name", distinct_presets())
def test_each_ablation_preset_runs_forward_and_backward(name):
    """The preset's whole network on 64x128 images (the BEV side, the part the rows change, at its
    full size: grid, transform, iterations, ring convs); every trainable parameter gets a gradient."""
    torch.manual_seed(0)
    config = replace(cfg.preset(name), image=cfg.ImageConfig(height=64, width=128))
    model = PolarBEV(config)
    lidar2img = ring_rig_lidar2img(6, (64, 128)).unsqueeze(0)
    outputs = model(torch.randn(1, 6, 3, 64, 128), lidar2img)
    assert outputs["segmentation"].shape == (1, 2, 200, 200)
    maps = [outputs, *outputs["auxiliary"]]  # the main heads and the deep-supervision heads
    loss = sum(m["segmentation"].square().mean() + m["offset"].abs().mean() + m["centerness"].mean() for m in maps)
    loss.backward()
    assert torch.isfinite(loss)
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"{name}: parameters without a gradient: {missing[:5]}"
