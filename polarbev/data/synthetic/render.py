"""OpenCV rendering of a synthetic scene through one pinhole camera, with a z-buffer.

Image coordinates are continuous with pixel edges at integers (pixel (row, col) covers
[col, col + 1) x [row, row + 1)), the convention under which resizing by s multiplies
fx, fy, cx, cy by s. The ground is the scene texture warped by the ground-plane homography
with distance haze, the sky a vertical gradient, and objects are flat-shaded planar faces
rasterised with an exact per-pixel depth test (the inverse depth of a plane is affine in the
pixel coordinates). Alongside the RGB image comes an id buffer (object index + 1 per pixel,
0 = ground or sky) and, per object, how many pixels it would cover unoccluded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from polarbev.data.synthetic.ground import texture_from_road
from polarbev.data.synthetic.scene import ScenePlan
from polarbev.data.synthetic.shapes import FACES, object_parts
from polarbev.data.transforms import footprint_corners

NEAR = 0.1
"""Near clipping plane, metres along the optical axis."""

FAR = 220.0
HAZE = np.array([200.0, 206.0, 212.0], np.float32)
HAZE_DISTANCE = 260.0
SKY_HORIZON = np.array([208.0, 218.0, 228.0], np.float32)
SKY_ZENITH = np.array([92.0, 138.0, 200.0], np.float32)
SUN_ELEVATION = math.radians(50.0)
AMBIENT, DIFFUSE = 0.55, 0.5
SHADOW_DARKENING = 0.45

_NORMALS = {
    "front": (1.0, 0.0, 0.0),
    "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "top": (0.0, 0.0, 1.0),
}


@dataclass(frozen=True)
class View:
    """A pinhole camera: ``intrinsics`` (3, 3) pixels, ``cam_from_world`` (4, 4), image size."""

    intrinsics: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int


@dataclass(frozen=True)
class Rendered:
    """One rendered view: ``image`` (H, W, 3) RGB uint8, ``ids`` (H, W) int32 (object index + 1,
    0 for ground and sky), ``footprint`` (K + 1,) int64 pixels each object id would cover unoccluded."""

    image: np.ndarray
    ids: np.ndarray
    footprint: np.ndarray


def _face_quad(bounds: tuple[float, ...], face: str) -> np.ndarray:
    x0, x1, y0, y1, z0, z1 = bounds
    quads = {
        "front": ((x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)),
        "back": ((x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)),
        "left": ((x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)),
        "right": ((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)),
        "top": ((x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)),
    }
    return np.array(quads[face])


@dataclass(frozen=True)
class SceneMesh:
    """All object faces of a scene in object frames: ``corners`` (F, 4, 3) metres, ``normals``
    (F, 3), ``colours`` (F, 3) RGB, ``owner`` (F,) object index; ``shadowed`` (K,) which objects
    cast a contact shadow."""

    corners: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    owner: np.ndarray
    shadowed: np.ndarray

    @classmethod
    def build(cls, plan: ScenePlan) -> SceneMesh:
        corners, normals, colours, owner = [], [], [], []
        for index, obj in enumerate(plan.objects):
            for part in object_parts(obj):
                for face in FACES:
                    corners.append(_face_quad(part.bounds, face))
                    normals.append(_NORMALS[face])
                    colours.append(part.colours[face])
                    owner.append(index)
        return cls(
            corners=np.array(corners, np.float64).reshape(-1, 4, 3),
            normals=np.array(normals, np.float64).reshape(-1, 3),
            colours=np.array(colours, np.float32).reshape(-1, 3),
            owner=np.array(owner, np.int64),
            shadowed=np.array([obj.category != "building" for obj in plan.objects], bool),
        )


@dataclass(frozen=True)
class WorldState:
    """The mesh posed at one instant: world ``corners`` (F, 4, 3), ``normals`` (F, 3), shaded
    ``colours`` (F, 3), ``owner`` (F,) object index, contact-shadow quads ``shadows`` (S, 4, 3)
    and the scene's object count."""

    corners: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    owner: np.ndarray
    shadows: np.ndarray
    num_objects: int


def pose_mesh(plan: ScenePlan, mesh: SceneMesh, t: float) -> WorldState:
    """Place every object at its pose at ``t`` seconds and flat-shade its faces by the sun."""
    centres, yaws = plan.object_boxes(t)
    cos, sin = np.cos(yaws), np.sin(yaws)
    rotations = np.zeros((len(yaws), 3, 3))
    rotations[:, 0, 0], rotations[:, 0, 1], rotations[:, 1, 0], rotations[:, 1, 1] = cos, -sin, sin, cos
    rotations[:, 2, 2] = 1.0
    bottoms = centres - np.stack([np.zeros_like(yaws), np.zeros_like(yaws), centres[:, 2]], axis=1)
    rot = rotations[mesh.owner]
    corners = np.einsum("fij,fkj->fki", rot, mesh.corners) + bottoms[mesh.owner][:, None, :]
    normals = np.einsum("fij,fj->fi", rot, mesh.normals)
    sun = np.array(
        [
            math.cos(SUN_ELEVATION) * math.cos(plan.sun_azimuth),
            math.cos(SUN_ELEVATION) * math.sin(plan.sun_azimuth),
            math.sin(SUN_ELEVATION),
        ]
    )
    light = AMBIENT + DIFFUSE * np.clip(normals @ sun, 0.0, None)
    colours = np.clip(mesh.colours * light[:, None].astype(np.float32), 0, 255)
    sizes = np.array([obj.size for obj in plan.objects]).reshape(-1, 3)
    lengths_widths = sizes[mesh.shadowed][:, [1, 0]] + 0.3
    ground = footprint_corners(bottoms[mesh.shadowed, :2], lengths_widths, yaws[mesh.shadowed])
    shadows = np.concatenate([ground, np.full((*ground.shape[:2], 1), 0.02)], axis=2)
    return WorldState(corners, normals, colours, mesh.owner, shadows, len(plan.objects))


def _clip_near(polygon: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (V, 3) to z >= NEAR."""
    out = []
    count = len(polygon)
    for i in range(count):
        current, following = polygon[i], polygon[(i + 1) % count]
        inside_now, inside_next = current[2] >= NEAR, following[2] >= NEAR
        if inside_now:
            out.append(current)
        if inside_now != inside_next:
            alpha = (NEAR - current[2]) / (following[2] - current[2])
            out.append(current + alpha * (following - current))
    return np.array(out).reshape(-1, 3)


def _project(intrinsics: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Camera-frame points (V, 3) with z > 0 to continuous pixels (V, 2)."""
    uvw = points @ intrinsics.T
    return uvw[:, :2] / uvw[:, 2:3]


def _raster(uv: np.ndarray, width: int, height: int) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """Pixels whose centres lie inside the convex polygon ``uv`` (V, 2): the bounding box
    (col0, row0, col1, row1) and a bool mask of its size; ``None`` when nothing is covered."""
    col0, row0 = np.floor(uv.min(axis=0)).astype(int)
    col1, row1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    col0, row0, col1, row1 = max(col0, 0), max(row0, 0), min(col1, width), min(row1, height)
    if col1 <= col0 or row1 <= row0:
        return None
    mask = np.zeros((row1 - row0, col1 - col0), np.uint8)
    # OpenCV puts integer coordinates at pixel centres; ours are at +0.5.
    vertices = np.round((uv - 0.5 - (col0, row0)) * 16).astype(np.int32)
    cv2.fillConvexPoly(mask, vertices, 1, lineType=cv2.LINE_8, shift=4)
    return (col0, row0, col1, row1), mask.astype(bool)


def _sky_colours() -> np.ndarray:
    """(256, 3) uint8 sky colour by elevation sin(angle) quantised to 1/255."""
    elevation = (np.arange(256, dtype=np.float32) / 255.0)[:, None] ** 0.6
    return np.round(SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * elevation).astype(np.uint8)


SKY_COLOURS = _sky_colours()


def _background(view: View, texture: np.ndarray, texture_from_world: np.ndarray) -> np.ndarray:
    """Sky and hazy textured ground (H, W, 3) uint8."""
    K, width, height = view.intrinsics, view.width, view.height
    rotation, translation = view.cam_from_world[:3, :3], view.cam_from_world[:3, 3]
    camera_height = float((-rotation.T @ translation)[2])
    # World ray direction of pixel (u, v) is R^T K^-1 (u, v, 1): its z component is affine in (u, v).
    ray_z = (rotation.T[2] @ np.linalg.inv(K)).astype(np.float32)
    u = np.arange(width, dtype=np.float32) + 0.5
    v = np.arange(height, dtype=np.float32) + 0.5
    dz = ray_z[0] * u[None, :] + (ray_z[1] * v + ray_z[2])[:, None]
    norm = np.sqrt(((u - K[0, 2]) / K[0, 0])[None, :] ** 2 + (((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)[:, None])
    elevation = np.clip(dz / norm * 255.0, 0.0, 255.0).astype(np.uint8)
    image = cv2.LUT(cv2.merge([elevation, elevation, elevation]), SKY_COLOURS[None])
    ground_from_world = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])  # (x, y, 0, 1) <- (x, y, 1)
    image_from_world_ground = K @ view.cam_from_world[:3] @ ground_from_world.T
    image_from_texture = image_from_world_ground @ np.linalg.inv(texture_from_world)
    half = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])  # OpenCV integer pixel -> our continuous
    texture_from_image_cv = np.linalg.inv(half) @ np.linalg.inv(image_from_texture) @ half
    ground = cv2.warpPerspective(
        texture,
        texture_from_image_cv,
        (width, height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    on_ground = (dz < -1e-6).astype(np.uint8)
    distance = camera_height * norm / np.maximum(-dz, 1e-6)
    clearness = np.exp(-distance / HAZE_DISTANCE).astype(np.float32)
    haze = np.broadcast_to(HAZE.astype(np.uint8), ground.shape).copy()
    ground = cv2.blendLinear(ground, haze, clearness, 1.0 - clearness)
    cv2.copyTo(ground, on_ground, image)
    return image


def _darken(image: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """``image`` (H, W, 3) uint8 darkened by ``SHADOW_DARKENING * shade`` (H, W) in [0, 1]."""
    weight = (1.0 - SHADOW_DARKENING * shade).astype(np.float32)
    return cv2.blendLinear(image, np.zeros_like(image), weight, 1.0 - weight)


def render_view(view: View, state: WorldState, texture: np.ndarray, texture_from_world: np.ndarray) -> Rendered:
    """Render ``state`` through ``view``. ``texture_from_world`` (3, 3) maps world ground (x, y, 1)
    to continuous texture pixels."""
    width, height, K = view.width, view.height, view.intrinsics
    image = _background(view, texture, texture_from_world)
    rotation, translation = view.cam_from_world[:3, :3], view.cam_from_world[:3, 3]
    shade = np.zeros((height, width), np.float32)
    for quad in state.shadows @ rotation.T + translation:
        polygon = _clip_near(quad)
        covered = _raster(_project(K, polygon), width, height) if len(polygon) >= 3 else None
        if covered is not None:
            (c0, r0, c1, r1), mask = covered
            shade[r0:r1, c0:c1][mask] = 1.0
    image = _darken(image, cv2.GaussianBlur(shade, (0, 0), max(0.8, width / 1600)))

    corners = state.corners @ rotation.T + translation  # (F, 4, 3) camera frame
    normals = state.normals @ rotation.T
    plane_offset = np.einsum("fi,fi->f", normals, corners[:, 0])  # n . p; < 0 when the face looks at us
    depth = corners[..., 2]
    keep = (plane_offset < -1e-9) & (depth.max(axis=1) > NEAR) & (depth.min(axis=1) < FAR)
    in_front = depth.min(axis=1) > NEAR
    uv = (corners @ K.T)[..., :2] / np.maximum(depth, NEAR)[..., None]
    outside = (
        (uv[..., 0].max(1) < 0) | (uv[..., 0].min(1) > width) | (uv[..., 1].max(1) < 0) | (uv[..., 1].min(1) > height)
    )
    keep &= ~(in_front & outside)

    inverse_depth = np.zeros((height, width), np.float32)
    ids = np.zeros((height, width), np.int32)
    stamp = np.zeros((height, width), np.int32)
    footprint = np.zeros(state.num_objects + 1, np.int64)
    K_inv = np.linalg.inv(K)
    for face in np.flatnonzero(keep):
        polygon = _clip_near(corners[face])
        if len(polygon) < 3:
            continue
        covered = _raster(_project(K, polygon), width, height)
        if covered is None:
            continue
        (c0, r0, c1, r1), mask = covered
        a, b, e = normals[face] @ K_inv / plane_offset[face]
        cols = np.arange(c0, c1, dtype=np.float32) + 0.5
        rows = np.arange(r0, r1, dtype=np.float32) + 0.5
        face_inverse_depth = np.float32(a) * cols[None, :] + (np.float32(b) * rows + np.float32(e))[:, None]
        oid = int(state.owner[face]) + 1
        stamp_region = stamp[r0:r1, c0:c1]
        new = mask & (stamp_region != oid)
        footprint[oid] += int(new.sum())
        stamp_region[new] = oid
        zbuf = inverse_depth[r0:r1, c0:c1]
        wins = mask & (face_inverse_depth > zbuf)
        zbuf[wins] = face_inverse_depth[wins]
        ids[r0:r1, c0:c1][wins] = oid
        distance = float(np.linalg.norm(corners[face].mean(axis=0)))
        fog = 1.0 - math.exp(-distance / HAZE_DISTANCE)
        image[r0:r1, c0:c1][wins] = np.round(state.colours[face] * (1.0 - fog) + HAZE * fog).astype(np.uint8)
    return Rendered(image, ids, footprint)


def texture_from_world(plan: ScenePlan) -> np.ndarray:
    """(3, 3) map from world ground (x, y, 1) to continuous ground-texture pixels of ``plan``."""
    return texture_from_road(plan.layout) @ np.linalg.inv(plan.road_to_world_matrix())
