"""``NuScenesBEV``: network inputs and BEV targets from any nuScenes-format dataroot.

The tables are read by the official ``nuscenes-devkit``. At construction every sample of the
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
from polarbev.data.nuscenes_names import CAMERA_NAMES, LIDAR_CHANNEL, TABLE_NAMES, VISIBILITY_TOKENS
from polarbev.data.transforms import (
    FOOTPRINT_SIGNS,
    adjust_intrinsics,
    flat_pose_matrix,
    lidar2img,
    load_image,
    pose_matrix,
    quaternion_matrices,
)
from polarbev.geometry import describe_projection_faults, projection_faults

LabelSets = Mapping[str, tuple[BEVGridConfig, VisibilityMode]]


@dataclass(frozen=True)
class SampleEntry:
    """What ``__getitem__`` needs of one sample.

    Attributes:
        token: the sample token.
        image_paths: absolute image paths, CAMERA_NAMES order.
        intrinsics: (6, 3, 3) raw-image intrinsics.
        cam_from_bev: (6, 4, 4) BEV frame -> world -> ego at the camera's timestamp -> camera.
        boxes: the sample's annotations in the BEV frame.
    """

    token: str
    image_paths: tuple[str, ...]
    intrinsics: np.ndarray
    cam_from_bev: np.ndarray
    boxes: BEVBoxes


def check_dataroot(dataroot: str | Path, version: str) -> None:
    """``FileNotFoundError`` naming the missing dataroot, version folder or table file."""
    root = Path(dataroot)
    if not root.is_dir():
        raise FileNotFoundError(f"nuScenes dataroot {root} does not exist or is not a folder")
    folder = root / version
    if not folder.is_dir():
        present = sorted(path.name for path in root.iterdir() if path.is_dir() and path.name.startswith("v1.0"))
        raise FileNotFoundError(f"nuScenes version folder {folder} does not exist (version folders present: {present})")
    for name in TABLE_NAMES:
        if not (folder / f"{name}.json").is_file():
            raise FileNotFoundError(f"nuScenes table file {folder / (name + '.json')} is missing")


def split_scene_names(version: str, split: str) -> set[str]:
    """Scene names of ``split`` from ``create_splits_scenes()``; for ``v1.0-mini`` "train"/"val" mean
    "mini_train"/"mini_val"."""
    splits = create_splits_scenes(verbose=False)
    if version.endswith("mini") and split in ("train", "val"):
        split = f"mini_{split}"
    if split not in splits:
        raise ValueError(f"unknown split {split!r}; choose one of {sorted(splits)}")
    return set(splits[split])


def _annotation_boxes(nusc: Any, sample: dict[str, Any], bev_from_world: np.ndarray) -> BEVBoxes:
    """The sample's annotations as footprints in the BEV frame."""
    records = [nusc.get("sample_annotation", token) for token in sample["anns"]]
    for record in records:
        if record["visibility_token"] not in VISIBILITY_TOKENS:
            raise ValueError(
                f"sample_annotation {record['token']}: visibility_token must be one of {VISIBILITY_TOKENS}, "
                f"got {record['visibility_token']!r}"
            )
    if not records:
        return BEVBoxes(np.zeros((0, 4, 2)), (), np.zeros(0, np.int64))
    centres = np.array([record["translation"] for record in records], np.float64)
    width, length, height = np.array([record["size"] for record in records], np.float64).T
    rotations = quaternion_matrices(np.array([record["rotation"] for record in records]))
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


def index_sample(nusc: Any, sample_token: str) -> SampleEntry:
    """Reduce one sample to a :class:`SampleEntry`; ``ValueError`` names a sample without all cameras."""
    sample = nusc.get("sample", sample_token)
    missing = [channel for channel in (*CAMERA_NAMES, LIDAR_CHANNEL) if channel not in sample["data"]]
    if missing:
        scene = nusc.get("scene", sample["scene_token"])["name"]
        raise ValueError(
            f"sample {sample_token} of scene {scene} has no sample_data for {missing} (it has "
            f"{sorted(sample['data'])}); NuScenesBEV needs {list(CAMERA_NAMES)} and {LIDAR_CHANNEL}"
        )
    lidar = nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
    lidar_pose = nusc.get("ego_pose", lidar["ego_pose_token"])
    world_from_bev = flat_pose_matrix(lidar_pose["translation"], lidar_pose["rotation"])
    paths, intrinsics, cam_from_bev = [], [], []
    for channel in CAMERA_NAMES:
        record = nusc.get("sample_data", sample["data"][channel])
        calibration = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", record["ego_pose_token"])
        world_from_cam = pose_matrix(pose["translation"], pose["rotation"]) @ pose_matrix(
            calibration["translation"], calibration["rotation"]
        )
        paths.append(str(Path(nusc.dataroot) / record["filename"]))
        intrinsics.append(np.array(calibration["camera_intrinsic"], np.float64).reshape(3, 3))
        cam_from_bev.append(np.linalg.inv(world_from_cam) @ world_from_bev)
    boxes = _annotation_boxes(nusc, sample, np.linalg.inv(world_from_bev))
    return SampleEntry(sample_token, tuple(paths), np.stack(intrinsics), np.stack(cam_from_bev), boxes)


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
    Building a sample raises ``ValueError`` naming the sample and the cameras whose ``lidar2img`` cannot
    project (:func:`polarbev.geometry.projection_faults`: non-finite, a zero depth row, a singular 3x3 block).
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
            check_dataroot(dataroot, version)
            nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
        elif nusc.version != version:
            raise ValueError(f"the given NuScenes object holds {nusc.version}, not the requested {version}")
        self.nusc = nusc
        wanted = split_scene_names(version, split)
        scenes = [scene for scene in nusc.scene if scene["name"] in wanted]
        if not scenes:
            present = sorted(scene["name"] for scene in nusc.scene)
            raise ValueError(f"no scene of split {split!r} in {dataroot}/{version} (scenes present: {present})")
        self.entries: list[SampleEntry] = []
        for scene in scenes:
            token = scene["first_sample_token"]
            while token:
                self.entries.append(index_sample(nusc, token))
                token = nusc.get("sample", token)["next"]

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
                image, resize = load_image(path, self.image)
            except FileNotFoundError as error:
                raise FileNotFoundError(f"{error} (sample {entry.token}, {CAMERA_NAMES[camera]})") from None
            adjusted = adjust_intrinsics(entry.intrinsics[camera], resize)
            images.append(image)
            intrinsics.append(adjusted)
            projections.append(lidar2img(adjusted, entry.cam_from_bev[camera]))
        projection = np.stack(projections).astype(np.float32)
        faults = projection_faults(torch.from_numpy(projection))
        if bool(faults.any()):
            found = "; ".join(
                f"of {[CAMERA_NAMES[camera] for (camera,) in cameras]} has {fault}"
                for fault, cameras in describe_projection_faults(faults)
            )
            raise ValueError(
                f"sample {entry.token}: lidar2img {found}; expected finite calibration that projects "
                "(calibrated_sensor camera_intrinsic, translation, rotation and the ego poses)"
            )
        return {
            "images": torch.from_numpy(np.stack(images)),
            "lidar2img": torch.from_numpy(projection),
            "intrinsics": torch.from_numpy(np.stack(intrinsics).astype(np.float32)),
            "sample_token": entry.token,
            "targets": {name: rasterise(entry.boxes, grid, mode) for name, (grid, mode) in self.label_sets.items()},
        }
