"""The spec of a procedural house: its rooms, doorways and furniture, JSON-serialisable.

Holds the versions and dimensions of the generator (:data:`SPEC_VERSION`, :data:`MESH_VERSION`,
:data:`WALL_HEIGHT`, :data:`DOOR_WIDTH`, ...), the dataclasses :class:`Room`, :class:`Door`,
:class:`HouseObject` and :class:`HouseSpec` (``to_dict`` / ``from_dict`` / ``to_json``) and the
small 2-D geometry they and the generator share (:func:`point_in_polygon`, box corners,
rectangles, the separating-axis overlap test). Generation and validation are in
:mod:`hnr_taichi.world.house_layout`, the mesh in :mod:`hnr_taichi.world.house_mesh`, the files
and the cache in :mod:`hnr_taichi.world.houses`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "CEILING_COLOUR",
    "DOOR_CLEARANCE",
    "DOOR_HEIGHT",
    "DOOR_WIDTH",
    "Door",
    "EXTERIOR_COLOUR",
    "HouseObject",
    "HouseSpec",
    "MESH_VERSION",
    "MIN_ROOM_SIDE",
    "Room",
    "SPEC_VERSION",
    "WALL_HEIGHT",
    "WALL_THICKNESS",
    "point_in_polygon",
]

SPEC_VERSION = 1
# Version of the meshes built from a spec (furniture parts), recorded in every new spec as
# ``mesh_version`` and part of the house cache's key, so a cached .glb of other meshes is never
# used. 1: generic boxes; 2: per-category furniture (doors, drawers, basins). A spec file
# without the field was written against version 1 and rebuilds version 1's meshes.
MESH_VERSION = 2
WALL_HEIGHT = 2.6
WALL_THICKNESS = 0.1
DOOR_WIDTH = 0.9
DOOR_HEIGHT = 2.1
DOOR_CLEARANCE = 1.0  # keep-out depth in front of a doorway, metres
MIN_ROOM_SIDE = 2.4
EXTERIOR_COLOUR = (150, 150, 150)
CEILING_COLOUR = (245, 245, 240)


@dataclass
class Room:
    """A room: ``polygon`` ``[n_corners, 2]`` (CCW, metres) of its floor."""

    id: int
    type: str
    polygon: list[list[float]]
    floor_colour: list[int]
    wall_colour: list[int]

    @property
    def bounds(self) -> np.ndarray:
        """``[2, 2]`` (min xy, max xy)."""
        p = np.asarray(self.polygon, float)
        return np.stack([p.min(0), p.max(0)])

    @property
    def area(self) -> float:
        p = np.asarray(self.polygon, float)
        x, y = p[:, 0], p[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


@dataclass
class Door:
    """A doorway of ``width`` metres centred at ``centre`` in a wall along ``axis`` ('x'/'y')."""

    id: int
    rooms: list[int]
    centre: list[float]
    width: float
    axis: str


@dataclass
class HouseObject:
    """A piece of furniture: footprint centre ``position`` (z = floor), ``yaw`` (radians, the
    direction it faces), ``size`` ``(depth, width, height)`` metres."""

    id: int
    category: str
    colour: str
    rgb: list[int]
    room: int
    position: list[float]
    yaw: float
    size: list[float]

    def footprint(self, pad: float = 0.0) -> np.ndarray:
        """Corners ``[4, 2]`` of the (optionally padded) footprint rectangle."""
        return _box_corners(
            self.position[:2], self.size[0] + 2 * pad, self.size[1] + 2 * pad, self.yaw
        )


@dataclass
class HouseSpec:
    """Everything needed to rebuild a house mesh; JSON-serialisable."""

    seed: int | None
    rooms: list[Room]
    doors: list[Door]
    objects: list[HouseObject]
    wall_height: float = WALL_HEIGHT
    wall_thickness: float = WALL_THICKNESS
    version: int = SPEC_VERSION
    meta: dict[str, Any] = field(default_factory=dict)
    mesh_version: int = MESH_VERSION  # furniture meshes (hnr_taichi.world.furniture)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HouseSpec:
        try:
            return cls(
                seed=data.get("seed"),
                rooms=[Room(**r) for r in data["rooms"]],
                doors=[Door(**d) for d in data["doors"]],
                objects=[HouseObject(**o) for o in data["objects"]],
                wall_height=float(data.get("wall_height", WALL_HEIGHT)),
                wall_thickness=float(data.get("wall_thickness", WALL_THICKNESS)),
                version=int(data.get("version", SPEC_VERSION)),
                meta=dict(data.get("meta", {})),
                mesh_version=int(data.get("mesh_version", 1)),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"spec: expected a house spec dictionary, got error {exc}") from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @property
    def bounds(self) -> np.ndarray:
        """``[2, 2]`` xy bounds of all rooms."""
        b = np.stack([r.bounds for r in self.rooms])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])

    def room_at(self, xy: Any) -> np.ndarray:
        """Room id ``[n]`` containing each point ``[n, 2]`` (-1 = none)."""
        p = np.atleast_2d(np.asarray(xy, float))[:, :2]
        out = np.full(len(p), -1, np.int32)
        for r in self.rooms:
            out[(out < 0) & point_in_polygon(p, np.asarray(r.polygon, float))] = r.id
        return out


# ----------------------------------------------------------------------------- small geometry


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Bool ``[n]``: are points ``[n, 2]`` inside ``polygon`` ``[m, 2]`` (even-odd rule)?"""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (cond & (x < xi)).sum(1) % 2 == 1


def _box_corners(centre: Any, depth: float, width: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, left = np.array([c, s]), np.array([-s, c])
    ctr = np.asarray(centre, float)
    hd, hw = depth / 2.0, width / 2.0
    return np.stack(
        [
            ctr + hd * fwd + hw * left,
            ctr - hd * fwd + hw * left,
            ctr - hd * fwd - hw * left,
            ctr + hd * fwd - hw * left,
        ]
    )


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _polys_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex polygons ``[n, 2]``, ``[m, 2]``."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            axis = np.array([-e[1], e[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() + 1e-9 or pb.max() <= pa.min() + 1e-9:
                return False
    return True


def _r(x: float) -> float:
    return round(float(x), 3)
