"""Write a synthetic dataset in the nuScenes format (``v1.0-mini``), readable by the devkit.

Each scene (:mod:`polarbev.data.synthetic.scene`) is rendered through the six-camera rig
(:mod:`polarbev.data.synthetic.rig`) at every 2 Hz keyframe: the world is frozen at the sample (lidar)
time and each camera sees it from the ego pose at its own trigger time, which is recorded in
its own ``ego_pose`` record, as in nuScenes. Visibility tokens come from the renderer's z-buffer:
the fraction of an object's pixels, over all six cameras, that no nearer object hides.
Scene names are the devkit's mini-split names, so ``create_splits_scenes()["mini_train"]`` and
``["mini_val"]`` select the synthetic train and val scenes.
"""

from __future__ import annotations

import math
import sys
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from nuscenes.utils.geometry_utils import transform_matrix
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion
from tqdm import tqdm

from polarbev.atomic import disk_full_cause, disk_full_error
from polarbev.data.nuscenes_names import LIDAR_CHANNEL
from polarbev.data.synthetic.ground import drivable_mask, ground_texture
from polarbev.data.synthetic.lidar import lidar_sweep
from polarbev.data.synthetic.render import Rendered, SceneMesh, View, pose_mesh, render_view, texture_from_world
from polarbev.data.synthetic.rig import LIDAR_ROTATION, LIDAR_TRANSLATION, RIG, CameraSpec
from polarbev.data.synthetic.scene import ScenePlan, plan_scene
from polarbev.data.synthetic.staging import discard, new_staging_folder, publish
from polarbev.data.synthetic.tables import Tokens, linked, static_tables, visibility_token, write_tables
from polarbev.data.synthetic.workers import WorkerPool, sigterm_as_exit, stop_signals_deferred
from polarbev.errors import WorkerError

VERSION = "v1.0-mini"
ANNOTATION_RADIUS = 75.0
"""Objects within this many metres of the lidar are annotated (covers both BEV settings' corners)."""
JPEG_QUALITY = 90


def scene_names(num_scenes: int) -> list[str]:
    """The first ``num_scenes`` of the devkit's mini scenes, val scenes interleaved (2nd and 7th) so
    that any dataset of two or more scenes has both a train and a val split."""
    splits = create_splits_scenes(verbose=False)
    train, val = list(splits["mini_train"]), list(splits["mini_val"])
    order = [train[0], val[0], *train[1:5], val[1], *train[5:]]
    if not 1 <= num_scenes <= len(order):
        raise ValueError(
            f"num_scenes must be in 1..{len(order)}: the synthetic dataset is a {VERSION} dataset whose scene names "
            f"must be the devkit's mini-split names ({len(train)} train + {len(val)} val) so that "
            f"create_splits_scenes() splits it; got {num_scenes}. Use more samples_per_scene for a bigger dataset."
        )
    return order[:num_scenes]


@dataclass(frozen=True)
class CameraShot:
    """One camera at one sample: its spec, trigger timestamp (us), ego pose at that time and view."""

    spec: CameraSpec
    timestamp: int
    ego_translation: np.ndarray
    ego_rotation: Quaternion
    view: View


def camera_shots(plan: ScenePlan, sample: int, width: int, height: int) -> list[CameraShot]:
    """The six camera shots of ``sample`` in CAMERA_NAMES order."""
    shots = []
    for spec in RIG:
        timestamp = plan.sample_time_us(sample) + spec.time_offset_us()
        translation, rotation = plan.ego_pose(timestamp)
        world_from_cam = transform_matrix(translation, rotation) @ transform_matrix(spec.translation, spec.rotation())
        view = View(spec.intrinsics(width, height), np.linalg.inv(world_from_cam), width, height)
        shots.append(CameraShot(spec, timestamp, translation, rotation, view))
    return shots


def render_sample(
    plan: ScenePlan, mesh: SceneMesh, texture: np.ndarray, sample: int, width: int, height: int
) -> list[Rendered]:
    """Render the six cameras of ``sample`` (the world posed at the sample time)."""
    state = pose_mesh(plan, mesh, plan.seconds(plan.sample_time_us(sample)))
    world_to_texture = texture_from_world(plan)
    return [
        render_view(shot.view, state, texture, world_to_texture) for shot in camera_shots(plan, sample, width, height)
    ]


def visible_fractions(renders: list[Rendered], num_objects: int) -> np.ndarray:
    """(K,) fraction of each object's unoccluded pixels that are visible, summed over the views
    (0 for objects no camera sees)."""
    visible = np.zeros(num_objects + 1, np.int64)
    footprint = np.zeros(num_objects + 1, np.int64)
    for rendered in renders:
        visible += np.bincount(rendered.ids.ravel(), minlength=num_objects + 1)
        footprint += rendered.footprint
    return visible[1:] / np.maximum(footprint[1:], 1)


def file_name(plan: ScenePlan, channel: str, timestamp: int) -> str:
    """Dataroot-relative path of a sample file, nuScenes style."""
    extension = "pcd.bin" if channel == LIDAR_CHANNEL else "jpg"
    return f"samples/{channel}/{log_name(plan)}__{channel}__{timestamp}.{extension}"


def log_name(plan: ScenePlan) -> str:
    return f"polarbev-synthetic-{plan.seed}-{plan.name}"


def lidar_from_world(plan: ScenePlan, sample: int) -> np.ndarray:
    translation, rotation = plan.ego_pose(plan.sample_time_us(sample))
    world_from_lidar = transform_matrix(translation, rotation) @ transform_matrix(LIDAR_TRANSLATION, LIDAR_ROTATION)
    return np.linalg.inv(world_from_lidar)


@dataclass(frozen=True)
class _Chunk:
    """A worker's job: consecutive samples of one scene (the scene texture is built once per chunk)."""

    plan: ScenePlan
    samples: tuple[int, ...]
    root: str
    width: int
    height: int
    map_file: str | None

    def description(self) -> str:
        """What the chunk writes, for error messages: ``scene-0061 samples 0..4``."""
        return f"{self.plan.name} samples {self.samples[0]}..{self.samples[-1]}"


def _write_image(path: Path, image: np.ndarray, parameters: tuple[int, ...] = ()) -> None:
    """Encode ``image`` ((H, W) or (H, W, 3) BGR uint8) in the format of ``path``'s suffix and write it.

    ``cv2.imwrite`` only returns False when it cannot write (a full disk, a missing folder);
    Python's own write raises the ``OSError`` that names the file and the reason.
    """
    encoded, data = cv2.imencode(path.suffix, image, list(parameters))
    if not encoded:
        raise ValueError(f"OpenCV could not encode a {image.shape} {image.dtype} image as {path.suffix} for {path}")
    path.write_bytes(data.tobytes())


def _run_chunk(chunk: _Chunk) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Render, write images, lidar and (for the first chunk of a scene) the map; return per sample
    (scene index, sample, visible fraction (K,), lidar points per object (K,))."""
    cv2.setNumThreads(1)
    plan, root = chunk.plan, Path(chunk.root)
    if chunk.map_file is not None:
        _write_image(root / chunk.map_file, drivable_mask(plan))
    texture, mesh = ground_texture(plan), SceneMesh.build(plan)
    sizes = np.array([obj.size for obj in plan.objects])
    annotated = np.array([obj.annotated for obj in plan.objects])
    results = []
    for sample in chunk.samples:
        renders = render_sample(plan, mesh, texture, sample, chunk.width, chunk.height)
        for shot, rendered in zip(camera_shots(plan, sample, chunk.width, chunk.height), renders, strict=True):
            path = root / file_name(plan, shot.spec.channel, shot.timestamp)
            _write_image(
                path, np.ascontiguousarray(rendered.image[..., ::-1]), (cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY)
            )
        fraction = visible_fractions(renders, len(plan.objects))
        centres, yaws = plan.object_boxes(plan.seconds(plan.sample_time_us(sample)))
        rng = np.random.default_rng([plan.seed, plan.index, sample, 2])
        points, counts = lidar_sweep(rng, lidar_from_world(plan, sample), centres, yaws, sizes, annotated)
        points.tofile(root / file_name(plan, LIDAR_CHANNEL, plan.sample_time_us(sample)))
        results.append((plan.index, sample, fraction, counts))
    return results


def _calibration_records(plan: ScenePlan, tokens: Tokens, width: int, height: int) -> list[dict[str, Any]]:
    """One calibrated_sensor record per sensor of the scene's log (camera intrinsics at the image size)."""
    sensors = [
        (spec.channel, spec.translation, spec.rotation(), spec.intrinsics(width, height).tolist()) for spec in RIG
    ]
    sensors.append((LIDAR_CHANNEL, LIDAR_TRANSLATION, LIDAR_ROTATION, []))
    return [
        {
            "token": tokens("calibrated_sensor", plan.index, channel),
            "sensor_token": tokens("sensor", channel),
            "translation": list(translation),
            "rotation": [float(v) for v in rotation.elements],
            "camera_intrinsic": intrinsic,
        }
        for channel, translation, rotation, intrinsic in sensors
    ]


def _sensor_records(
    plan: ScenePlan, tokens: Tokens, sample: int, width: int, height: int
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(ego_pose, sample_data) record pairs of one sample: six cameras, then the lidar (``prev``/``next``
    are linked later, per channel)."""
    shots = [
        (shot.spec.channel, shot.timestamp, shot.ego_translation, shot.ego_rotation, width, height, "jpg")
        for shot in camera_shots(plan, sample, width, height)
    ]
    lidar_time = plan.sample_time_us(sample)
    shots.append((LIDAR_CHANNEL, lidar_time, *plan.ego_pose(lidar_time), 0, 0, "pcd"))
    records = []
    for channel, timestamp, translation, rotation, shot_width, shot_height, file_format in shots:
        pose = {
            "token": tokens("ego_pose", plan.index, sample, channel),
            "timestamp": timestamp,
            "translation": [float(v) for v in translation],
            "rotation": [float(v) for v in rotation.elements],
        }
        data = {
            "token": tokens("sample_data", plan.index, sample, channel),
            "sample_token": tokens("sample", plan.index, sample),
            "ego_pose_token": pose["token"],
            "calibrated_sensor_token": tokens("calibrated_sensor", plan.index, channel),
            "timestamp": timestamp,
            "fileformat": file_format,
            "is_key_frame": True,
            "height": shot_height,
            "width": shot_width,
            "filename": file_name(plan, channel, timestamp),
        }
        records.append((pose, data))
    return records


def _annotation_records(
    plan: ScenePlan, tokens: Tokens, sample: int, fraction: np.ndarray, lidar_counts: np.ndarray
) -> dict[int, dict[str, Any]]:
    """Object index -> sample_annotation record, for the objects within :data:`ANNOTATION_RADIUS`."""
    lidar_time = plan.sample_time_us(sample)
    centres, yaws = plan.object_boxes(plan.seconds(lidar_time))
    near = np.linalg.norm(centres[:, :2] - plan.ego_pose(lidar_time)[0][:2], axis=1) <= ANNOTATION_RADIUS
    records = {}
    for index, obj in enumerate(plan.objects):
        if not (obj.annotated and near[index]):
            continue
        rotation = Quaternion(axis=(0.0, 0.0, 1.0), angle=float(yaws[index]))
        records[index] = {
            "token": tokens("sample_annotation", plan.index, sample, index),
            "sample_token": tokens("sample", plan.index, sample),
            "instance_token": tokens("instance", plan.index, index),
            "visibility_token": visibility_token(float(fraction[index])),
            "attribute_tokens": [tokens("attribute", obj.attribute)] if obj.attribute else [],
            "translation": [float(v) for v in centres[index]],
            "size": list(obj.size),
            "rotation": [float(v) for v in rotation.elements],
            "num_lidar_pts": int(lidar_counts[index]),
            "num_radar_pts": 0,
        }
    return records


def _scene_tables(
    plan: ScenePlan,
    results: dict[int, tuple[np.ndarray, np.ndarray]],
    tokens: Tokens,
    width: int,
    height: int,
    map_file: str,
) -> dict[str, list[dict[str, Any]]]:
    """All records of one scene (everything but the static tables); ``results`` maps a sample to its
    (visible fraction, lidar points) per object."""
    key = plan.index
    log = {
        "token": tokens("log", key),
        "logfile": log_name(plan),
        "vehicle": "polarbev-sim",
        "date_captured": "2018-08-01",
        "location": "synthetic-town",
    }
    samples = linked(
        [
            {
                "token": tokens("sample", key, k),
                "timestamp": plan.sample_time_us(k),
                "scene_token": tokens("scene", key),
            }
            for k in range(plan.num_samples)
        ]
    )
    poses: list[dict[str, Any]] = []
    channel_data: dict[str, list[dict[str, Any]]] = {}
    tracks: dict[int, list[dict[str, Any]]] = {}
    for k in range(plan.num_samples):
        for pose, data in _sensor_records(plan, tokens, k, width, height):
            poses.append(pose)
            channel_data.setdefault(data["filename"].split("/")[1], []).append(data)
        for index, record in _annotation_records(plan, tokens, k, *results[k]).items():
            tracks.setdefault(index, []).append(record)
    instances = [
        {
            "token": tokens("instance", key, index),
            "category_token": tokens("category", plan.objects[index].category),
            "nbr_annotations": len(track),
            "first_annotation_token": track[0]["token"],
            "last_annotation_token": track[-1]["token"],
        }
        for index, track in tracks.items()
    ]
    layout = plan.layout
    description = (
        f"synthetic street, {layout.lanes} lane(s) each way, "
        f"{'with' if layout.cross_s is not None else 'no'} cross street, ego {plan.ego_speed:.1f} m/s"
    )
    scene = {
        "token": tokens("scene", key),
        "log_token": log["token"],
        "nbr_samples": plan.num_samples,
        "first_sample_token": samples[0]["token"],
        "last_sample_token": samples[-1]["token"],
        "name": plan.name,
        "description": description,
    }
    return {
        "calibrated_sensor": _calibration_records(plan, tokens, width, height),
        "ego_pose": poses,
        "sample_data": [record for records in channel_data.values() for record in linked(records)],
        "log": [log],
        "scene": [scene],
        "sample": samples,
        "sample_annotation": [record for track in tracks.values() for record in linked(track)],
        "instance": instances,
        "map": [
            {
                "category": "semantic_prior",
                "token": tokens("map", key),
                "filename": map_file,
                "log_tokens": [log["token"]],
            }
        ],
    }


def write_synthetic_dataset(
    root: str | Path,
    num_scenes: int = 10,
    samples_per_scene: int = 40,
    seed: int = 0,
    image_size: tuple[int, int] = (1600, 900),
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Write a synthetic ``v1.0-mini`` dataset under ``root`` and return ``root``.

    Everything is written into ``root/.polarbev-partial-<pid>`` first and moved into ``root`` once
    complete (:mod:`polarbev.data.synthetic.staging`), replacing files of the same names. Ctrl-C,
    SIGTERM, a dead worker or any error stops the writer at once, kills its workers and removes
    the partial copy: ``root`` is left as it was (absent, if it was). After SIGTERM the exception is
    ``SystemExit(143)``.

    Args:
        root: the dataroot to create (``root/v1.0-mini/*.json``, ``root/samples/<channel>/``, ``root/maps/``).
        num_scenes: 1..10 (the devkit's mini-split scene names; see :func:`scene_names`).
        samples_per_scene: keyframes per scene (2 Hz).
        seed: fixes every random choice; the same arguments give byte-identical tables and images,
            whatever the number of workers.
        image_size: (width, height) of the camera images; intrinsics scale with the width.
        workers: processes rendering in parallel (1 = in this process).
        progress: show a tqdm progress bar on stderr.

    Raises:
        WorkerError: a worker process died (killed, e.g. by the out-of-memory killer); the message
            names its pid, the signal and the scene and samples it was writing.
        DiskFullError: a write failed for want of space or quota (the message names the file).
    """
    width, height = (int(v) for v in image_size)
    if width < 16 or height < 16:
        raise ValueError(f"image_size must be (width, height) of at least 16 x 16 pixels, got {image_size}")
    if samples_per_scene < 1 or workers < 1:
        raise ValueError(f"samples_per_scene and workers must be >= 1, got {samples_per_scene}, {workers}")
    root = Path(root)
    plans = [plan_scene(i, name, samples_per_scene, seed) for i, name in enumerate(scene_names(num_scenes))]
    created = not root.exists()
    with sigterm_as_exit():
        staging = new_staging_folder(root)
        try:
            _write_dataset(staging, plans, Tokens(seed), (width, height), workers, progress)
        except BaseException as error:
            failure = _failure(error, root)  # before the partial copy goes: the free space then is the one that failed
            with stop_signals_deferred():
                discard(staging, root, remove_root=created)
            if failure is not None:
                raise failure from error
            if isinstance(error, (KeyboardInterrupt, SystemExit)):
                print(f"stopped writing the synthetic dataset: {_UNTOUCHED.format(root=root)}", file=sys.stderr)
            raise
        with stop_signals_deferred():
            publish(staging, root, VERSION)
    return root


_UNTOUCHED = "nothing was written to {root}"


def _failure(error: BaseException, root: Path) -> Exception | None:
    """The one-line error to report for a write of ``root`` that ``error`` stopped (a full disk, a dead
    worker), saying that ``root`` is untouched; None to re-raise ``error`` itself."""
    cause = disk_full_cause(error)
    if cause is not None:
        return disk_full_error(Path(cause.filename) if cause.filename else root, cause, _UNTOUCHED.format(root=root))
    if isinstance(error, WorkerError):
        return WorkerError(f"{error}; {_UNTOUCHED.format(root=root)}")
    return None


def _write_dataset(
    root: Path, plans: list[ScenePlan], tokens: Tokens, image_size: tuple[int, int], workers: int, progress: bool
) -> None:
    """Render and write the samples of ``plans`` (in ``workers`` processes) and then the tables, under ``root``."""
    width, height = image_size
    samples_per_scene = plans[0].num_samples
    for channel in (*(spec.channel for spec in RIG), LIDAR_CHANNEL):
        (root / "samples" / channel).mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(parents=True, exist_ok=True)
    map_files = {plan.index: f"maps/{tokens('map', plan.index)}.png" for plan in plans}
    splits = min(samples_per_scene, math.ceil(2 * workers / len(plans))) if workers > 1 else 1
    per_chunk = math.ceil(samples_per_scene / splits)
    chunks = [
        _Chunk(
            plan,
            tuple(range(start, min(start + per_chunk, samples_per_scene))),
            str(root),
            width,
            height,
            map_files[plan.index] if start == 0 else None,
        )
        for plan in plans
        for start in range(0, samples_per_scene, per_chunk)
    ]
    results: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {plan.index: {} for plan in plans}
    total = len(plans) * samples_per_scene
    with (
        tqdm(total=total, desc=f"synthetic {VERSION}", unit="sample", disable=not progress, file=sys.stderr) as bar,
        ExitStack() as stack,
    ):
        if workers == 1:
            outputs = map(_run_chunk, chunks)
        else:
            pool = stack.enter_context(WorkerPool(_run_chunk, min(workers, len(chunks)), _Chunk.description))
            outputs = pool.imap_unordered(chunks)
        for chunk_results in outputs:
            for scene_index, sample, fraction, counts in chunk_results:
                results[scene_index][sample] = (fraction, counts)
            bar.update(len(chunk_results))
    tables = static_tables(tokens)
    for plan in plans:
        for name, records in _scene_tables(
            plan, results[plan.index], tokens, width, height, map_files[plan.index]
        ).items():
            tables.setdefault(name, []).extend(records)
    write_tables(root / VERSION, tables)
