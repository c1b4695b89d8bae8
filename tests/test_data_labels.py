"""BEV label rasterisation on hand-built boxes (SPEC section 3), in the ``"exact"`` convention
(tests/test_labels_paper.py tests the paper's)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from shapely.geometry import Point, Polygon

from polarbev import config
from polarbev.config import BEVGridConfig
from polarbev.data.labels import IGNORE, BEVBoxes, footprint_cells, rasterise
from polarbev.geometry import cartesian_cell_centres

SETTING1 = replace(config.SETTING1, rasterisation="exact")
SETTING2 = replace(config.SETTING2, rasterisation="exact")


def boxes(*specs: tuple[float, float, float, float, float, str, int]) -> BEVBoxes:
    """Boxes from (x, y, length, width, yaw, category, visibility) tuples."""
    x, y, length, width, yaw, category, visibility = zip(*specs, strict=True)
    return BEVBoxes.from_poses(np.stack([x, y], 1), np.stack([length, width], 1), yaw, category, visibility)


def cell_set(mask: torch.Tensor) -> set[tuple[int, int]]:
    return {tuple(index) for index in torch.nonzero(mask).tolist()}


def block(xs: range, ys: range) -> set[tuple[int, int]]:
    return {(i, j) for i in xs for j in ys}


CAR = (10.0, -5.0, 4.0, 2.0, 0.0, "vehicle.car", 4)
"""A 4 m x 2 m car spanning x in [8, 12], y in [-6, -4] metres."""


@pytest.mark.parametrize(
    ("grid", "xs", "ys"),
    [
        # setting 2: cell i has its centre at -50 + (i + 0.5) * 0.5; centres in [8, 12] are i = 116..123.
        (SETTING2, range(116, 124), range(88, 92)),
        # setting 1: centre -50 + (i + 0.5) * 0.25 in [8, 12] -> i = 232..247; y: -25 + (j + 0.5) * 0.25 -> 76..83.
        (SETTING1, range(232, 248), range(76, 84)),
    ],
)
def test_known_box_fills_exactly_the_expected_cells(grid: BEVGridConfig, xs: range, ys: range) -> None:
    targets = rasterise(boxes(CAR), grid, "mask")
    assert targets["segmentation"].shape == grid.shape
    assert cell_set(targets["segmentation"] == 1) == block(xs, ys)
    assert cell_set(targets["instance"] == 1) == block(xs, ys)
    assert cell_set(targets["visibility"] == 4) == block(xs, ys)
    assert int((targets["visibility"] != IGNORE).sum()) == len(xs) * len(ys)


def test_edges_through_cell_centres_are_inside_and_a_hair_less_is_not() -> None:
    # x in [8.25, 9.25] and y in [-5.75, -5.25]: every edge runs through setting-2 cell centres
    # (x centres 8.25, 8.75, 9.25 are i = 116..118; y centres -5.75, -5.25 are j = 88, 89).
    on_edges = boxes((8.75, -5.5, 1.0, 0.5, 0.0, "vehicle.car", 4))
    assert cell_set(rasterise(on_edges, SETTING2)["instance"] == 1) == block(range(116, 119), range(88, 90))
    shorter = boxes((8.75, -5.5, 1.0 - 2e-6, 0.5, 0.0, "vehicle.car", 4))
    assert cell_set(rasterise(shorter, SETTING2)["instance"] == 1) == {(117, 88), (117, 89)}
    between_centres = boxes((8.5, -5.5, 0.4, 0.4, 0.0, "vehicle.car", 4))
    ix, iy = footprint_cells(between_centres.footprints[0], SETTING2)
    assert ix.size == 0 and iy.size == 0
    assert int(rasterise(between_centres, SETTING2)["instance"].max()) == 0


def test_rotated_boxes_match_a_point_in_polygon_oracle() -> None:
    rng = np.random.default_rng(0)
    centres = cartesian_cell_centres(SETTING1, torch.float64).reshape(-1, 2).numpy()
    for _ in range(20):
        spec = (
            *rng.uniform((-40, -18), (40, 18)),
            *rng.uniform(0.5, 12.0, 2),
            rng.uniform(-math.pi, math.pi),
            "vehicle.car",
            4,
        )
        box = boxes(spec)
        polygon = Polygon(box.footprints[0])
        near = np.abs(centres - spec[:2]).max(axis=1) < 8.0
        inside = {
            tuple(np.unravel_index(k, SETTING1.shape))
            for k in np.flatnonzero(near)
            if polygon.covers(Point(centres[k]))
        }
        ix, iy = footprint_cells(box.footprints[0], SETTING1)
        assert set(zip(ix.tolist(), iy.tolist(), strict=True)) == inside
        assert inside, "the oracle found no cell; the test would prove nothing"


def test_centre_centerness_and_offsets() -> None:
    targets = rasterise(boxes(CAR), SETTING2)
    centerness, offset = targets["centerness"][0], targets["offset"]
    # The instance covers i = 116..123, j = 88..91: its mean cell is (119.5, 89.5).
    peak = math.exp(-0.5 / 9.0)
    assert torch.isclose(centerness.max(), torch.tensor(peak))
    assert cell_set(centerness == centerness.max()) == block(range(119, 121), range(89, 91))
    assert centerness[130, 89].item() == pytest.approx(math.exp(-(10.5**2 + 0.5**2) / 9.0), rel=1e-5)
    assert offset[:, 116, 88].tolist() == [3.5, 1.5]
    assert offset[:, 123, 91].tolist() == [-3.5, -1.5]
    outside = targets["instance"] == 0
    assert bool((offset[:, outside] == IGNORE).all())
    assert targets["centerness"].dtype == torch.float32 and targets["offset"].dtype == torch.float32
    assert targets["segmentation"].dtype == torch.int64 and targets["instance"].dtype == torch.int64


def test_later_boxes_overwrite_and_ids_stay_contiguous() -> None:
    hidden = (10.0, -5.0, 1.0, 1.0, 0.0, "vehicle.car", 4)  # entirely under the next box
    other = (-20.0, 20.0, 4.0, 2.0, 0.5, "vehicle.truck", 3)
    targets = rasterise(boxes(hidden, CAR, other), SETTING2)
    assert sorted(torch.unique(targets["instance"]).tolist()) == [0, 1, 2]
    assert cell_set(targets["instance"] == 1) == block(range(116, 124), range(88, 92))
    assert cell_set(targets["visibility"] == 3) == cell_set(targets["instance"] == 2)


def test_visibility_one_vehicle_per_mode() -> None:
    faint = (-10.0, 10.0, 4.0, 2.0, 0.0, "vehicle.car", 1)
    faint_cells = block(range(76, 84), range(118, 122))
    sample = boxes(CAR, faint)
    masked, kept, ignored = (rasterise(sample, SETTING2, mode) for mode in ("mask", "keep", "ignore"))
    car_cells = block(range(116, 124), range(88, 92))

    assert cell_set(masked["segmentation"] == 1) == car_cells
    assert cell_set(masked["segmentation"] == IGNORE) == set()
    assert cell_set(masked["visibility"] != IGNORE) == car_cells

    assert cell_set(kept["segmentation"] == 1) == car_cells | faint_cells
    assert cell_set(kept["instance"] == 2) == faint_cells
    assert cell_set(kept["visibility"] == 1) == faint_cells

    assert cell_set(ignored["segmentation"] == 1) == car_cells
    assert cell_set(ignored["segmentation"] == IGNORE) == faint_cells
    assert cell_set(ignored["instance"] > 0) == car_cells
    assert cell_set(ignored["visibility"] == 1) == faint_cells
    assert bool((ignored["offset"][:, 76:84, 118:122] == IGNORE).all())
    assert ignored["centerness"][0, 80, 120].item() < 1e-10


def test_ignored_vehicle_under_a_kept_vehicle_stays_a_vehicle() -> None:
    faint_on_top = (10.0, -5.0, 2.0, 1.0, 0.0, "vehicle.car", 1)
    targets = rasterise(boxes(CAR, faint_on_top), SETTING2, "ignore")
    assert cell_set(targets["segmentation"] == 1) == block(range(116, 124), range(88, 92))
    assert int((targets["visibility"] == 4).sum()) == 32


@pytest.mark.parametrize("mode", ["mask", "keep", "ignore"])
def test_pedestrians_and_clutter_never_appear(mode: str) -> None:
    sample = boxes(
        (10.0, -5.0, 0.7, 0.7, 0.0, "human.pedestrian.adult", 4),
        (0.0, 3.0, 0.7, 0.7, 0.0, "human.pedestrian.adult", 1),
        (5.0, 5.0, 2.0, 0.5, 0.3, "movable_object.barrier", 4),
        (6.0, 6.0, 0.4, 0.4, 0.0, "movable_object.trafficcone", 2),
    )
    targets = rasterise(sample, SETTING2, mode)
    assert int(targets["segmentation"].abs().sum()) == 0
    assert int(targets["instance"].abs().sum()) == 0
    assert float(targets["centerness"].abs().sum()) == 0.0
    assert bool((targets["offset"] == IGNORE).all()) and bool((targets["visibility"] == IGNORE).all())


def test_boxes_outside_the_grid_and_empty_samples() -> None:
    far = (80.0, 0.0, 4.0, 2.0, 0.0, "vehicle.car", 4)
    edge = (-50.0, -50.0, 4.0, 2.0, 0.0, "vehicle.car", 4)  # centred on the grid corner: a quarter is inside
    targets = rasterise(boxes(far, edge), SETTING2)
    assert cell_set(targets["instance"] == 1) == block(range(0, 4), range(0, 2))
    empty = BEVBoxes(np.zeros((0, 4, 2)), (), np.zeros(0, np.int64))
    assert int(rasterise(empty, SETTING1)["segmentation"].sum()) == 0


def test_bad_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="visibility mode"):
        rasterise(boxes(CAR), SETTING2, "hide")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="footprints must be"):
        BEVBoxes(np.zeros((2, 4, 2)), ("vehicle.car",), np.ones(1, np.int64))
    with pytest.raises(ValueError, match=r"visibility tokens must be 1\.\.4"):
        boxes((0.0, 0.0, 1.0, 1.0, 0.0, "vehicle.car", 0))
