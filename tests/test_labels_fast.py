"""The vectorised label rasteriser equals the implementation before vectorisation bit for bit (the
``"exact"`` convention, which that implementation had; tests/test_labels_paper.py tests the paper's).

The oracle is ``tests/label_reference.py``. Scenes are random (seeded by ``fresh_generator``; replay a
failure with ``POLARBEV_TEST_SEED=<seed>``) and crowded: hundreds of overlapping boxes of every nuScenes
category and visibility token, partly and wholly outside the grid, tiny boxes, clockwise and
counter-clockwise footprints, and boxes whose edges run exactly through cell centres.
"""

from __future__ import annotations

from dataclasses import replace

import label_reference
import numpy as np
import pytest
import torch

from polarbev.config import SETTING1, SETTING2, BEVGridConfig
from polarbev.data.labels import VISIBILITY_MODES, BEVBoxes, footprint_cells, rasterise
from polarbev.data.nuscenes_names import is_vehicle
from polarbev.data.synthetic.tables import CATEGORIES
from polarbev.ops.testing import fresh_generator

SETTING1_HALF_METRE = BEVGridConfig(x_range=(-50.0, 50.0), y_range=(-25.0, 25.0), resolution=0.5)
"""Setting 1's area (100 m x 50 m) at 0.5 m: 200 x 100 cells."""

EXACT_SETTING2 = replace(SETTING2, rasterisation="exact")

GRIDS = {
    name: replace(grid, rasterisation="exact")
    for name, grid in {"setting1": SETTING1, "setting1_0.5m": SETTING1_HALF_METRE, "setting2": SETTING2}.items()
}


def rotated_boxes(rng: np.random.Generator, count: int, grid: BEVGridConfig, sizes: tuple[float, float]) -> np.ndarray:
    """(count, 4, 2) footprints of boxes with random centres (up to 10 m beyond the grid), sizes (metres)
    and yaws."""
    margin = 10.0
    centres = rng.uniform(
        (grid.x_range[0] - margin, grid.y_range[0] - margin),
        (grid.x_range[1] + margin, grid.y_range[1] + margin),
        (count, 2),
    )
    half = rng.uniform(*sizes, (count, 1, 2)) / 2
    yaws = rng.uniform(-np.pi, np.pi, (count, 1))
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]]) * half
    cos, sin = np.cos(yaws), np.sin(yaws)
    x = centres[:, None, 0] + cos * local[..., 0] - sin * local[..., 1]
    y = centres[:, None, 1] + sin * local[..., 0] + cos * local[..., 1]
    return np.stack([x, y], -1)


def cell_centre_boxes(rng: np.random.Generator, count: int, grid: BEVGridConfig) -> np.ndarray:
    """(count, 4, 2) footprints whose corners are cell centres (some beyond the grid): axis-aligned
    rectangles (including one cell wide or long) and 45-degree diamonds, so every edge runs through
    cell centres."""
    num_x, num_y = grid.shape
    low = rng.integers((-8, -8), (num_x + 8, num_y + 8), (count, 2))
    span = rng.integers(0, 12, (count, 1, 2))
    rectangle = np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * span
    diamond = np.array([[0, 0], [1, 1], [0, 2], [-1, 1]]) * span[..., :1]
    corners = low[:, None] + np.where((rng.random(count) < 0.5)[:, None, None], rectangle, diamond)
    origin = np.array([grid.x_range[0], grid.y_range[0]])
    return origin + (corners + 0.5) * grid.resolution


def random_scene(rng: np.random.Generator, grid: BEVGridConfig, count: int) -> BEVBoxes:
    """``count`` boxes: a third ordinary rotated boxes, a sixth tiny (smaller than a cell), a sixth large,
    a sixth on cell-centre lines, the rest copies of earlier boxes (exact overlaps); then shuffled, a
    random half of the footprints listed clockwise."""
    res = grid.resolution
    parts = [
        rotated_boxes(rng, count // 3, grid, (0.5, 6.0)),
        rotated_boxes(rng, count // 6, grid, (0.01 * res, 0.99 * res)),
        rotated_boxes(rng, count // 6, grid, (6.0, 25.0)),
        cell_centre_boxes(rng, count // 6, grid),
    ]
    footprints = np.concatenate(parts)
    copies = footprints[rng.integers(0, len(footprints), count - len(footprints))]
    footprints = np.concatenate([footprints, copies])[rng.permutation(count)]
    clockwise = rng.random(count) < 0.5
    footprints[clockwise] = footprints[clockwise, ::-1]
    vehicles = [name for name in CATEGORIES if is_vehicle(name)]
    others = [name for name in CATEGORIES if not is_vehicle(name)]
    categories = tuple(
        str(rng.choice(vehicles)) if rng.random() < 0.75 else str(rng.choice(others)) for _ in range(count)
    )
    visibility = rng.integers(1, 5, count)
    return BEVBoxes(footprints, categories, visibility)


def assert_bitwise_equal(new: dict[str, torch.Tensor], old: dict[str, torch.Tensor], context: str) -> None:
    assert new.keys() == old.keys(), context
    for key, expected in old.items():
        actual = new[key]
        assert actual.dtype == expected.dtype and actual.shape == expected.shape, f"{key}: {context}"
        same = np.array_equal(actual.numpy().view(np.uint8), expected.numpy().view(np.uint8))
        assert same and torch.equal(actual, expected), (
            f"{key} differs ({int((actual != expected).sum())} cells): {context}"
        )


def test_the_scenes_cover_every_category_and_token() -> None:
    assert any(is_vehicle(name) for name in CATEGORIES) and not all(is_vehicle(name) for name in CATEGORIES)
    _, seed = fresh_generator()
    scene = random_scene(np.random.default_rng(seed), SETTING2, 600)
    assert set(scene.categories) == set(CATEGORIES), f"seed {seed}"
    assert set(scene.visibility.tolist()) == {1, 2, 3, 4}, f"seed {seed}"


@pytest.mark.parametrize("mode", VISIBILITY_MODES)
@pytest.mark.parametrize("grid_name", list(GRIDS))
def test_rasterise_equals_the_reference_on_crowded_scenes(grid_name: str, mode: str) -> None:
    grid = GRIDS[grid_name]
    _, seed = fresh_generator()
    rng = np.random.default_rng(seed)
    for scene_index, count in enumerate((120, 300)):
        scene = random_scene(rng, grid, count)
        context = f"seed {seed} (POLARBEV_TEST_SEED), scene {scene_index}, {grid_name}, mode {mode!r}"
        new = rasterise(scene, grid, mode)
        assert_bitwise_equal(new, label_reference.rasterise(scene, grid, mode), context)
        assert int(new["instance"].max()) > 1, f"the scene drew no instances, proving nothing: {context}"


@pytest.mark.parametrize("grid_name", list(GRIDS))
def test_footprint_cells_equal_the_reference_in_order(grid_name: str) -> None:
    grid = GRIDS[grid_name]
    _, seed = fresh_generator()
    scene = random_scene(np.random.default_rng(seed), grid, 300)
    for index, footprint in enumerate(scene.footprints):
        new, old = footprint_cells(footprint, grid), label_reference.footprint_cells(footprint, grid)
        for actual, expected in zip(new, old, strict=True):
            assert actual.dtype == expected.dtype and np.array_equal(actual, expected), f"seed {seed}, box {index}"


@pytest.mark.parametrize("mode", VISIBILITY_MODES)
def test_degenerate_scenes_equal_the_reference(mode: str) -> None:
    _, seed = fresh_generator()
    rng = np.random.default_rng(seed)
    inside = rotated_boxes(rng, 40, EXACT_SETTING2, (1.0, 5.0))
    scenes = {
        "empty": BEVBoxes(np.zeros((0, 4, 2)), (), np.zeros(0, np.int64)),
        "only non-vehicles": BEVBoxes(inside, ("human.pedestrian.adult",) * 40, rng.integers(1, 5, 40)),
        "only visibility 1": BEVBoxes(inside, ("vehicle.car",) * 40, np.ones(40, np.int64)),
        "all outside": BEVBoxes(inside + np.array([200.0, 0.0]), ("vehicle.truck",) * 40, rng.integers(1, 5, 40)),
        "one box": BEVBoxes(inside[:1], ("vehicle.bus.rigid",), np.array([3])),
        "one box, many times": BEVBoxes(np.repeat(inside[:1], 5, 0), ("vehicle.car",) * 5, np.array([1, 4, 1, 2, 1])),
    }
    for name, scene in scenes.items():
        context = f"seed {seed}, {name}, mode {mode!r}"
        assert_bitwise_equal(
            rasterise(scene, EXACT_SETTING2, mode), label_reference.rasterise(scene, EXACT_SETTING2, mode), context
        )
