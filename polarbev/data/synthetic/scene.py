"""The 3-D world of one synthetic scene: a street, its traffic and clutter, and the ego motion.

Everything lives in a *road frame* (s along the main road, l to its left, metres), placed in
the world by a rotation and an offset. Traffic keeps to lanes at a per-lane speed, so no two
objects ever overlap; pedestrians walk in their own sidewalk strips. A plan is plain,
picklable data built from a seed; poses are continuous functions of time in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

SAMPLE_PERIOD_S = 0.5
"""Keyframes are 2 Hz, as in nuScenes."""

EGO_LENGTH = 4.8
EGO_REAR_OVERHANG = 1.0
"""The ego frame's origin is the rear axle; the car spans s in [-1.0, 3.8] m around it."""

VIEW_MARGIN = 140.0
"""Metres of world modelled beyond the ego trajectory in every direction."""

CAR_PAINTS = (
    (235, 235, 235),
    (25, 25, 28),
    (170, 172, 178),
    (105, 108, 112),
    (170, 30, 30),
    (30, 60, 150),
    (20, 35, 80),
    (40, 90, 55),
    (200, 185, 150),
    (220, 180, 40),
    (120, 20, 40),
)
"""Base body colours (RGB) of cars; every instance jitters one of them."""

LANE_CATEGORIES = (
    ("vehicle.car", 0.72),
    ("vehicle.truck", 0.1),
    ("vehicle.bus.rigid", 0.08),
    ("vehicle.motorcycle", 0.1),
)
PARKED_CATEGORIES = (("vehicle.car", 0.82), ("vehicle.truck", 0.08), ("vehicle.bicycle", 0.1))

SIZES = {
    # category: ((width range), (length range), (height range)) metres
    "vehicle.car": ((1.75, 2.0), (4.1, 4.9), (1.45, 1.75)),
    "vehicle.truck": ((2.3, 2.55), (6.0, 9.0), (2.8, 3.5)),
    "vehicle.bus.rigid": ((2.5, 2.65), (10.0, 12.0), (3.0, 3.4)),
    "vehicle.motorcycle": ((0.7, 0.9), (1.9, 2.2), (1.3, 1.5)),
    "vehicle.bicycle": ((0.55, 0.65), (1.6, 1.8), (1.1, 1.3)),
    "human.pedestrian.adult": ((0.55, 0.7), (0.55, 0.75), (1.6, 1.9)),
    "movable_object.barrier": ((0.45, 0.55), (1.8, 2.4), (0.9, 1.1)),
    "movable_object.trafficcone": ((0.35, 0.45), (0.35, 0.45), (0.65, 0.8)),
}


@dataclass(frozen=True)
class RoadLayout:
    """Cross-section and extent of the street, road-frame metres.

    The main road has ``lanes`` lanes per direction (ego direction at l < 0), a parking strip
    at each kerb, then a sidewalk; an optional cross street crosses it at ``cross_s``.
    """

    lanes: int
    lane_width: float
    parking_width: float
    sidewalk_width: float
    cross_s: float | None
    cross_width: float
    s_range: tuple[float, float]
    l_extent: float

    @property
    def lane_edge(self) -> float:
        """|l| of the outer edge of the travel lanes."""
        return self.lanes * self.lane_width

    @property
    def kerb(self) -> float:
        """|l| of the kerb (outer edge of the parking strip)."""
        return self.lane_edge + self.parking_width

    @property
    def sidewalk_edge(self) -> float:
        """|l| of the outer edge of the sidewalk."""
        return self.kerb + self.sidewalk_width

    def in_cross_street(self, s: float, margin: float = 0.0) -> bool:
        return self.cross_s is not None and abs(s - self.cross_s) < self.cross_width / 2 + margin


@dataclass(frozen=True)
class SceneObject:
    """A box-shaped object moving at constant velocity along its road-frame heading.

    ``size`` is (width, length, height) metres as in nuScenes; ``start`` the road-frame (s, l) of
    the box centre at t = 0; ``colour`` RGB 0..255. Buildings have ``category = "building"`` and
    are never annotated.
    """

    category: str
    size: tuple[float, float, float]
    colour: tuple[int, int, int]
    start: tuple[float, float]
    heading: float
    speed: float
    attribute: str | None

    @property
    def annotated(self) -> bool:
        return self.category != "building"

    def road_pose(self, t: float) -> tuple[float, float, float]:
        """(s, l, heading) in the road frame at time ``t`` seconds."""
        travelled = self.speed * t
        return (
            self.start[0] + travelled * math.cos(self.heading),
            self.start[1] + travelled * math.sin(self.heading),
            self.heading,
        )


@dataclass(frozen=True)
class ScenePlan:
    """One scene: layout, objects, ego motion, sun and clock.

    ``origin`` / ``rotation`` place the road frame in the world (world = R(rotation) (s, l) +
    origin); the world region [0, map_extent[0]] x [0, map_extent[1]] holds the whole road frame
    rectangle, so the map raster covers every pose.
    """

    index: int
    name: str
    seed: int
    layout: RoadLayout
    origin: tuple[float, float]
    rotation: float
    map_extent: tuple[float, float]
    ego_lane_l: float
    ego_speed: float
    wobble: tuple[float, float]
    sun_azimuth: float
    objects: tuple[SceneObject, ...]
    start_us: int
    num_samples: int

    def sample_time_us(self, sample: int) -> int:
        return self.start_us + round(sample * SAMPLE_PERIOD_S * 1e6)

    def seconds(self, timestamp_us: int) -> float:
        return (timestamp_us - self.start_us) * 1e-6

    def road_to_world(self, s: np.ndarray, l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, si = math.cos(self.rotation), math.sin(self.rotation)
        return self.origin[0] + c * s - si * l, self.origin[1] + si * s + c * l

    def road_to_world_matrix(self) -> np.ndarray:
        """(3, 3) homogeneous 2-D map from road (s, l, 1) to world (x, y, 1)."""
        c, si = math.cos(self.rotation), math.sin(self.rotation)
        return np.array([[c, -si, self.origin[0]], [si, c, self.origin[1]], [0.0, 0.0, 1.0]])

    def ego_pose(self, timestamp_us: int) -> tuple[np.ndarray, Quaternion]:
        """Ego pose (world translation (3,), rotation) at ``timestamp_us``: the ego drives its lane
        at constant speed with a gentle lateral wobble, small pitch/roll, at ground height 0."""
        t = self.seconds(timestamp_us)
        amplitude, period = self.wobble
        phase = 2 * math.pi * t / period
        l = self.ego_lane_l + amplitude * math.sin(phase)
        heading = math.atan2(amplitude * 2 * math.pi / period * math.cos(phase), self.ego_speed)
        x, y = self.road_to_world(np.array(self.ego_speed * t), np.array(l))
        yaw = Quaternion(axis=(0.0, 0.0, 1.0), angle=self.rotation + heading)
        pitch = Quaternion(axis=(0.0, 1.0, 0.0), angle=math.radians(0.4) * math.sin(1.3 * phase))
        roll = Quaternion(axis=(1.0, 0.0, 0.0), angle=math.radians(0.3) * math.cos(0.7 * phase))
        return np.array([float(x), float(y), 0.0]), yaw * pitch * roll

    def object_boxes(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """World centres (K, 3) and yaws (K,) of all objects at ``t`` seconds (centre at half height)."""
        poses = np.array([obj.road_pose(t) for obj in self.objects]).reshape(-1, 3)
        x, y = self.road_to_world(poses[:, 0], poses[:, 1])
        heights = np.array([obj.size[2] for obj in self.objects]).reshape(-1)
        return np.stack([x, y, heights / 2], axis=1), poses[:, 2] + self.rotation


def _pick(rng: np.random.Generator, table: tuple[tuple[str, float], ...]) -> str:
    names, weights = zip(*table, strict=True)
    return str(rng.choice(names, p=np.array(weights) / sum(weights)))


def _size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    return tuple(round(float(rng.uniform(*bounds)), 3) for bounds in SIZES[category])  # type: ignore[return-value]


def _colour(rng: np.random.Generator, category: str) -> tuple[int, int, int]:
    if category in ("vehicle.car", "vehicle.motorcycle", "vehicle.bicycle"):
        base = np.array(CAR_PAINTS[rng.integers(len(CAR_PAINTS))], dtype=float)
    elif category == "human.pedestrian.adult":
        base = rng.uniform(20, 200, size=3)
    elif category == "movable_object.trafficcone":
        base = np.array([235.0, 100.0, 20.0])
    elif category == "movable_object.barrier":
        base = np.array([210.0, 60.0, 40.0]) if rng.random() < 0.5 else np.array([225.0, 225.0, 220.0])
    elif category == "building":
        base = np.array([[190, 170, 140], [150, 145, 140], [160, 90, 70], [200, 195, 185]][rng.integers(4)], float)
    else:  # trucks and buses: a livery colour
        base = rng.uniform(40, 235, size=3)
    return tuple(int(v) for v in np.clip(base + rng.normal(0, 8, size=3), 0, 255))  # type: ignore[return-value]


def _fill_line(
    rng: np.random.Generator,
    span: tuple[float, float],
    gap: tuple[float, float],
    categories: tuple[tuple[str, float], ...],
    skip: Callable[[float, float], bool],
) -> list[tuple[str, float, tuple[float, float, float]]]:
    """Place objects one after another along s over ``span``: (category, centre s, size) with a
    random gap in ``gap`` metres between consecutive boxes; ``skip(s_low, s_high)`` vetoes spots."""
    placed = []
    s = span[0] + rng.uniform(0, gap[1])
    while s < span[1]:
        category = _pick(rng, categories)
        size = _size(rng, category)
        if not skip(s, s + size[1]):
            placed.append((category, s + size[1] / 2, size))
        s += size[1] + rng.uniform(*gap)
    return placed


def _traffic(
    rng: np.random.Generator, layout: RoadLayout, ego_speed: float, duration: float, ego_lane: int
) -> list[SceneObject]:
    """Moving vehicles in every lane (the ego's lane moves at the ego's speed, keeping its gap),
    parked vehicles and bicycles in the parking strips, stopped cars on the cross street."""
    objects = []
    for direction in (1, -1):  # 1: ego direction (l < 0), -1: oncoming (l > 0)
        for lane in range(layout.lanes):
            l = -direction * (lane + 0.5) * layout.lane_width
            is_ego_lane = direction == 1 and lane == ego_lane
            speed = ego_speed if is_ego_lane else float(rng.uniform(3.0, 12.0))
            drift = (ego_speed - direction * speed) * duration
            span = (min(0.0, drift) - VIEW_MARGIN + 20, max(0.0, drift) + VIEW_MARGIN - 20)

            def ego_gap(s0: float, s1: float, is_ego_lane: bool = is_ego_lane) -> bool:
                return is_ego_lane and s1 > -EGO_REAR_OVERHANG - 6.0 and s0 < EGO_LENGTH + 8.0

            for category, s, size in _fill_line(rng, span, (6.0, 30.0), LANE_CATEGORIES, ego_gap):
                attribute = "vehicle.moving" if category != "vehicle.motorcycle" else "cycle.with_rider"
                heading = 0.0 if direction == 1 else math.pi
                lateral = l + rng.uniform(-0.2, 0.2)
                objects.append(
                    SceneObject(category, size, _colour(rng, category), (s, lateral), heading, speed, attribute)
                )
    span = (-VIEW_MARGIN + 10, ego_speed * duration + VIEW_MARGIN - 10)
    for side in (1, -1):
        l_park = side * (layout.lane_edge + layout.parking_width / 2)

        def off_limits(s0: float, s1: float) -> bool:
            return layout.in_cross_street(s0, 6.0) or layout.in_cross_street(s1, 6.0)

        for category, s, size in _fill_line(rng, span, (1.0, 25.0), PARKED_CATEGORIES, off_limits):
            attribute = "vehicle.parked" if category != "vehicle.bicycle" else "cycle.without_rider"
            lateral = l_park + side * (layout.parking_width / 2 - size[0] / 2 - 0.3)
            heading = 0.0 if side == -1 else math.pi
            objects.append(SceneObject(category, size, _colour(rng, category), (s, lateral), heading, 0.0, attribute))
    if layout.cross_s is not None:
        for side in (1, -1):
            for k in range(int(rng.integers(0, 3))):
                category = _pick(rng, (("vehicle.car", 0.85), ("vehicle.truck", 0.15)))
                size = _size(rng, category)
                l_stop = side * (layout.sidewalk_edge + 2.0 + k * 7.0 + size[1] / 2)
                s = layout.cross_s + side * layout.cross_width / 4
                heading = -side * math.pi / 2
                objects.append(
                    SceneObject(category, size, _colour(rng, category), (s, l_stop), heading, 0.0, "vehicle.stopped")
                )
    return objects


def _never(s0: float, s1: float) -> bool:
    return False


def _clutter(rng: np.random.Generator, layout: RoadLayout, span: tuple[float, float]) -> list[SceneObject]:
    """Pedestrians in sidewalk strips (one speed and direction per strip), a construction zone of
    barriers and cones, and loose cones near the kerb."""
    objects = []
    strips = max(1, int(layout.sidewalk_width // 0.9))
    for side in (1, -1):
        for strip in range(strips):
            l = side * (layout.kerb + (strip + 0.5) * layout.sidewalk_width / strips)
            speed = float(rng.choice([0.0, rng.uniform(0.8, 1.6)]))
            heading = 0.0 if rng.random() < 0.5 else math.pi
            for category, s, size in _fill_line(rng, span, (4.0, 40.0), (("human.pedestrian.adult", 1.0),), _never):
                attribute = "pedestrian.moving" if speed > 0 else "pedestrian.standing"
                objects.append(SceneObject(category, size, _colour(rng, category), (s, l), heading, speed, attribute))
    side = 1 if rng.random() < 0.5 else -1
    zone = float(rng.uniform(span[0] + 100, span[1] - 100))
    for k in range(int(rng.integers(3, 7))):
        size = _size(rng, "movable_object.barrier")
        s = zone + k * (size[1] + 0.3)
        objects.append(
            SceneObject(
                "movable_object.barrier",
                size,
                _colour(rng, "movable_object.barrier"),
                (s, side * (layout.kerb + 0.4)),
                0.0,
                0.0,
                None,
            )
        )
    for k in range(int(rng.integers(4, 10))):
        size = _size(rng, "movable_object.trafficcone")
        s = zone - 3.0 + k * 2.5
        l = side * (layout.lane_edge + 0.3)
        objects.append(
            SceneObject(
                "movable_object.trafficcone", size, _colour(rng, "movable_object.trafficcone"), (s, l), 0.0, 0.0, None
            )
        )
    return objects


def _buildings(rng: np.random.Generator, layout: RoadLayout, span: tuple[float, float]) -> list[SceneObject]:
    """Unannotated building blocks behind the sidewalks (they occlude what is behind them)."""
    objects = []
    for side in (1, -1):
        s = span[0]
        while s < span[1]:
            length, depth, height = rng.uniform(10, 35), rng.uniform(10, 20), rng.uniform(5, 22)
            setback = rng.uniform(1.0, 6.0)
            if not (layout.in_cross_street(s, 3.0) or layout.in_cross_street(s + length, 3.0)):
                centre = (s + length / 2, side * (layout.sidewalk_edge + setback + depth / 2))
                size = (round(float(depth), 2), round(float(length), 2), round(float(height), 2))
                objects.append(SceneObject("building", size, _colour(rng, "building"), centre, 0.0, 0.0, None))
            s += length + rng.uniform(2.0, 10.0)
    return objects


def plan_scene(index: int, name: str, num_samples: int, seed: int) -> ScenePlan:
    """A reproducible random scene (``seed`` and ``index`` fix everything)."""
    rng = np.random.default_rng([seed, index])
    duration = (num_samples - 1) * SAMPLE_PERIOD_S
    ego_speed = float(rng.uniform(2.0, 8.0))
    travel = ego_speed * duration
    lanes = int(rng.integers(1, 3))
    has_cross = rng.random() < 0.6
    layout = RoadLayout(
        lanes=lanes,
        lane_width=round(float(rng.uniform(3.2, 3.7)), 2),
        parking_width=round(float(rng.uniform(2.4, 2.8)), 2),
        sidewalk_width=round(float(rng.uniform(2.5, 4.5)), 2),
        cross_s=round(float(rng.uniform(10.0, max(20.0, travel + 20.0))), 1) if has_cross else None,
        cross_width=round(float(rng.uniform(9.0, 14.0)), 1),
        s_range=(-VIEW_MARGIN, travel + VIEW_MARGIN),
        l_extent=VIEW_MARGIN * 0.75,
    )
    rotation = float(rng.uniform(-math.pi, math.pi))
    corners_s = np.array(layout.s_range)[[0, 0, 1, 1]]
    corners_l = np.array([-1.0, 1.0, -1.0, 1.0]) * layout.l_extent
    c, si = math.cos(rotation), math.sin(rotation)
    xs, ys = c * corners_s - si * corners_l, si * corners_s + c * corners_l
    margin = 10.0
    origin = (margin - xs.min(), margin - ys.min())
    extent = (float(xs.max() - xs.min() + 2 * margin), float(ys.max() - ys.min() + 2 * margin))
    ego_lane = int(rng.integers(lanes))
    span = (layout.s_range[0] + 10, layout.s_range[1] - 10)
    objects = _traffic(rng, layout, ego_speed, duration, ego_lane) + _clutter(rng, layout, span)
    objects += _buildings(rng, layout, span)
    return ScenePlan(
        index=index,
        name=name,
        seed=seed,
        layout=layout,
        origin=(float(origin[0]), float(origin[1])),
        rotation=rotation,
        map_extent=extent,
        ego_lane_l=-(ego_lane + 0.5) * layout.lane_width,
        ego_speed=ego_speed,
        wobble=(float(rng.uniform(0.0, 0.3)), float(rng.uniform(6.0, 14.0))),
        sun_azimuth=float(rng.uniform(-math.pi, math.pi)),
        objects=tuple(objects),
        start_us=1_533_000_000_000_000 + index * 3_600_000_000 + int(rng.integers(0, 1_000_000)),
        num_samples=num_samples,
    )
