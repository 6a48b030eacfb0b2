"""The mesh of a procedural house: walls, floors, ceilings and furniture as a trimesh scene.

Holds :func:`build_house_mesh` (a spec -> a ``trimesh.Scene`` with per-room floor, wall and
ceiling colours, the doorways cut out of the walls and every furniture part of
:mod:`hnr_taichi.world.furniture`) and :func:`face_rooms` (the room of every floor face).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from hnr_taichi.world.catalog import Catalog, load_catalog
from hnr_taichi.world.furniture import furniture_parts
from hnr_taichi.world.house_layout import _wall_pieces, validate_spec
from hnr_taichi.world.house_spec import (
    CEILING_COLOUR,
    DOOR_HEIGHT,
    EXTERIOR_COLOUR,
    HouseSpec,
    _rect,
)
from hnr_taichi.world.mesh import MeshData

__all__ = [
    "build_house_mesh",
    "face_rooms",
]

# ----------------------------------------------------------------------------- walls


def _wall_mesh(
    axis: str,
    line: float,
    lo: float,
    hi: float,
    t: float,
    h: float,
    extend_lo: bool,
    extend_hi: bool,
) -> trimesh.Trimesh:
    a = lo - (t / 2 if extend_lo else 0.0)
    b = hi + (t / 2 if extend_hi else 0.0)
    if axis == "x":
        ext, ctr = (b - a, t, h), ((a + b) / 2, line, h / 2)
    else:
        ext, ctr = (t, b - a, h), (line, (a + b) / 2, h / 2)
    return trimesh.creation.box(
        extents=ext, transform=trimesh.transformations.translation_matrix(ctr)
    )


# ----------------------------------------------------------------------------- furniture meshes


def _box(ext: Any, ctr: Any) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=ext, transform=trimesh.transformations.translation_matrix(ctr)
    )


def _coloured(parts: list[tuple[trimesh.Trimesh, np.ndarray]]) -> trimesh.Trimesh:
    meshes = []
    for m, c in parts:
        m = m.copy()
        m.unmerge_vertices()
        m.visual = trimesh.visual.ColorVisuals(
            m, face_colors=np.append(np.asarray(c, np.uint8)[:3], 255)
        )
        meshes.append(m)
    return trimesh.util.concatenate(meshes)


def _slug(name: str) -> str:
    return name.replace(" ", "-")


def build_house_mesh(spec: HouseSpec, catalog: Catalog | None = None) -> trimesh.Scene:
    """The house as a trimesh scene: one geometry per floor, ceiling, wall piece, doorway sill
    and lintel, and object.

    Geometries are named ``room_<id>_floor``, ``room_<id>_ceiling``, ``door_<id>_floor``,
    ``wall_<k>``, ``lintel_<door id>`` and ``obj_<id>_<category>``; all carry per-face
    colours (vertex colours with unshared vertices in .glb), so a round trip through .glb
    keeps them.
    """
    catalog = catalog or load_catalog()
    validate_spec(spec, catalog)
    scene = trimesh.Scene()
    h, t = spec.wall_height, spec.wall_thickness
    for room in spec.rooms:
        poly = np.asarray(room.polygon, float)
        (x0, y0), (x1, y1) = room.bounds
        if (
            len(poly) == 4
            and np.isin(poly[:, 0], (x0, x1)).all()
            and np.isin(poly[:, 1], (y0, y1)).all()
        ):
            # floors and ceilings stop at the wall faces so no face coincides with a wall's
            poly = _rect(x0 + t / 2, y0 + t / 2, x1 - t / 2, y1 - t / 2)
        verts2, faces = _fan(poly)
        floor = trimesh.Trimesh(np.c_[verts2, np.zeros(len(verts2))], faces, process=False)
        ceil = trimesh.Trimesh(
            np.c_[verts2, np.full(len(verts2), h)], faces[:, ::-1], process=False
        )
        scene.add_geometry(
            _coloured([(floor, room.floor_colour)]),
            node_name=f"room_{room.id}_floor",
            geom_name=f"room_{room.id}_floor",
        )
        scene.add_geometry(
            _coloured([(ceil, CEILING_COLOUR)]),
            node_name=f"room_{room.id}_ceiling",
            geom_name=f"room_{room.id}_ceiling",
        )
    floor_of = {r.id: r.floor_colour for r in spec.rooms}
    for d in spec.doors:
        cx, cy = d.centre
        hw = d.width / 2
        poly = (
            _rect(cx - t / 2, cy - hw, cx + t / 2, cy + hw)
            if d.axis == "y"
            else _rect(cx - hw, cy - t / 2, cx + hw, cy + t / 2)
        )
        verts2, faces = _fan(poly)
        sill = trimesh.Trimesh(np.c_[verts2, np.zeros(len(verts2))], faces, process=False)
        name = f"door_{d.id}_floor"
        scene.add_geometry(
            _coloured([(sill, floor_of[d.rooms[0]])]), node_name=name, geom_name=name
        )
    pieces = _wall_pieces(spec)
    door_edges = set()
    for d in spec.doors:
        c = d.centre[1] if d.axis == "y" else d.centre[0]
        line = d.centre[0] if d.axis == "y" else d.centre[1]
        door_edges.update(
            {
                (d.axis, round(line, 6), round(c - d.width / 2, 6)),
                (d.axis, round(line, 6), round(c + d.width / 2, 6)),
            }
        )
    colour_of = {r.id: r.wall_colour for r in spec.rooms}
    for k, (axis, line, lo, hi) in enumerate(pieces):
        m = _wall_mesh(
            axis,
            line,
            lo,
            hi,
            t,
            h,
            extend_lo=(axis, round(line, 6), round(lo, 6)) not in door_edges,
            extend_hi=(axis, round(line, 6), round(hi, 6)) not in door_edges,
        )
        m.unmerge_vertices()
        centroids = m.triangles_center + m.face_normals * (t / 2 + 0.05)
        rid = spec.room_at(centroids[:, :2])
        cols = np.array([colour_of.get(int(r), EXTERIOR_COLOUR) for r in rid], np.uint8)
        cols[np.abs(m.face_normals[:, 2]) > 0.5] = EXTERIOR_COLOUR
        m.visual = trimesh.visual.ColorVisuals(
            m, face_colors=np.c_[cols, np.full(len(cols), 255, np.uint8)]
        )
        scene.add_geometry(m, node_name=f"wall_{k}", geom_name=f"wall_{k}")
    for d in spec.doors:  # lintels close the wall above each doorway
        cx, cy = d.centre
        ext = (t, d.width, h - DOOR_HEIGHT) if d.axis == "y" else (d.width, t, h - DOOR_HEIGHT)
        m = _box(ext, (cx, cy, (DOOR_HEIGHT + h) / 2))
        m.unmerge_vertices()
        rid = spec.room_at((m.triangles_center + m.face_normals * (t / 2 + 0.05))[:, :2])
        cols = np.array([colour_of.get(int(r), EXTERIOR_COLOUR) for r in rid], np.uint8)
        cols[np.abs(m.face_normals[:, 2]) > 0.5] = colour_of[d.rooms[0]]
        m.visual = trimesh.visual.ColorVisuals(
            m, face_colors=np.c_[cols, np.full(len(cols), 255, np.uint8)]
        )
        scene.add_geometry(m, node_name=f"lintel_{d.id}", geom_name=f"lintel_{d.id}")
    for obj in spec.objects:
        cat = catalog.categories[obj.category]
        d, w, hh = obj.size
        parts = furniture_parts(cat.shape, d, w, hh, obj.rgb, version=spec.mesh_version)
        m = _coloured(parts)
        tf = trimesh.transformations.rotation_matrix(obj.yaw, (0, 0, 1))
        tf[:3, 3] = [obj.position[0], obj.position[1], obj.position[2]]
        m.apply_transform(tf)
        name = f"obj_{obj.id:03d}_{_slug(obj.category)}"
        scene.add_geometry(m, node_name=name, geom_name=name)
    return scene


def _fan(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a convex CCW polygon ``[n, 2]`` as a fan; faces wind CCW seen from +z."""
    n = len(poly)
    faces = np.array([[0, i, i + 1] for i in range(1, n - 1)], np.int64)
    x, y = poly[:, 0], poly[:, 1]
    signed = 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if signed < 0:
        faces = faces[:, ::-1]
    return poly, faces


def face_rooms(mesh: MeshData, spec: HouseSpec) -> np.ndarray:
    """Room id ``[n_faces]`` each face looks into (centroid pushed 5 cm along its normal)."""
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    centroid = tri.mean(1)
    n = mesh.face_normals()
    probe = centroid + n * (spec.wall_thickness / 2 + 0.05)
    rid = spec.room_at(probe[:, :2])
    # objects belong to their room
    by_id = {o.id: o.room for o in spec.objects}
    obj = mesh.face_object
    for oid, room in by_id.items():
        rid[obj == oid] = room
    return rid.astype(np.int32)
