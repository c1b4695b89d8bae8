"""The fixed nuScenes tables (category, attribute, visibility, sensor) and record helpers.

Field names and value conventions follow the nuScenes schema (``v1.0``): tokens are 32 hex
digits, rotations are quaternions (w, x, y, z), sizes (width, length, height) metres,
timestamps microseconds.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from polarbev.data.nuscenes_names import CAMERA_NAMES, LIDAR_CHANNEL, TABLE_NAMES, VISIBILITY_LEVELS, VISIBILITY_TOKENS

CATEGORIES = (
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.wheelchair",
    "human.pedestrian.stroller",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker",
    "animal",
    "vehicle.car",
    "vehicle.motorcycle",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.truck",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.trailer",
    "movable_object.barrier",
    "movable_object.trafficcone",
    "movable_object.pushable_pullable",
    "movable_object.debris",
    "static_object.bicycle_rack",
)

ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)


def visibility_token(fraction: float) -> str:
    """The nuScenes visibility token ("1".."4") of a visible fraction in [0, 1]."""
    return VISIBILITY_TOKENS[sum(fraction > upper for upper in (0.4, 0.6, 0.8))]


class Tokens:
    """Deterministic tokens: the md5 of the seed, the table and a key, so a seed reproduces a dataset."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def __call__(self, table: str, *key: object) -> str:
        text = "/".join(str(part) for part in ("polarbev-synthetic", self.seed, table, *key))
        return hashlib.md5(text.encode()).hexdigest()


def static_tables(tokens: Tokens) -> dict[str, list[dict[str, Any]]]:
    """category, attribute, visibility and sensor tables."""
    return {
        "category": [
            {"token": tokens("category", name), "name": name, "description": f"nuScenes category {name}"}
            for name in CATEGORIES
        ],
        "attribute": [
            {"token": tokens("attribute", name), "name": name, "description": f"nuScenes attribute {name}"}
            for name in ATTRIBUTES
        ],
        "visibility": [
            {"token": token, "level": level, "description": f"visibility of whole object is {level[1:]} %"}
            for token, level in zip(VISIBILITY_TOKENS, VISIBILITY_LEVELS, strict=True)
        ],
        "sensor": [
            {"token": tokens("sensor", channel), "channel": channel, "modality": "camera"} for channel in CAMERA_NAMES
        ]
        + [{"token": tokens("sensor", LIDAR_CHANNEL), "channel": LIDAR_CHANNEL, "modality": "lidar"}],
    }


def linked(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fill ``prev`` / ``next`` of consecutive records (a chain of samples, sweeps or annotations)."""
    for index, record in enumerate(records):
        record["prev"] = records[index - 1]["token"] if index > 0 else ""
        record["next"] = records[index + 1]["token"] if index + 1 < len(records) else ""
    return records


def write_tables(folder: Path, tables: dict[str, list[dict[str, Any]]]) -> None:
    """Write every table of :data:`TABLE_NAMES` as ``folder/<name>.json``."""
    missing = set(TABLE_NAMES) - set(tables)
    if missing:
        raise ValueError(f"tables {sorted(missing)} were not built")
    folder.mkdir(parents=True, exist_ok=True)
    for name in TABLE_NAMES:
        with open(folder / f"{name}.json", "w") as handle:
            json.dump(tables[name], handle)
