"""The synthetic nuScenes-format dataset through the real devkit, and NuScenesBEV on top of it."""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import shutil
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest
import torch
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import view_points
from nuscenes.utils.splits import create_splits_scenes

from polarbev.config import CAMERA_NAMES, SETTING1, SETTING2, ImageConfig
from polarbev.data import NuScenesBEV, collate, make_dataloader
from polarbev.data.synthetic import render_sample, scene_names, visible_fractions, write_synthetic_dataset
from polarbev.data.synthetic.ground import ground_texture
from polarbev.data.synthetic.render import SceneMesh
from polarbev.data.synthetic.scene import SceneObject, plan_scene
from polarbev.data.synthetic.tables import Tokens, visibility_token
from polarbev.data.transforms import resize_crop_for
from polarbev.errors import DatasetError

matplotlib.use("Agg")

SEED = 7
NUM_SCENES = 3
SAMPLES_PER_SCENE = 4
IMAGE_SIZE = (400, 225)
INPUT = ImageConfig(height=128, width=352)
LABEL_SETS = {"setting1": (SETTING1, "mask"), "setting2": (SETTING2, "keep"), "cvt": (SETTING2, "ignore")}


@pytest.fixture(scope="session")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic") / "nuscenes"
    return write_synthetic_dataset(
        root, NUM_SCENES, SAMPLES_PER_SCENE, seed=SEED, image_size=IMAGE_SIZE, workers=2, progress=False
    )


@pytest.fixture(scope="session")
def nusc(dataroot: Path) -> NuScenes:
    return NuScenes(version="v1.0-mini", dataroot=str(dataroot), verbose=False)


@pytest.fixture(scope="session")
def train_set(dataroot: Path, nusc: NuScenes) -> NuScenesBEV:
    return NuScenesBEV(dataroot, "v1.0-mini", "train", image=INPUT, label_sets=LABEL_SETS, nusc=nusc)


@pytest.mark.filterwarnings("ignore:Conversion of an array with ndim:DeprecationWarning")  # inside the devkit
def test_the_devkit_loads_it_and_its_calls_work(dataroot: Path, nusc: NuScenes, tmp_path: Path) -> None:
    splits = create_splits_scenes(verbose=False)
    names = sorted(scene["name"] for scene in nusc.scene)
    assert names == sorted(scene_names(NUM_SCENES))
    assert sum(name in splits["mini_train"] for name in names) == 2 and sum(n in splits["mini_val"] for n in names) == 1
    assert len(nusc.sample) == NUM_SCENES * SAMPLES_PER_SCENE
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sample = nusc.get("sample", sample["next"])
    assert set(sample["data"]) == {*CAMERA_NAMES, "LIDAR_TOP"}
    path, boxes, intrinsic = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert Path(path).is_file() and intrinsic.shape == (3, 3) and len(boxes) > 0
    assert cv2.imread(path).shape == (IMAGE_SIZE[1], IMAGE_SIZE[0], 3)
    lidar_path, lidar_boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    assert Path(lidar_path).is_file() and len(lidar_boxes) == len(sample["anns"])
    assert len(nusc.get_boxes(sample["data"]["LIDAR_TOP"])) == len(sample["anns"])
    moving_attribute = next(a["token"] for a in nusc.attribute if a["name"] == "vehicle.moving")
    annotations = [nusc.get("sample_annotation", token) for token in sample["anns"]]
    moving = [a["token"] for a in annotations if a["prev"] and a["attribute_tokens"] == [moving_attribute]]
    assert moving, "a sample with moving vehicles was expected"
    speeds = [np.linalg.norm(nusc.box_velocity(token)[:2]) for token in moving]
    assert all(3.0 - 1e-6 <= speed <= 12.0 + 1e-6 for speed in speeds), speeds
    for channel in ("CAM_FRONT", "LIDAR_TOP"):
        out = tmp_path / f"{channel}.png"
        nusc.render_sample_data(sample["data"][channel], out_path=str(out), verbose=False)
        matplotlib.pyplot.close("all")
        assert out.stat().st_size > 10_000
    visibilities = {record["visibility_token"] for record in nusc.sample_annotation}
    assert visibilities == {"1", "2", "3", "4"}


def test_splits_and_spellings(dataroot: Path, nusc: NuScenes, train_set: NuScenesBEV) -> None:
    assert len(train_set) == 2 * SAMPLES_PER_SCENE
    val = NuScenesBEV(dataroot, "v1.0-mini", "val", image=INPUT, nusc=nusc)
    mini_val = NuScenesBEV(dataroot, "v1.0-mini", "mini_val", image=INPUT, nusc=nusc)
    assert [entry.token for entry in val.entries] == [entry.token for entry in mini_val.entries]
    assert len(val) == SAMPLES_PER_SCENE
    assert not {entry.token for entry in val.entries} & {entry.token for entry in train_set.entries}
    assert set(val.label_sets) == {"default"} and val.label_sets["default"] == (SETTING2, "mask")
    with pytest.raises(ValueError, match="unknown split 'everything'"):
        NuScenesBEV(dataroot, "v1.0-mini", "everything", nusc=nusc)
    with pytest.raises(ValueError, match="no scene of split 'test'"):
        NuScenesBEV(dataroot, "v1.0-mini", "test", nusc=nusc)
    with pytest.raises(ValueError, match="label set 'bad'"):
        NuScenesBEV(dataroot, "v1.0-mini", "val", label_sets={"bad": (SETTING2, "hide")}, nusc=nusc)


def test_sample_contract(train_set: NuScenesBEV) -> None:
    sample = train_set[1]
    assert sample["images"].shape == (6, 3, INPUT.height, INPUT.width) and sample["images"].dtype == torch.uint8
    assert sample["lidar2img"].shape == (6, 4, 4) and sample["lidar2img"].dtype == torch.float32
    assert sample["intrinsics"].shape == (6, 3, 3) and sample["intrinsics"].dtype == torch.float32
    assert isinstance(sample["sample_token"], str) and sample["sample_token"] == train_set.entries[1].token
    assert sample["images"].is_contiguous() and int(sample["images"].max()) > int(sample["images"].min())
    assert set(sample["targets"]) == set(LABEL_SETS)
    for name, (grid, _) in LABEL_SETS.items():
        targets = sample["targets"][name]
        assert targets["segmentation"].shape == grid.shape and targets["offset"].shape == (2, *grid.shape)
        assert targets["centerness"].shape == (1, *grid.shape)
        assert int((targets["segmentation"] == 1).sum()) > 20, f"{name}: no vehicle near the ego"
    kept, ignored = sample["targets"]["setting2"], sample["targets"]["cvt"]
    assert torch.equal(kept["segmentation"] > 0, ignored["segmentation"] > 0)  # the same cells, some set to 255
    resize = resize_crop_for(*IMAGE_SIZE, INPUT)
    np.testing.assert_allclose(
        sample["intrinsics"][1, 0, 0], train_set.entries[1].intrinsics[1, 0, 0] * resize.scale, rtol=1e-6
    )


def test_lidar2img_agrees_with_devkit_view_points(train_set: NuScenesBEV, nusc: NuScenes) -> None:
    resize = resize_crop_for(*IMAGE_SIZE, INPUT)
    compared = 0
    for index in range(len(train_set)):
        sample = train_set[index]
        record = nusc.get("sample", sample["sample_token"])
        # The devkit's boxes in the BEV frame (flat ego at the lidar time) and in each camera frame.
        _, bev_boxes, _ = nusc.get_sample_data(record["data"]["LIDAR_TOP"], use_flat_vehicle_coordinates=True)
        bev_corners = {box.token: box.corners() for box in bev_boxes}
        for camera, channel in enumerate(CAMERA_NAMES):
            _, camera_boxes, intrinsic = nusc.get_sample_data(record["data"][channel])
            projection = sample["lidar2img"][camera].double().numpy()
            for box in camera_boxes:
                corners = box.corners()
                if corners[2].min() < 1.0:
                    continue
                devkit = view_points(corners, intrinsic, normalize=True)[:2]
                expected = np.stack([devkit[0] * resize.scale, devkit[1] * resize.scale - resize.crop_top])
                homogeneous = np.concatenate([bev_corners[box.token], np.ones((1, 8))])
                ours = projection @ homogeneous
                np.testing.assert_allclose(ours[:2] / ours[2], expected, atol=1e-3, rtol=0)
                np.testing.assert_allclose(ours[2], corners[2], atol=1e-4, rtol=0)
                compared += 1
    assert compared > 100


def test_footprints_agree_with_devkit_flat_boxes(train_set: NuScenesBEV, nusc: NuScenes) -> None:
    entry = train_set.entries[2]
    lidar_token = nusc.get("sample", entry.token)["data"]["LIDAR_TOP"]
    _, boxes, _ = nusc.get_sample_data(lidar_token, use_flat_vehicle_coordinates=True)
    assert len(boxes) == len(entry.boxes.categories) > 10
    for box, footprint, category in zip(boxes, entry.boxes.footprints, entry.boxes.categories, strict=True):
        assert box.name == category
        devkit = box.bottom_corners()[:2].T  # (4, 2): front-left, front-right, rear-right, rear-left
        assert {tuple(np.round(p, 6)) for p in devkit} == {tuple(np.round(p, 6)) for p in footprint}


def test_rendered_vehicles_fall_inside_their_annotated_boxes(dataroot: Path, nusc: NuScenes) -> None:
    scene_index, sample_index = 1, 2
    plan = plan_scene(scene_index, scene_names(NUM_SCENES)[scene_index], SAMPLES_PER_SCENE, SEED)
    renders = render_sample(plan, SceneMesh.build(plan), ground_texture(plan), sample_index, *IMAGE_SIZE)
    tokens = Tokens(SEED)
    sample = nusc.get("sample", tokens("sample", scene_index, sample_index))
    checked = 0
    for channel, rendered in zip(CAMERA_NAMES, renders, strict=True):
        path, boxes, intrinsic = nusc.get_sample_data(sample["data"][channel])
        written = cv2.imread(path)[..., ::-1].astype(np.float32)
        assert np.abs(written - rendered.image).mean() < 4.0, "the re-render must reproduce the written JPEG"
        by_token = {box.token: box for box in boxes}
        for index, obj in enumerate(plan.objects):
            pixels = rendered.ids == index + 1
            box = by_token.get(tokens("sample_annotation", scene_index, sample_index, index))
            if "vehicle" not in obj.category or pixels.sum() < 20 or box is None or box.corners()[2].min() < 0.5:
                continue
            hull = cv2.convexHull(view_points(box.corners(), intrinsic, normalize=True)[:2].T.astype(np.float32))
            inside = np.zeros(pixels.shape, np.uint8)
            cv2.fillConvexPoly(inside, np.round((hull[:, 0] - 0.5) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
            inside = cv2.dilate(inside, np.ones((3, 3), np.uint8)).astype(bool)
            assert not (pixels & ~inside).any(), f"{channel}: {obj.category} {index} paints outside its box"
            checked += 1
    assert checked >= 5


def test_visibility_comes_from_occlusion() -> None:
    base = plan_scene(0, "scene-0061", 1, seed=0)
    lane = base.ego_lane_l
    bus = SceneObject("vehicle.bus.rigid", (2.6, 11.0, 3.3), (200, 40, 40), (18.0, lane), 0.0, 0.0, None)
    hidden = SceneObject("vehicle.car", (1.8, 4.5, 1.5), (40, 40, 200), (30.0, lane), 0.0, 0.0, None)
    beside = SceneObject("vehicle.car", (1.8, 4.5, 1.5), (40, 200, 40), (10.0, -lane), 0.0, 0.0, None)
    plan = dataclasses.replace(base, objects=(bus, hidden, beside))
    renders = render_sample(plan, SceneMesh.build(plan), ground_texture(plan), 0, 320, 180)
    fractions = visible_fractions(renders, 3)
    assert [visibility_token(f) for f in fractions] == ["4", "1", "4"], fractions
    assert fractions[1] < 0.05


def test_generation_is_reproducible_and_bounded(tmp_path: Path) -> None:
    first, second, other = (
        write_synthetic_dataset(tmp_path / name, 1, 2, seed=seed, image_size=(160, 96), workers=workers, progress=False)
        for name, seed, workers in (("a", 3, 1), ("b", 3, 2), ("c", 4, 1))
    )
    for table in ("sample_annotation", "ego_pose", "sample_data"):
        assert (first / "v1.0-mini" / f"{table}.json").read_bytes() == (
            second / "v1.0-mini" / f"{table}.json"
        ).read_bytes()
    assert (first / "v1.0-mini/sample_annotation.json").read_bytes() != (
        other / "v1.0-mini/sample_annotation.json"
    ).read_bytes()
    images = sorted((first / "samples" / "CAM_BACK").iterdir())
    assert len(images) == 2
    assert images[0].read_bytes() == (second / "samples" / "CAM_BACK" / images[0].name).read_bytes()
    with pytest.raises(ValueError, match="mini-split names"):
        write_synthetic_dataset(tmp_path / "d", num_scenes=11, progress=False)


def test_bad_dataroots_get_clear_errors(dataroot: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"dataroot .*nowhere does not exist"):
        NuScenesBEV(tmp_path / "nowhere", "v1.0-mini")
    with pytest.raises(FileNotFoundError, match=r"version folder .*v1\.0-trainval does not exist.*v1\.0-mini"):
        NuScenesBEV(dataroot, "v1.0-trainval")
    broken = tmp_path / "broken"
    shutil.copytree(dataroot, broken)
    (broken / "v1.0-mini" / "attribute.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"table file .*attribute\.json is missing"):
        NuScenesBEV(broken, "v1.0-mini")


def test_missing_image_is_named(dataroot: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(dataroot, copy)
    dataset = NuScenesBEV(copy, "v1.0-mini", "val", image=INPUT)
    missing = Path(dataset.entries[0].image_paths[3])
    missing.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{missing.name} does not exist \(sample .*, CAM_BACK_LEFT\)"):
        dataset[0]
    assert dataset[1]["images"].shape[0] == 6


def test_sample_without_all_cameras_is_named(dataroot: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(dataroot, copy)
    table = copy / "v1.0-mini" / "sample_data.json"
    records = json.loads(table.read_text())
    channels = {record["calibrated_sensor_token"]: record["filename"].split("/")[1] for record in records}
    victim = next(r for r in records if channels[r["calibrated_sensor_token"]] == "CAM_FRONT_RIGHT")
    table.write_text(json.dumps([r for r in records if r["token"] != victim["token"]]))
    with pytest.raises(
        DatasetError,
        match=rf"sample_data\.json: sample {victim['sample_token']} of scene .* no keyframe sample_data for "
        r"\['CAM_FRONT_RIGHT'\]",
    ):
        NuScenesBEV(copy, "v1.0-mini", "train")


def test_non_finite_calibration_is_named(dataroot: Path, nusc: NuScenes, monkeypatch: pytest.MonkeyPatch) -> None:
    sample = nusc.get("sample", NuScenesBEV(dataroot, "v1.0-mini", "val", image=INPUT, nusc=nusc).entries[0].token)
    camera = nusc.get("sample_data", sample["data"]["CAM_BACK"])
    calibration = nusc.get("calibrated_sensor", camera["calibrated_sensor_token"])
    intrinsic = [list(row) for row in calibration["camera_intrinsic"]]
    intrinsic[0][0] = math.nan
    monkeypatch.setitem(calibration, "camera_intrinsic", intrinsic)
    with pytest.raises(
        DatasetError,
        match=rf"calibrated_sensor\.json: record {calibration['token']}: field 'camera_intrinsic': expected a 3x3 "
        r"matrix .* found list \[\[nan,",
    ):
        NuScenesBEV(dataroot, "v1.0-mini", "val", image=INPUT, nusc=nusc)
    intrinsic[0][0] = 0.0  # finite, but the camera is singular: every point lands on one column
    with pytest.raises(
        DatasetError,
        match=rf"calibrated_sensor\.json: record {calibration['token']} \(CAM_BACK of sample {sample['token']}, "
        rf"with ego_pose {camera['ego_pose_token']}\): its lidar2img has a singular 3x3 block",
    ):
        NuScenesBEV(dataroot, "v1.0-mini", "val", image=INPUT, nusc=nusc)


def test_dataloader_with_worker_processes(train_set: NuScenesBEV) -> None:
    restored = pickle.loads(pickle.dumps(train_set))
    assert restored.nusc is None and len(pickle.dumps(train_set)) < 2_000_000
    assert torch.equal(restored[0]["targets"]["setting1"]["instance"], train_set[0]["targets"]["setting1"]["instance"])
    orders = []
    for _ in range(2):
        loader = make_dataloader(train_set, batch_size=3, shuffle=True, num_workers=2, seed=5)
        batches = list(loader)
        orders.append([token for batch in batches for token in batch["sample_token"]])
    assert orders[0] == orders[1] and sorted(orders[0]) == sorted(entry.token for entry in train_set.entries)
    assert orders[0] != [entry.token for entry in train_set.entries]
    batch = batches[0]
    assert batch["images"].shape == (3, 6, 3, INPUT.height, INPUT.width)
    assert batch["targets"]["setting1"]["offset"].shape == (3, 2, *SETTING1.shape)
    assert batch["targets"]["cvt"]["segmentation"].dtype == torch.int64


def test_dataloader_uses_a_distributed_sampler_when_initialised(train_set: NuScenesBEV, tmp_path: Path) -> None:
    import torch.distributed as dist
    from torch.utils.data import DistributedSampler

    assert not isinstance(make_dataloader(train_set, 2, True, 0, distributed=True).sampler, DistributedSampler)
    if dist.is_initialized():
        pytest.skip("another test left a process group initialised")
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'rendezvous'}", rank=0, world_size=1)
    try:
        loader = make_dataloader(train_set, 2, True, 0, distributed=True, seed=1)
        assert isinstance(loader.sampler, DistributedSampler) and len(loader) == math.ceil(len(train_set) / 2)
    finally:
        dist.destroy_process_group()


def test_collate_stacks_recursively_and_names_mismatches() -> None:
    samples = [
        {"x": torch.zeros(2, 3), "name": "a", "targets": {"t": {"seg": torch.ones(4)}}},
        {"x": torch.ones(2, 3), "name": "b", "targets": {"t": {"seg": torch.zeros(4)}}},
    ]
    batch = collate(samples)
    assert batch["x"].shape == (2, 2, 3) and batch["name"] == ["a", "b"]
    assert batch["targets"]["t"]["seg"].tolist() == [[1.0] * 4, [0.0] * 4]
    samples[1]["x"] = torch.ones(3, 3)
    with pytest.raises(ValueError, match="'x' has different shapes"):
        collate(samples)
    with pytest.raises(ValueError, match="at least one sample"):
        collate([])
