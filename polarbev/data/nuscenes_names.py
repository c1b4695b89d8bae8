"""nuScenes names shared by the reader (:class:`~polarbev.data.NuScenesBEV`) and the synthetic generator.

Sensor channels, table file names, visibility tokens and the vehicle rule of the nuScenes schema
(``v1.0``); the camera order is the package's (:data:`polarbev.config.CAMERA_NAMES`).
"""

from __future__ import annotations

from polarbev.config import CAMERA_NAMES

__all__ = ["CAMERA_NAMES", "LIDAR_CHANNEL", "TABLE_NAMES", "VISIBILITY_LEVELS", "VISIBILITY_TOKENS", "is_vehicle"]

LIDAR_CHANNEL = "LIDAR_TOP"
"""The lidar channel; its keyframe timestamp and ego pose define a sample's BEV frame."""

TABLE_NAMES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
"""The 13 tables of a nuScenes version folder (``<version>/<name>.json``)."""

VISIBILITY_LEVELS = ("v0-40", "v40-60", "v60-80", "v80-100")
"""Visible-fraction bins (percent, over all cameras) of the visibility table, in token order."""

VISIBILITY_TOKENS = ("1", "2", "3", "4")
"""``sample_annotation.visibility_token`` values; token ``k`` is the bin ``VISIBILITY_LEVELS[k - 1]``."""


def is_vehicle(category: str) -> bool:
    """A vehicle is any category whose name contains ``vehicle``."""
    return "vehicle" in category
