"""The paper's label convention (``BEVGridConfig.rasterisation == "paper"``, SPEC section 3): the authors'
(FIERY's) rounded corners filled by ``cv2.fillPoly``.

Hand-placed boxes are checked against cell sets worked out by hand; random boxes against OpenCV itself
(the authors' tool) and against FIERY's centre rule; evaluation label sets take the convention asked for.
Grids are setting 2 unless said otherwise: cell index coordinate i = (x + 50) / 0.5 = 2 x + 100,
j = 2 y + 100, so a corner at (x, y) metres lands on (2 x + 100, 2 y + 100) before rounding. OpenCV rows
are i, its columns j.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from polarbev.ablation.measure import own_label_set
from polarbev.config import SETTING1, SETTING2, BEVGridConfig, preset
from polarbev.data.labels import IGNORE, BEVBoxes, footprint_cells, paper_corners, rasterise
from polarbev.data.transforms import footprint_corners
from polarbev.ops.testing import fresh_generator
from polarbev.training.evaluation import evaluation_label_sets, format_results

SMALL = BEVGridConfig(x_range=(-10.0, 10.0), y_range=(-5.0, 5.0), resolution=0.5)
"""40 x 20 cells, so that many boxes reach across its edges."""

GRIDS = {"setting1": SETTING1, "setting2": SETTING2, "small": SMALL}

CV2_VERSION = tuple(int(part) for part in cv2.__version__.split(".")[:2])
AUTHORS_FILL = CV2_VERSION < (4, 8)
"""Whether this OpenCV fills polygons across the image edge as the authors' 4.5.5 does (opencv/opencv#23076,
in 4.8, aims the fill of an edge that leaves the image along its clipped line)."""


def cell_set(mask: torch.Tensor) -> set[tuple[int, int]]:
    return {tuple(index) for index in torch.nonzero(mask).tolist()}


def rows(spans: dict[int, range]) -> set[tuple[int, int]]:
    """Cells from {x_index: range of y_index}."""
    return {(i, j) for i, span in spans.items() for j in span}


def block(xs: range, ys: range) -> set[tuple[int, int]]:
    return {(i, j) for i in xs for j in ys}


def cars(*footprints: np.ndarray, visibility: tuple[int, ...] | None = None) -> BEVBoxes:
    """Cars with the given (4, 2) footprints (metres), visibility 4 unless given."""
    tokens = visibility or (4,) * len(footprints)
    return BEVBoxes(np.stack(footprints).astype(np.float64), ("vehicle.car",) * len(footprints), np.array(tokens))


def rectangle(x_low: float, x_high: float, y_low: float, y_high: float) -> np.ndarray:
    return np.array([[x_high, y_high], [x_low, y_high], [x_low, y_low], [x_high, y_low]])


def posed(x: float, y: float, length: float, width: float, yaw: float) -> np.ndarray:
    """The footprint (4, 2) of a box centred at (x, y) metres, its length along ``yaw``."""
    return footprint_corners(np.array([[x, y]]), np.array([[length, width]]), np.array([yaw]))[0]


def cells_of(footprint: np.ndarray, grid: BEVGridConfig = SETTING2) -> set[tuple[int, int]]:
    return set(zip(*(index.tolist() for index in footprint_cells(footprint, grid)), strict=True))


def opencv_set(footprint: np.ndarray, grid: BEVGridConfig) -> set[tuple[int, int]]:
    """The authors' cells: FIERY's corner rounding, then ``cv2.fillPoly`` with the corners as (column, row)."""
    start = np.array([grid.x_range[0], grid.y_range[0]]) + grid.resolution / 2
    corners = np.round((footprint - start + grid.resolution / 2) / grid.resolution).astype(np.int32)
    image = np.zeros(grid.shape, np.uint8)
    cv2.fillPoly(image, [corners[:, [1, 0]]], 1)
    return {tuple(index) for index in np.argwhere(image).tolist()}


def test_setting2_is_the_paper_convention_by_default() -> None:
    assert SETTING2.rasterisation == "paper" and SETTING1.rasterisation == "paper"


def test_corners_round_half_to_even() -> None:
    # Ties: x = 8.25 -> i = 116.5 -> 116 (even), x = 8.75 -> 117.5 -> 118, y = -5.25 -> j = 89.5 -> 90,
    # y = -5.75 -> 88.5 -> 88. No ties: x = 8.2 -> 116.4 -> 116, y = -5.3 -> 89.4 -> 89, x = 8.3 -> 116.6 -> 117,
    # y = -5.7 -> 88.6 -> 89.
    corners = paper_corners(np.array([[[8.25, -5.25], [8.75, -5.75], [8.2, -5.3], [8.3, -5.7]]]), SETTING2)
    assert corners.tolist() == [[[116, 90], [118, 88], [116, 89], [117, 89]]]
    # Setting 1 (0.25 m cells, y from -25 m): i = 4 x + 200, j = 4 y + 100.
    assert paper_corners(np.array([[[0.125, 0.375]] * 4]), SETTING1)[0, 0].tolist() == [200, 102]


HAND_CASES = {
    # Corners on cell boundaries: x in [8, 12] -> i 116..124, y in [-6, -4] -> j 88..92; the integer rectangle's
    # boundary is filled too, so 9 x 5 cells where the exact rule has 8 x 4.
    "cell boundaries": (rectangle(8.0, 12.0, -6.0, -4.0), block(range(116, 125), range(88, 93))),
    # Corners half-way: x 8.25 -> 116.5 -> 116, x 9.75 -> 119.5 -> 120, y -5.75 -> 88.5 -> 88, y -5.25 -> 89.5 -> 90.
    "half-way corners": (rectangle(8.25, 9.75, -5.75, -5.25), block(range(116, 121), range(88, 91))),
    # 45 degrees: centre (10, -3.5) -> (120, 93), half-diagonal 1.5 m = 3 cells: corners (117, 93), (120, 90),
    # (123, 93), (120, 96). Lines of slope 1 run through cells only, so |i - 120| + |j - 93| <= 3.
    "45 degrees": (
        posed(10.0, -3.5, 1.5 * math.sqrt(2), 1.5 * math.sqrt(2), math.pi / 4),
        rows({117: range(93, 94), 118: range(92, 95), 119: range(91, 96), 120: range(90, 97)})
        | rows({121: range(91, 96), 122: range(92, 95), 123: range(93, 94)}),
    ),
    # A rectangle along (2, 1) m = (4, 2) cells: corners A (110, 80), B (114, 82), C (113, 84), D (109, 82).
    # Scanline rows 109..113 between the crossings of edges AB (j = 80 + (i - 110) / 2) and DC (j = 82 + (i - 109) / 2),
    # ends included: 109: 82; 110: 80..82; 111: 81..83; 112: 81..83; 113: 82..84 (BC at 84). The 8-connected lines
    # add B (114, 82) and, on AB (steps 0, 0, 1, 1, 2 of j from A) and BC, cells outside the rectangle: (111, 80),
    # (113, 81), (114, 83).
    "sloped edges": (
        posed(5.75, -9.0, math.sqrt(5.0), math.sqrt(1.25), math.atan2(1.0, 2.0)),
        rows({109: range(82, 83), 110: range(80, 83), 111: range(80, 84), 112: range(81, 84)})
        | rows({113: range(81, 85), 114: range(82, 84)}),
    ),
    # A sliver 0.2 m wide: y -5.1 and -4.9 both round to j = 90; the segment (116..124, 90) is drawn (the exact rule
    # gives no cell: no cell centre lies within 0.1 m of y = -5).
    "axis-aligned sliver": (rectangle(8.0, 12.0, -5.1, -4.9), block(range(116, 125), range(90, 91))),
    # A sliver along A (110, 80) -> B (114, 82): the line's cells, j stepping 0, 0, 1, 1, 2 from A (a tie, at i = 111
    # and 113, goes toward the start A), and no scanline cell besides the integer crossings at i = 110, 112.
    "sloped sliver": (
        posed(6.0, -9.5, math.sqrt(5.0), 0.02, math.atan2(1.0, 2.0)),
        {(110, 80), (111, 80), (112, 81), (113, 81), (114, 82)},
    ),
    # Across the grid corner: x in [-52, -48] -> i -4..4, y in [-51, -49] -> j -2..2: the cells of the grid only.
    "grid corner": (rectangle(-52.0, -48.0, -51.0, -49.0), block(range(0, 5), range(0, 3))),
    # Across the grid edge with a sloped edge: corners (i, j) (-2, 10), (3, 14), (3, 18), (-2, 18). The scanline
    # crossings of the sloped edge, j = 10 + 4 (i + 2) / 5 = 11.6, 12.4, 13.2 at i = 0, 1, 2, start the rows at
    # 12, 13, 14 up to j = 18; row 3 is the bottom edge, 14..18. OpenCV clips the sloped line to row 0 first:
    # j = 10 + trunc(2 * 4 / 5) = 11, then draws (0, 11) .. (3, 14) at 45 degrees: (0, 11), (1, 12), (2, 13).
    "clipped sloped edge": (
        np.array([[-51.0, -45.0], [-48.5, -43.0], [-48.5, -41.0], [-51.0, -41.0]]),
        rows({0: range(11, 19), 1: range(12, 19), 2: range(13, 19), 3: range(14, 19)}),
    ),
    # Wholly outside: nothing.
    "outside": (rectangle(60.0, 64.0, -1.0, 1.0), set()),
}


@pytest.mark.parametrize("case", list(HAND_CASES))
def test_hand_placed_boxes_fill_the_cells_worked_out_by_hand(case: str) -> None:
    footprint, expected = HAND_CASES[case]
    assert cells_of(footprint) == expected
    assert cells_of(footprint[::-1]) == expected, "clockwise corners"
    targets = rasterise(cars(footprint), SETTING2)
    assert cell_set(targets["instance"] == 1) == expected == cell_set(targets["segmentation"] == 1)
    assert cell_set(targets["visibility"] == 4) == expected


def random_footprints(rng: np.random.Generator, count: int, grid: BEVGridConfig, margin: float) -> np.ndarray:
    """(count, 4, 2) footprints with centres up to ``margin`` metres beyond the grid: car-sized, large, slivers
    (width 0..0.1 cell) and points (both sides 0..0.1 cell), at any yaw; a random half listed clockwise."""
    res = grid.resolution
    centres = rng.uniform(
        (grid.x_range[0] - margin, grid.y_range[0] - margin),
        (grid.x_range[1] + margin, grid.y_range[1] + margin),
        (count, 2),
    )
    kind = rng.integers(0, 4, count)
    lengths = np.select(
        [kind == 0, kind == 1, kind == 2],
        [rng.uniform(3.5, 6.0, count), rng.uniform(6.0, 20.0, count), rng.uniform(0.5, 8.0, count)],
        rng.uniform(0.0, 0.1 * res, count),
    )
    widths = np.select(
        [kind == 0, kind == 1],
        [rng.uniform(1.5, 2.2, count), rng.uniform(2.0, 4.0, count)],
        rng.uniform(0.0, 0.1 * res, count),
    )
    footprints = footprint_corners(centres, np.stack([lengths, widths], 1), rng.uniform(-np.pi, np.pi, count))
    clockwise = rng.random(count) < 0.5
    footprints[clockwise] = footprints[clockwise, ::-1]
    return footprints


def inside_image(footprint: np.ndarray, grid: BEVGridConfig) -> bool:
    corners = paper_corners(footprint[None], grid)[0]
    return bool(((corners >= 0) & (corners < grid.shape)).all())


@pytest.mark.parametrize("grid_name", list(GRIDS))
def test_random_boxes_equal_cv2_fill_poly(grid_name: str) -> None:
    grid = GRIDS[grid_name]
    _, seed = fresh_generator()
    footprints = random_footprints(np.random.default_rng(seed), 2000, grid, margin=0.0)
    inside = [footprint for footprint in footprints if inside_image(footprint, grid)][:400]
    assert len(inside) == 400, f"seed {seed}: too few boxes inside the grid to prove anything"
    for index, footprint in enumerate(inside):
        assert cells_of(footprint, grid) == opencv_set(footprint, grid), (
            f"seed {seed} (POLARBEV_TEST_SEED), box {index}"
        )


@pytest.mark.skipif(not AUTHORS_FILL, reason=f"OpenCV {cv2.__version__} fills across the image edge unlike 4.5.5")
@pytest.mark.parametrize("grid_name", list(GRIDS))
def test_boxes_across_the_grid_edge_equal_the_authors_opencv(grid_name: str) -> None:
    grid = GRIDS[grid_name]
    _, seed = fresh_generator()
    footprints = random_footprints(np.random.default_rng(seed), 600, grid, margin=5.0)
    across = [footprint for footprint in footprints if not inside_image(footprint, grid)]
    assert len(across) > 50, f"seed {seed}: too few boxes across the grid's edge to prove anything"
    for index, footprint in enumerate(across):
        assert cells_of(footprint, grid) == opencv_set(footprint, grid), (
            f"seed {seed} (POLARBEV_TEST_SEED), box {index}"
        )


def fiery_targets(footprints: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """FIERY's instance map (box k + 1 filled in box order, later boxes over earlier ones), its offset
    (2, X, Y) float32 by ``convert_instance_mask_to_center_and_offset_label``'s rule (the centre
    ``x[mask].mean().round()`` in float32, offset = centre - cell, 255 outside instances) and the centres
    (N, 2) in id order."""
    start = np.array([grid.x_range[0], grid.y_range[0]]) + grid.resolution / 2
    instance = np.zeros(grid.shape)
    for k, footprint in enumerate(footprints):
        corners = np.round((footprint - start + grid.resolution / 2) / grid.resolution).astype(np.int32)
        cv2.fillPoly(instance, [corners[:, [1, 0]]], k + 1)
    x, y = np.meshgrid(*(np.arange(size, dtype=np.float32) for size in grid.shape), indexing="ij")
    offset = np.full((2, *grid.shape), IGNORE, np.float32)
    centres = []
    for value in np.unique(instance[instance > 0]):
        mask = instance == value
        centre = np.round(x[mask].mean(dtype=np.float32)), np.round(y[mask].mean(dtype=np.float32))
        offset[0, mask], offset[1, mask] = centre[0] - x[mask], centre[1] - y[mask]
        centres.append(centre)
    return instance.astype(np.int64), offset, np.array(centres, np.int64)


@pytest.mark.parametrize("grid_name", ["setting1", "setting2"])
def test_crowded_scenes_equal_fierys_labels(grid_name: str) -> None:
    grid = GRIDS[grid_name]
    _, seed = fresh_generator()
    rng = np.random.default_rng(seed)
    footprints = [f for f in random_footprints(rng, 400, grid, margin=-2.0) if inside_image(f, grid)]
    footprints = np.stack(footprints + footprints[:40])  # exact overlaps too
    targets = rasterise(cars(*footprints), grid)
    instance, offset, centres = fiery_targets(footprints, grid)
    context = f"seed {seed} (POLARBEV_TEST_SEED)"
    # FIERY's ids are box numbers; ours are renumbered 1..N in box order over the boxes that keep a cell.
    survivors = np.unique(instance[instance > 0])
    renumbered = np.searchsorted(survivors, instance) + 1
    assert np.array_equal(targets["instance"].numpy(), np.where(instance > 0, renumbered, 0)), context
    assert np.array_equal(targets["offset"].numpy(), offset), context
    assert bool((targets["centerness"][0][tuple(centres.T)] == 1.0).all()), context
    assert len(survivors) > 100, context


def test_paper_cells_are_about_a_third_more_and_half_a_cell_shifted() -> None:
    _, seed = fresh_generator()
    rng = np.random.default_rng(seed)
    count = 400
    centres = rng.uniform(-40.0, 40.0, (count, 2))
    sizes = np.stack([rng.uniform(3.5, 5.5, count), rng.uniform(1.6, 2.1, count)], 1)  # cars
    footprints = footprint_corners(centres, sizes, rng.uniform(-np.pi, np.pi, count))
    exact_grid = replace(SETTING2, rasterisation="exact")
    paper_cells = [cells_of(footprint) for footprint in footprints]
    exact_cells = [cells_of(footprint, exact_grid) for footprint in footprints]
    ratio = sum(map(len, paper_cells)) / sum(map(len, exact_cells))
    iou = np.mean([len(p & e) / len(p | e) for p, e in zip(paper_cells, exact_cells, strict=True)])
    shift = np.mean(
        [np.mean(list(p), 0) - np.mean(list(e), 0) for p, e in zip(paper_cells, exact_cells, strict=True)], 0
    )
    context = f"seed {seed}: {ratio:.3f} times the cells, IoU {iou:.3f}, shift {shift}"
    assert 1.3 < ratio < 1.45 and 0.6 < iou < 0.75, context
    assert np.allclose(shift, 0.5, atol=0.05), context


def test_instance_centre_is_the_mean_cell_rounded_half_to_even() -> None:
    # x in [8.5, 10] -> i 117..120, y in [-5.5, -4] -> j 89..92: mean (118.5, 90.5), rounded half to even (118, 90)
    # (half up would give (119, 91)).
    targets = rasterise(cars(rectangle(8.5, 10.0, -5.5, -4.0)), SETTING2)
    assert cell_set(targets["instance"] == 1) == block(range(117, 121), range(89, 93))
    centerness, offset = targets["centerness"][0], targets["offset"]
    assert cell_set(centerness == 1.0) == {(118, 90)}
    assert offset[:, 117, 89].tolist() == [1.0, 1.0] and offset[:, 120, 92].tolist() == [-2.0, -2.0]
    assert centerness[120, 92].item() == pytest.approx(math.exp(-8.0 / 9.0), rel=1e-6)
    assert centerness[130, 90].item() == pytest.approx(math.exp(-144.0 / 9.0), rel=1e-5)
    assert bool((offset[:, targets["instance"] == 0] == IGNORE).all())
    # The exact convention's centre is the unrounded mean: i 117..119, j 89..91 (centres in the box), mean (118, 90).
    # The exact convention's centre is the mean cell unrounded: x in [8.5, 10.5] and y in [-5.5, -3.5] hold the
    # centres of i 117..120, j 89..92, mean (118.5, 90.5).
    exact = rasterise(cars(rectangle(8.5, 10.5, -5.5, -3.5)), replace(SETTING2, rasterisation="exact"))
    assert exact["offset"][:, 117, 89].tolist() == [1.5, 1.5]


CAR = rectangle(8.0, 12.0, -6.0, -4.0)
"""Paper cells i 116..124, j 88..92 (see HAND_CASES)."""
CAR_CELLS = block(range(116, 125), range(88, 93))
FAINT = rectangle(-12.0, -8.0, 9.0, 11.0)
"""x -12..-8 -> i 76..84, y 9..11 -> j 118..122."""
FAINT_CELLS = block(range(76, 85), range(118, 123))


def test_visibility_modes() -> None:
    sample = cars(CAR, FAINT, visibility=(4, 1))
    masked, kept, ignored = (rasterise(sample, SETTING2, mode) for mode in ("mask", "keep", "ignore"))
    assert cell_set(masked["segmentation"] == 1) == CAR_CELLS and not cell_set(masked["segmentation"] == IGNORE)
    assert cell_set(masked["visibility"] != IGNORE) == CAR_CELLS
    assert cell_set(kept["instance"] == 2) == FAINT_CELLS and cell_set(kept["visibility"] == 1) == FAINT_CELLS
    assert cell_set(ignored["segmentation"] == 1) == CAR_CELLS
    assert cell_set(ignored["segmentation"] == IGNORE) == FAINT_CELLS == cell_set(ignored["visibility"] == 1)
    assert cell_set(ignored["instance"] > 0) == CAR_CELLS
    assert bool((ignored["offset"][:, 76:85, 118:123] == IGNORE).all())


def test_later_boxes_overwrite_earlier_ones_on_shared_boundary_cells() -> None:
    # x 12..14 -> i 124..128: the integer rectangles of boxes that touch share row i = 124; the later box takes it.
    behind = rectangle(12.0, 14.0, -6.0, -4.0)
    hidden = rectangle(9.5, 10.5, -5.5, -4.5)  # i 119..121, j 89..91: under CAR
    faint_on_top = rectangle(9.0, 11.0, -5.5, -4.5)  # i 118..122, j 89..91, visibility 1
    targets = rasterise(cars(hidden, CAR, behind, faint_on_top, visibility=(4, 4, 3, 1)), SETTING2, "ignore")
    assert sorted(torch.unique(targets["instance"]).tolist()) == [0, 1, 2]
    assert cell_set(targets["instance"] == 1) == block(range(116, 124), range(88, 93))
    assert cell_set(targets["instance"] == 2) == block(range(124, 129), range(88, 93))
    assert cell_set(targets["visibility"] == 3) == block(range(124, 129), range(88, 93))
    assert cell_set(targets["segmentation"] == IGNORE) == set()  # a faint box never overwrites a kept one
    first_on_top = rasterise(cars(behind, CAR), SETTING2)
    assert cell_set(first_on_top["instance"] == 2) == CAR_CELLS
    assert cell_set(first_on_top["instance"] == 1) == block(range(125, 129), range(88, 93))


def test_empty_and_non_vehicle_samples() -> None:
    empty = BEVBoxes(np.zeros((0, 4, 2)), (), np.zeros(0, np.int64))
    assert int(rasterise(empty, SETTING1)["segmentation"].sum()) == 0
    people = BEVBoxes(CAR[None], ("human.pedestrian.adult",), np.array([4]))
    assert int(rasterise(people, SETTING2)["instance"].sum()) == 0


def test_evaluation_label_sets_take_a_convention_and_compare_grids_by_their_cells() -> None:
    for name in ("default", "ablation/rectangular"):
        config = preset(name)
        exact_model = replace(config, bev=replace(config.bev, rasterisation="exact"))
        paper_sets, exact_sets = evaluation_label_sets(config), evaluation_label_sets(exact_model)
        assert list(exact_sets) == list(paper_sets) and "model/mask" not in exact_sets, name  # setting 2's cells
        assert {grid.rasterisation for grid, _ in paper_sets.values()} == {"paper"}, name
        assert {grid.rasterisation for grid, _ in exact_sets.values()} == {"exact"}, name
        chosen = evaluation_label_sets(exact_model, rasterisation="paper")
        assert {grid.rasterisation for grid, _ in chosen.values()} == {"paper"}, name
        assert own_label_set(exact_model) == own_label_set(config) == "setting2/mask", name
    scores = {"iou": 0.5, "pq": 0.25, "sq": 0.5, "rq": 0.5}
    table = format_results({"setting2/mask": {**scores, "labels": "exact"}, "setting1/keep": scores})
    assert table.splitlines()[2:] == [
        "| setting2 | with masking | 50.0 | 25.0 | 50.0 | 50.0 | exact |",
        "| setting1 | without masking | 50.0 | 25.0 | 50.0 | 50.0 | unrecorded |",
    ]
