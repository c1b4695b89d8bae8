"""``NuScenesBEV``: network inputs and BEV targets from any nuScenes-format dataroot.

The tables are read by the official ``nuscenes-devkit`` through :func:`polarbev.data.tables.load_devkit`,
and every record the dataset reads is checked as it reads it. At construction every sample of the
split is reduced to a small picklable entry (image paths, raw intrinsics, camera-from-BEV
matrices and the annotation footprints in the BEV frame), so ``__getitem__`` reads six images
and rasterises labels (:mod:`polarbev.data.labels`) without touching the devkit, and worker
processes receive the dataset without the devkit object.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes
from torch.utils.data import Dataset

from polarbev.config import SETTING2, BEVGridConfig, ImageConfig, VisibilityMode
from polarbev.data.labels import VISIBILITY_MODES, BEVBoxes, rasterise
from polarbev.data.nuscenes_names import CAMERA_NAMES, LIDAR_CHANNEL
from polarbev.data.tables import (
    CAMERA_FIELDS,
    Record,
    check_dataroot,
    check_fields,
    check_tables,
    devkit_table_path,
    follow,
    get_record,
    load_devkit,
)
from polarbev.data.transforms import (
    FOOTPRINT_SIGNS,
    adjust_intrinsics,
    flat_pose_matrix,
    lidar2img,
    load_image,
    pose_matrices,
    quaternion_matrices,
    rigid_inverse,
)
from polarbev.errors import DatasetError, InputValueError, MissingInputError, OptionError
from polarbev.geometry import PROJECTION_FAULTS, projection_faults

__all__ = ["NuScenesBEV", "SampleEntry", "check_dataroot", "index_sample", "load_devkit", "split_scene_names"]

LabelSets = Mapping[str, tuple[BEVGridConfig, VisibilityMode]]


@dataclass(frozen=True)
class SampleEntry:
    """What ``__getitem__`` needs of one sample.

    Attributes:
        token: the sample token.
        image_paths: absolute image paths, CAMERA_NAMES order.
        image_sizes: (width, height) pixels of each image per its ``sample_data`` record.
        intrinsics: (6, 3, 3) raw-image intrinsics.
        cam_from_bev: (6, 4, 4) BEV frame -> world -> ego at the camera's timestamp -> camera.
        boxes: the sample's annotations in the BEV frame.
    """

    token: str
    image_paths: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    intrinsics: np.ndarray
    cam_from_bev: np.ndarray
    boxes: BEVBoxes


def split_scene_names(version: str, split: str) -> set[str]:
    """Scene names of ``split`` from ``create_splits_scenes()``; for ``v1.0-mini`` "train"/"val" mean
    "mini_train"/"mini_val"."""
    splits = create_splits_scenes(verbose=False)
    if version.endswith("mini") and split in ("train", "val"):
        split = f"mini_{split}"
    if split not in splits:
        raise OptionError(f"unknown split {split!r}; choose one of {sorted(splits)}")
    return set(splits[split])


def _annotation_boxes(nusc: NuScenes, sample: Record, bev_from_world: np.ndarray) -> BEVBoxes:
    """The sample's annotations as footprints in the BEV frame."""
    referrer = f"sample.json record {sample['token']} (its annotations)"
    records = [get_record(nusc, "sample_annotation", token, referrer) for token in sample["anns"]]
    if not records:
        return BEVBoxes(np.zeros((0, 4, 2)), (), np.zeros(0, np.int64))
    centres = np.array([record["translation"] for record in records], np.float64)
    width, length, height = np.array([record["size"] for record in records], np.float64).T
    rotations = quaternion_matrices(np.array([record["rotation"] for record in records], np.float64))
    local = np.stack(
        [
            FOOTPRINT_SIGNS[None, :, 0] * length[:, None] / 2,
            FOOTPRINT_SIGNS[None, :, 1] * width[:, None] / 2,
            np.broadcast_to(-height[:, None] / 2, (len(records), 4)),
        ],
        axis=-1,
    )
    world = np.einsum("mij,mkj->mki", rotations, local) + centres[:, None, :]
    bev = world @ bev_from_world[:3, :3].T + bev_from_world[:3, 3]
    return BEVBoxes(
        bev[..., :2],
        tuple(record["category_name"] for record in records),
        np.array([int(record["visibility_token"]) for record in records], np.int64),
    )


def index_sample(nusc: NuScenes, sample: Record) -> SampleEntry:
    """Reduce one sample record to a :class:`SampleEntry`, checking every record it reads
    (:func:`polarbev.data.tables.get_record`). ``DatasetError`` names a sample without all cameras, a
    record that breaks the schema and a token that names no record."""
    token = sample["token"]
    missing = [channel for channel in (*CAMERA_NAMES, LIDAR_CHANNEL) if channel not in sample["data"]]
    if missing:
        scene = follow(nusc, "sample", sample, "scene_token", "scene")["name"]
        raise DatasetError(
            f"{devkit_table_path(nusc, 'sample_data')}: sample {token} of scene {scene} has no keyframe sample_data "
            f"for {missing} (it has {sorted(sample['data'])}); NuScenesBEV needs {list(CAMERA_NAMES)} and "
            f"{LIDAR_CHANNEL}"
        )
    data = {
        channel: get_record(nusc, "sample_data", sample["data"][channel], f"sample.json record {token} ({channel})")
        for channel in (*CAMERA_NAMES, LIDAR_CHANNEL)
    }
    poses = {
        channel: follow(nusc, "sample_data", record, "ego_pose_token", "ego_pose") for channel, record in data.items()
    }
    calibrations = []
    for channel in CAMERA_NAMES:
        record = data[channel]
        check_fields(nusc, "sample_data", record, CAMERA_FIELDS["sample_data"])
        calibration = follow(nusc, "sample_data", record, "calibrated_sensor_token", "calibrated_sensor")
        check_fields(nusc, "calibrated_sensor", calibration, CAMERA_FIELDS["calibrated_sensor"])
        calibrations.append(calibration)
    lidar_pose = poses[LIDAR_CHANNEL]
    world_from_bev = flat_pose_matrix(lidar_pose["translation"], lidar_pose["rotation"])
    world_from_ego = pose_matrices(
        [poses[channel]["translation"] for channel in CAMERA_NAMES],
        [poses[channel]["rotation"] for channel in CAMERA_NAMES],
    )
    ego_from_cam = pose_matrices(
        [calibration["translation"] for calibration in calibrations],
        [calibration["rotation"] for calibration in calibrations],
    )
    cam_from_bev = rigid_inverse(world_from_ego @ ego_from_cam) @ world_from_bev
    return SampleEntry(
        token,
        tuple(str(Path(nusc.dataroot) / data[channel]["filename"]) for channel in CAMERA_NAMES),
        tuple((data[channel]["width"], data[channel]["height"]) for channel in CAMERA_NAMES),
        np.array([calibration["camera_intrinsic"] for calibration in calibrations], np.float64),
        cam_from_bev,
        _annotation_boxes(nusc, sample, rigid_inverse(world_from_bev)),
    )


def scene_samples(nusc: NuScenes, scene: Record) -> list[Record]:
    """The sample records of ``scene`` in order (``first_sample_token``, then each ``next``);
    ``DatasetError`` names a token of no record and a ``next`` that leads back into the scene."""
    samples: list[Record] = []
    seen: set[str] = set()
    record, table, field = scene, "scene", "first_sample_token"
    while record[field]:
        if record[field] in seen:
            raise DatasetError(
                f"{devkit_table_path(nusc, table)}: record {record['token']}: field {field!r} is {record[field]!r}, "
                f"a sample already in scene {scene['name']}; expected the samples to form a chain, not a loop"
            )
        seen.add(record[field])
        samples.append(follow(nusc, table, record, field, "sample"))
        record, table, field = samples[-1], "sample", "next"
    return samples


def check_calibration(nusc: NuScenes, entries: list[SampleEntry]) -> None:
    """``DatasetError`` naming the first camera whose calibration cannot project
    (:func:`polarbev.geometry.projection_faults` of its raw ``lidar2img``), with its calibrated_sensor
    and ego_pose records. One batched check over all ``entries``; resizing to the input size scales
    the first two rows and shifts the second by the third, which changes none of the faults."""
    if not entries:
        return
    matrices = lidar2img(
        np.stack([entry.intrinsics for entry in entries]), np.stack([entry.cam_from_bev for entry in entries])
    )
    faults = projection_faults(torch.from_numpy(matrices))
    faulty = faults.any(-1).nonzero().tolist()
    if not faulty:
        return
    sample_index, camera = faulty[0]
    entry, channel = entries[sample_index], CAMERA_NAMES[camera]
    fault = PROJECTION_FAULTS[int(faults[sample_index, camera].nonzero()[0, 0])]
    record = nusc.get("sample_data", nusc.get("sample", entry.token)["data"][channel])
    raise DatasetError(
        f"{devkit_table_path(nusc, 'calibrated_sensor')}: record {record['calibrated_sensor_token']} ({channel} "
        f"of sample {entry.token}, with ego_pose {record['ego_pose_token']}): its lidar2img has {fault}; expected "
        f"a camera_intrinsic and poses that project (camera_intrinsic {entry.intrinsics[camera].tolist()})"
    )


class NuScenesBEV(Dataset):
    """Six camera images, their projection matrices and BEV targets for every sample of a split.

    Args:
        dataroot: the nuScenes dataroot (holding ``<version>/``, ``samples/``, ``maps/``).
        version: e.g. ``"v1.0-trainval"`` or ``"v1.0-mini"``.
        split: a key of ``create_splits_scenes()``; for v1.0-mini "train"/"val" mean "mini_train"/"mini_val".
        image: the network input size. Each image is resized from the size of its file (not from
            ``image.original_width/height``): scale = width / file width, then the top rows are cropped.
        label_sets: name -> (grid, visibility mode); every sample carries targets for each, rasterised
            in the grid's ``rasterisation`` convention. ``None`` means ``{"default": (SETTING2, "mask")}``
            (the paper's convention).
        nusc: an already loaded ``NuScenes`` of this dataroot and version (it is not pickled).

    A sample is a dict: ``images`` uint8 (6, 3, H, W) RGB pixels 0..255 (the model normalises them on its
    device, :class:`polarbev.PolarBEV`); ``lidar2img`` float32
    (6, 4, 4) BEV point -> (u d, v d, d, 1) in input pixels; ``intrinsics`` float32 (6, 3, 3) of the
    input images; ``sample_token`` str; ``targets`` name -> :func:`polarbev.data.labels.rasterise` output.
    Construction raises ``MissingInputError`` for a missing file and ``DatasetError`` naming the table file
    and the record for a table or record that breaks the schema (:mod:`polarbev.data.tables`) and for a
    camera whose calibration cannot project (:func:`polarbev.geometry.projection_faults`: non-finite, a
    zero depth row, a singular 3x3 block). Building a sample raises them naming the image file for a
    missing, unreadable or cut-short image and for one whose size is not its ``sample_data`` record's.
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str = "v1.0-trainval",
        split: str = "train",
        image: ImageConfig = ImageConfig(),  # noqa: B008 (frozen dataclass)
        label_sets: LabelSets | None = None,
        nusc: NuScenes | None = None,
    ) -> None:
        self.label_sets = dict(label_sets) if label_sets is not None else {"default": (SETTING2, "mask")}
        for name, (grid, mode) in self.label_sets.items():
            if not isinstance(grid, BEVGridConfig) or mode not in VISIBILITY_MODES:
                raise ValueError(
                    f"label set {name!r} must be (BEVGridConfig, one of {VISIBILITY_MODES}), got {(grid, mode)!r}"
                )
        self.image = image
        if nusc is None:
            nusc = load_devkit(dataroot, version)
        elif nusc.version != version:
            raise InputValueError(f"nusc: the given NuScenes object holds {nusc.version}, not the requested {version}")
        else:
            check_tables(nusc)
        self.nusc = nusc
        wanted = split_scene_names(version, split)
        scenes = [scene for scene in nusc.scene if scene["name"] in wanted]
        if not scenes:
            present = sorted(scene["name"] for scene in nusc.scene)
            raise DatasetError(
                f"{devkit_table_path(nusc, 'scene')}: no scene of split {split!r} (scenes present: {present})"
            )
        self.entries: list[SampleEntry] = [
            index_sample(nusc, sample) for scene in scenes for sample in scene_samples(nusc, scene)
        ]
        check_calibration(nusc, self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["nusc"] = None
        return state

    def __getitem__(self, index: int) -> dict[str, Any]:
        entry = self.entries[index]
        images, intrinsics, projections = [], [], []
        for camera, path in enumerate(entry.image_paths):
            try:
                image, resize = load_image(path, self.image, entry.image_sizes[camera])
            except (MissingInputError, DatasetError) as error:
                raise type(error)(f"{error} (sample {entry.token}, {CAMERA_NAMES[camera]})") from None
            adjusted = adjust_intrinsics(entry.intrinsics[camera], resize)
            images.append(image)
            intrinsics.append(adjusted)
            projections.append(lidar2img(adjusted, entry.cam_from_bev[camera]))
        return {
            "images": torch.from_numpy(np.stack(images)),
            "lidar2img": torch.from_numpy(np.stack(projections).astype(np.float32)),
            "intrinsics": torch.from_numpy(np.stack(intrinsics).astype(np.float32)),
            "sample_token": entry.token,
            "targets": {name: rasterise(entry.boxes, grid, mode) for name, (grid, mode) in self.label_sets.items()},
        }
