"""The ground of a synthetic scene: a road-frame texture for the cameras and the map raster.

The texture covers the road frame rectangle ``s_range x [-l_extent, l_extent]`` at
:data:`TEXTURE_RESOLUTION` metres per pixel; column ``c`` and row ``r`` (continuous, pixel
edges at integers) are the road point ``(s_range[0] + c * res, l_extent - r * res)``. Arrays are
RGB uint8 (H, W, 3).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from polarbev.data.synthetic.scene import RoadLayout, ScenePlan

TEXTURE_RESOLUTION = 0.1
MAP_RESOLUTION = 0.1
"""nuScenes map masks are stored at 0.1 m per pixel."""

ASPHALT = (72, 72, 75)
CONCRETE = (172, 170, 164)
GRASS = (92, 118, 58)
WHITE = (225, 225, 220)
YELLOW = (215, 180, 60)
KERB = (200, 198, 192)


def texture_from_road(layout: RoadLayout) -> np.ndarray:
    """(3, 3) map from road (s, l, 1) to continuous texture (column, row, 1)."""
    res = TEXTURE_RESOLUTION
    return np.array([[1 / res, 0.0, -layout.s_range[0] / res], [0.0, -1 / res, layout.l_extent / res], [0, 0, 1.0]])


def _noise(rng: np.random.Generator, shape: tuple[int, int], cell: int, amplitude: float) -> np.ndarray:
    """Smooth value noise (H, W) float32 with features of about ``cell`` pixels."""
    small = rng.standard_normal((shape[0] // cell + 2, shape[1] // cell + 2)).astype(np.float32)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC) * amplitude


class _Painter:
    """Fills road-frame rectangles of a texture."""

    def __init__(self, layout: RoadLayout, image: np.ndarray, rng: np.random.Generator) -> None:
        self.layout, self.image, self.rng = layout, image, rng

    def rect(self, s: tuple[float, float], l: tuple[float, float], colour: tuple[int, ...], grain: float = 0.0) -> None:
        res, layout = TEXTURE_RESOLUTION, self.layout
        c0, c1 = (round((v - layout.s_range[0]) / res) for v in s)
        r0, r1 = (round((layout.l_extent - v) / res) for v in (l[1], l[0]))
        c0, r0 = max(c0, 0), max(r0, 0)
        c1, r1 = min(c1, self.image.shape[1]), min(r1, self.image.shape[0])
        if c1 <= c0 or r1 <= r0:
            return
        patch = np.broadcast_to(np.asarray(colour, np.float32), (r1 - r0, c1 - c0, 3))
        if grain:
            patch = patch + self.rng.standard_normal((r1 - r0, c1 - c0, 1), dtype=np.float32) * grain
        self.image[r0:r1, c0:c1] = patch


def ground_texture(plan: ScenePlan) -> np.ndarray:
    """The scene's ground (H, W, 3) RGB uint8: grass, sidewalks with joints, asphalt with lane
    markings, kerbs, an optional cross street with zebra crossings."""
    layout = plan.layout
    rng = np.random.default_rng([plan.seed, plan.index, 1])
    res = TEXTURE_RESOLUTION
    shape = (round(2 * layout.l_extent / res), round((layout.s_range[1] - layout.s_range[0]) / res))
    image = np.empty((*shape, 3), np.float32)
    paint = _Painter(layout, image, rng)
    s_all, l_all = layout.s_range, (-layout.l_extent, layout.l_extent)
    paint.rect(s_all, l_all, GRASS, 6.0)
    image += _noise(rng, shape, 40, 14.0)[..., None] * np.array([0.8, 1.0, 0.5], np.float32)
    cross = layout.cross_s
    for side in (1, -1):
        walk = sorted((side * layout.kerb, side * layout.sidewalk_edge))
        paint.rect(s_all, (walk[0], walk[1]), CONCRETE, 5.0)
        if cross is not None:
            for edge in (1, -1):
                band = sorted((cross + edge * layout.cross_width / 2, cross + edge * (layout.cross_width / 2 + 3.0)))
                far = sorted((side * layout.kerb, side * layout.l_extent))
                paint.rect((band[0], band[1]), (far[0], far[1]), CONCRETE, 5.0)
    joints = np.arange(math.ceil(s_all[0] / 1.5), math.floor(s_all[1] / 1.5)) * 1.5
    for side in (1, -1):
        walk = sorted((side * layout.kerb, side * layout.sidewalk_edge))
        for s in joints:
            if not layout.in_cross_street(s):
                paint.rect((s, s + 0.05), (walk[0], walk[1]), (140, 138, 133))
    paint.rect(s_all, (-layout.kerb, layout.kerb), ASPHALT, 4.0)
    if cross is not None:
        paint.rect((cross - layout.cross_width / 2, cross + layout.cross_width / 2), l_all, ASPHALT, 4.0)
    road = np.zeros(shape, bool)
    road[round((layout.l_extent - layout.kerb) / res) : round((layout.l_extent + layout.kerb) / res)] = True
    image[road] += _noise(rng, shape, 25, 7.0)[road][:, None]
    _markings(paint, layout)
    return np.clip(image, 0, 255).astype(np.uint8)


def _markings(paint: _Painter, layout: RoadLayout) -> None:
    """Lane lines, kerbs and zebra crossings (interrupted by the cross street)."""
    s_lo, s_hi = layout.s_range
    cross = layout.cross_s
    pieces = [(s_lo, s_hi)]
    if cross is not None:
        gap = layout.cross_width / 2 + 4.0
        pieces = [(s_lo, cross - gap), (cross + gap, s_hi)]
    for s0, s1 in pieces:
        for offset in (-0.12, 0.12):
            paint.rect((s0, s1), (offset - 0.06, offset + 0.06), YELLOW)
        for side in (1, -1):
            edge = side * layout.lane_edge
            paint.rect((s0, s1), (edge - 0.075, edge + 0.075), WHITE)
            kerb = side * layout.kerb
            paint.rect((s0, s1), sorted((kerb, kerb + side * 0.2)), KERB)  # type: ignore[arg-type]
            for lane in range(1, layout.lanes):
                line = side * lane * layout.lane_width
                for dash in np.arange(s0, s1 - 3.0, 9.0):
                    paint.rect((dash, dash + 3.0), (line - 0.075, line + 0.075), WHITE)
    if cross is None:
        return
    for edge in (1, -1):
        s_mid = cross + edge * (layout.cross_width / 2 + 2.0)
        for stripe in np.arange(-layout.kerb + 0.25, layout.kerb - 0.5, 1.0):
            paint.rect((s_mid - 1.5, s_mid + 1.5), (stripe, stripe + 0.5), WHITE)
        l_mid = edge * (layout.sidewalk_edge + 2.0)
        half = layout.cross_width / 2
        for stripe in np.arange(cross - half + 0.25, cross + half - 0.5, 1.0):
            paint.rect((stripe, stripe + 0.5), (l_mid - 1.5, l_mid + 1.5), WHITE)
        far = sorted((edge * (layout.sidewalk_edge + 5.0), edge * layout.l_extent))
        for dash in np.arange(far[0], far[1] - 3.0, 9.0):
            paint.rect((cross - 0.06, cross + 0.06), (dash, dash + 3.0), YELLOW)


def drivable_mask(plan: ScenePlan) -> np.ndarray:
    """The nuScenes map mask (H, W) uint8 of the scene: 255 on the roads, 0 elsewhere.

    Pixel (row, col) covers world (col * res, (H - row) * res), the devkit's ``MapMask`` convention.
    """
    layout = plan.layout
    width, height = (math.ceil(extent / MAP_RESOLUTION) for extent in plan.map_extent)
    mask = np.zeros((height, width), np.uint8)
    rects = [(layout.s_range, (-layout.kerb, layout.kerb))]
    if layout.cross_s is not None:
        half = layout.cross_width / 2
        rects.append(((layout.cross_s - half, layout.cross_s + half), (-layout.l_extent, layout.l_extent)))
    for (s0, s1), (l0, l1) in rects:
        x, y = plan.road_to_world(np.array([s0, s1, s1, s0]), np.array([l0, l0, l1, l1]))
        pixels = np.stack([x / MAP_RESOLUTION, height - y / MAP_RESOLUTION], axis=1)
        cv2.fillPoly(mask, [np.round(pixels * 16).astype(np.int32)], 255, lineType=cv2.LINE_8, shift=4)
    return mask
