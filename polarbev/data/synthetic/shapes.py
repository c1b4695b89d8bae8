"""What each object category looks like: a few coloured boxes inside the annotated box.

A part is an axis-aligned box in the object's frame (x along the length, forward; y left;
z up from the ground; metres, the annotated box spans x in +-length/2, y in +-width/2,
z in [0, height]) with one colour per visible face. Every part of an annotated object stays
inside its annotated box, so rendered pixels always fall inside the box's projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polarbev.data.synthetic.scene import SceneObject

Colour = tuple[int, int, int]

GLASS: Colour = (38, 46, 58)
TYRE: Colour = (24, 24, 26)
SKIN: Colour = (205, 165, 135)
WHITE: Colour = (230, 230, 228)
TAIL_LIGHT: Colour = (170, 20, 20)
HEAD_LIGHT: Colour = (235, 235, 210)

FACES = ("front", "back", "left", "right", "top")
"""Face names of a part: +x, -x, +y, -y, +z (the bottom face is never seen from above ground)."""


@dataclass(frozen=True)
class Part:
    """One box of an object: ``bounds`` (x0, x1, y0, y1, z0, z1) metres and a colour per face."""

    bounds: tuple[float, float, float, float, float, float]
    colours: dict[str, Colour]


def _part(obj: SceneObject, box: tuple[float, ...], sides: Colour, top: Colour | None = None, **faces: Colour) -> Part:
    """A part given in fractions of the object's (length, width, height): x and y in [-0.5, 0.5],
    z in [0, 1]. ``sides`` colours all four vertical faces unless ``faces`` overrides one."""
    width, length, height = obj.size
    scale = np.array([length, length, width, width, height, height])
    colours = dict.fromkeys(("front", "back", "left", "right"), sides) | {"top": top or sides} | faces
    return Part(tuple(float(v) for v in np.asarray(box) * scale), colours)  # type: ignore[arg-type]


def _wheels(obj: SceneObject, axles: tuple[float, ...], height: float = 0.3) -> list[Part]:
    return [
        _part(obj, (x - 0.08, x + 0.08, y0, y1, 0.0, height), TYRE)
        for x in axles
        for y0, y1 in ((-0.5, -0.3), (0.3, 0.5))
    ]


def _shade(colour: Colour, factor: float) -> Colour:
    return tuple(int(min(255, c * factor)) for c in colour)  # type: ignore[return-value]


def _car(obj: SceneObject) -> list[Part]:
    body = obj.colour
    lights = [_part(obj, (-0.5, -0.48, y0, y1, 0.38, 0.5), TAIL_LIGHT) for y0, y1 in ((0.28, 0.46), (-0.46, -0.28))] + [
        _part(obj, (0.48, 0.5, y0, y1, 0.38, 0.48), HEAD_LIGHT) for y0, y1 in ((0.28, 0.46), (-0.46, -0.28))
    ]
    return [
        _part(obj, (-0.49, 0.49, -0.48, 0.48, 0.15, 0.56), body),
        _part(obj, (-0.32, 0.18, -0.43, 0.43, 0.56, 1.0), GLASS, top=body),
        *_wheels(obj, (0.3, -0.3)),
        *lights,
    ]


def _truck(obj: SceneObject) -> list[Part]:
    return [
        _part(obj, (0.28, 0.5, -0.48, 0.48, 0.12, 0.6), obj.colour),
        _part(obj, (0.28, 0.48, -0.46, 0.46, 0.6, 0.85), GLASS, top=obj.colour),
        _part(obj, (-0.5, 0.26, -0.5, 0.5, 0.12, 1.0), _shade(WHITE, 0.95)),
        *_wheels(obj, (0.38, -0.2, -0.38), 0.28),
    ]


def _bus(obj: SceneObject) -> list[Part]:
    return [
        _part(obj, (-0.5, 0.5, -0.5, 0.5, 0.08, 0.5), obj.colour),
        _part(obj, (-0.49, 0.49, -0.49, 0.49, 0.5, 0.86), GLASS),
        _part(obj, (-0.5, 0.5, -0.5, 0.5, 0.86, 1.0), obj.colour),
        *_wheels(obj, (0.36, -0.3), 0.22),
    ]


def _two_wheeler(obj: SceneObject, rider: bool) -> list[Part]:
    parts = [
        _part(obj, (0.3, 0.5, -0.15, 0.15, 0.0, 0.4), TYRE),
        _part(obj, (-0.5, -0.3, -0.15, 0.15, 0.0, 0.4), TYRE),
        _part(obj, (-0.3, 0.3, -0.3, 0.3, 0.25, 0.55), obj.colour),
    ]
    if rider:
        parts += [
            _part(obj, (-0.22, 0.1, -0.45, 0.45, 0.55, 0.88), (45, 45, 55)),
            _part(obj, (-0.12, 0.06, -0.2, 0.2, 0.88, 1.0), obj.colour),
        ]
    return parts


def _pedestrian(obj: SceneObject) -> list[Part]:
    return [
        _part(obj, (-0.25, 0.25, -0.35, 0.35, 0.0, 0.47), _shade(obj.colour, 0.45)),
        _part(obj, (-0.35, 0.35, -0.5, 0.5, 0.47, 0.84), obj.colour),
        _part(obj, (-0.2, 0.2, -0.2, 0.2, 0.86, 1.0), SKIN),
    ]


def _barrier(obj: SceneObject) -> list[Part]:
    return [
        _part(obj, (-0.5, 0.5, -0.5, 0.5, z / 4, (z + 1) / 4), obj.colour if z % 2 == 0 else WHITE) for z in range(4)
    ]


def _cone(obj: SceneObject) -> list[Part]:
    tiers = ((0.5, 0.0, 0.08, obj.colour), (0.36, 0.08, 0.4, obj.colour), (0.28, 0.4, 0.65, WHITE))
    tiers += ((0.18, 0.65, 1.0, obj.colour),)
    return [_part(obj, (-r, r, -r, r, z0, z1), colour) for r, z0, z1, colour in tiers]


def _building(obj: SceneObject) -> list[Part]:
    """A block with dark window bands every 3.2 m (bands stand 3 cm proud of the facade)."""
    width, length, height = obj.size
    parts = [Part((-length / 2, length / 2, -width / 2, width / 2, 0.0, height), dict.fromkeys(FACES, obj.colour))]
    for floor_base in np.arange(1.2, height - 1.5, 3.2):
        bounds = (
            -length / 2 + 1.0,
            length / 2 - 1.0,
            -width / 2 - 0.03,
            width / 2 + 0.03,
            floor_base,
            floor_base + 1.4,
        )
        parts.append(Part(tuple(float(v) for v in bounds), dict.fromkeys(FACES, GLASS)))  # type: ignore[arg-type]
    return parts


BUILDERS = {
    "vehicle.car": _car,
    "vehicle.truck": _truck,
    "vehicle.bus.rigid": _bus,
    "vehicle.motorcycle": lambda obj: _two_wheeler(obj, rider=True),
    "vehicle.bicycle": lambda obj: _two_wheeler(obj, rider=False),
    "human.pedestrian.adult": _pedestrian,
    "movable_object.barrier": _barrier,
    "movable_object.trafficcone": _cone,
    "building": _building,
}


def object_parts(obj: SceneObject) -> list[Part]:
    """The parts of ``obj``; ``KeyError`` names an unknown category."""
    if obj.category not in BUILDERS:
        raise KeyError(f"no shape for category {obj.category!r}; known: {sorted(BUILDERS)}")
    return BUILDERS[obj.category](obj)
