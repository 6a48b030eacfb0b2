"""The up axis of a mesh file: which of its axes is the world's +z.

The world frame is z up (DESIGN.md). Mesh files disagree: glTF (.glb / .gltf) is +Y up by its
specification, Habitat and most scans are stored that way, while the project's own houses and
some third-party files (habitat-sim's ``simple_room.glb``) are z up. An ``up`` value says how
to turn a file's coordinates into the world frame, ``world = R @ file``:

- ``"auto"``: decided by the file's geometry (:func:`detect_up_axis`): the candidate axis, +z or
  +y, under which the upward-facing surfaces cover the larger horizontal footprint (the area an
  agent could stand on, seen from above). Ties go to glTF's +Y for .glb / .gltf files and to +z
  for other formats (.obj, .ply, ...).
- a signed axis name: ``"z"`` / ``"+z"`` (no change), ``"y"`` / ``"+y"`` (glTF, Habitat:
  ``(x, y, z) -> (x, -z, y)``, the same map as Habitat episode positions), ``"-y"``, ``"-z"``,
  ``"x"`` / ``"+x"``, ``"-x"``: that axis of the file becomes world +z.
- a rotation matrix ``[3, 3]`` (array-like, or nine comma-separated numbers row by row on the
  command line): ``world = R @ file``; it must be orthonormal with determinant +1.

Why footprints rather than total upward area: in a z-up house, the walls facing +y add up to as
much area as the floor, but seen along y they all cover the same strip (house length x storey
height), while the floor's footprint is the whole house.

Example::

    R = up_rotation("y")                      # [3, 3]
    choice = detect_up_axis(mesh, "scene.glb")
    choice.up, choice.footprints              # '+y', {'+z': 48.2, '+y': 391.0}
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hnr_taichi.world.mesh import MeshData

__all__ = [
    "GLTF_SUFFIXES",
    "MIN_FLOOR_AREA",
    "UP_AXES",
    "UP_HELP",
    "UpAxisChoice",
    "detect_up_axis",
    "floor_footprints",
    "no_floor_message",
    "parse_up",
    "rotate_mesh",
    "up_label",
    "up_rotation",
]

logger = logging.getLogger(__name__)

GLTF_SUFFIXES = (".glb", ".gltf")
"""File suffixes whose format fixes +Y up (glTF 2.0 specification, section 3.4)."""

MIN_FLOOR_AREA = 1.0
"""Square metres of upward-facing footprint below which an orientation has no floor."""

FOOTPRINT_CELL = 0.2
"""Metres: the footprint is counted in cells of this size (seen along the candidate axis)."""

UP_COS = 0.9
"""A face faces up when its unit normal's component along the up axis exceeds this (the
threshold of :func:`hnr_taichi.world.navigation.estimate_floor_height`)."""

_ROTATIONS = {
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "+y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),  # (x, y, z) -> (x, -z, y)
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),  # (x, y, z) -> (x, z, -y)
    "+x": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),  # (x, y, z) -> (-z, y, x)
    "-x": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),  # (x, y, z) -> (z, y, -x)
}
_ALIASES = {"z": "+z", "y": "+y", "x": "+x"}
_DIRECTIONS = {
    "+x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
}

UP_AXES: tuple[str, ...] = ("auto", "z", "y", "x", "+z", "-z", "+y", "-y", "+x", "-x")
"""The names an ``up`` value may take (besides a rotation matrix)."""

UP_HELP = (
    "which axis of the mesh file is up: auto (glTF's +Y unless the geometry says z; other "
    "formats by geometry), z, y, x, -z, -y, -x, or a rotation world = R @ file as nine "
    "comma-separated numbers, row by row"
)
"""Help text of the ``--up`` command-line option."""


class UpAxisChoice(NamedTuple):
    """What :func:`detect_up_axis` decided.

    Attributes:
        up: the file's axis that becomes world +z (``"+z"``, ``"+y"``, ...).
        rotation: ``[3, 3]`` float64, ``world = rotation @ file``.
        footprints: square metres of upward-facing footprint per candidate axis (file frame).
        reason: one sentence saying why.
    """

    up: str
    rotation: np.ndarray
    footprints: dict[str, float]
    reason: str


def up_rotation(up: Any) -> np.ndarray:
    """The rotation ``[3, 3]`` (float64, ``world = R @ file``) of an explicit ``up`` value.

    Args:
        up: a signed axis name (``"z"``, ``"+y"``, ``"-x"``, ...) or a rotation matrix
            ``[3, 3]`` (array-like; orthonormal within 1e-4, determinant +1).

    Raises:
        ValueError: ``"auto"`` (decided per mesh by :func:`detect_up_axis`), an unknown name,
            or a matrix that is not a proper rotation.
    """
    if isinstance(up, str):
        key = _ALIASES.get(up.strip().lower(), up.strip().lower())
        if key in _ROTATIONS:
            return np.array(_ROTATIONS[key], np.float64)
        if key == "auto":
            raise ValueError("up: 'auto' has no fixed rotation; detect_up_axis decides per mesh")
        raise ValueError(f"up: expected one of {UP_AXES} or a 3 x 3 rotation matrix, got {up!r}")
    try:
        r = np.asarray(up, np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"up: expected an axis name or a 3 x 3 rotation, got {up!r}") from exc
    if r.shape != (3, 3):
        raise ValueError(f"up: expected a rotation matrix of shape [3, 3], got {list(r.shape)}")
    if not np.isfinite(r).all():
        raise ValueError(f"up: expected a finite rotation matrix, got {r.tolist()}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4):
        raise ValueError(
            f"up: expected an orthonormal rotation matrix (R R^T = I), got {r.tolist()}"
        )
    det = float(np.linalg.det(r))
    if det < 0:
        raise ValueError(
            f"up: expected a rotation (determinant +1), got determinant {det:.3f}: a reflection "
            "would turn every face inside out"
        )
    return r


def up_label(up: Any) -> str:
    """A short name of an ``up`` value for logs and provenance (``"+y"``, ``"matrix"``)."""
    if isinstance(up, str):
        key = up.strip().lower()
        return _ALIASES.get(key, key)
    r = up_rotation(up)
    for name, rot in _ROTATIONS.items():
        if np.allclose(r, rot, atol=1e-9):
            return name
    return "matrix " + ",".join(f"{v:g}" for v in r.reshape(-1))


def parse_up(text: str) -> str | np.ndarray:
    """An ``up`` value from command-line text: a name of :data:`UP_AXES` or nine numbers.

    Raises:
        ValueError: neither, or a matrix that is not a rotation (see :func:`up_rotation`).
    """
    s = str(text).strip()
    if s.lower() in UP_AXES:
        return _ALIASES.get(s.lower(), s.lower())
    parts = [p for p in s.replace(";", ",").replace(" ", ",").split(",") if p]
    if len(parts) == 9:
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = None
        if values is not None:
            return up_rotation(np.array(values).reshape(3, 3))
    raise ValueError(
        f"--up: expected one of {', '.join(UP_AXES)} or nine comma-separated numbers (a "
        f"rotation, row by row), got {text!r}"
    )


def rotate_mesh(mesh: MeshData, rotation: Any) -> MeshData:
    """``mesh`` with its vertices turned by ``rotation`` ``[3, 3]`` (``world = R @ file``).

    The identity returns ``mesh`` itself; otherwise a new :class:`MeshData` shares every other
    array. Signed-axis rotations only permute and negate coordinates, so they are exact.
    """
    r = up_rotation(rotation)
    if np.array_equal(r, np.eye(3)):
        return mesh
    v = (mesh.vertices.astype(np.float64) @ r.T).astype(np.float32)
    return MeshData(
        vertices=np.ascontiguousarray(v),
        faces=mesh.faces,
        face_colors=mesh.face_colors,
        face_uv=mesh.face_uv,
        face_texture=mesh.face_texture,
        textures=mesh.textures,
        face_object=mesh.face_object,
        face_geometry=mesh.face_geometry,
        geometry_names=mesh.geometry_names,
        face_room=mesh.face_room,
    )


def floor_footprints(
    mesh: MeshData,
    axes: tuple[str, ...] = ("+z", "+y"),
    cell: float = FOOTPRINT_CELL,
    max_samples: int = 200_000,
) -> dict[str, float]:
    """Upward-facing footprint in square metres of each candidate up axis (file frame).

    For axis ``a``: the faces whose normal has a component above :data:`UP_COS` along ``a``,
    projected along ``a`` onto the plane across it, and the area of the cells of ``cell``
    metres they cover (area-weighted samples, seeded, so the result is deterministic). The
    floor's footprint is the whole walkable area; walls facing ``a`` overlap in projection.

    Args:
        mesh: the triangles in the file's frame.
        axes: signed axis names (``"+z"``, ``"-y"``, ...).
        cell: footprint cell size in metres (grows when ``max_samples`` would not cover it).
        max_samples: points sampled per axis at most.
    """
    normals = mesh.face_normals()
    areas = mesh.face_areas()
    tri_all = mesh.vertices[mesh.faces].astype(np.float64)
    out: dict[str, float] = {}
    for name in axes:
        key = _ALIASES.get(name, name)
        if key not in _DIRECTIONS:
            raise ValueError(f"axes: expected signed axis names like '+z', got {name!r}")
        d = np.array(_DIRECTIONS[key])
        sel = (normals @ d > UP_COS) & (areas > 0)
        total = float(areas[sel].sum())
        if total <= 0.0:
            out[key] = 0.0
            continue
        size = max(float(cell), float(np.sqrt(4.0 * total / max_samples)))
        n = int(min(max_samples, np.ceil(4.0 * total / size**2)))
        rng = np.random.default_rng(0)
        tri = tri_all[sel]
        pick = rng.choice(len(tri), size=n, p=areas[sel] / total)
        r1 = np.sqrt(rng.random(n))[:, None]
        r2 = rng.random(n)[:, None]
        t = tri[pick]
        pts = (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]
        pts = np.concatenate([pts, tri.mean(1)])  # every face counts, however small
        plane = [k for k in range(3) if d[k] == 0]
        cells = np.floor(pts[:, plane] / size).astype(np.int64)
        out[key] = float(len(np.unique(cells, axis=0))) * size**2
    return out


def _where(path: str | Path | None) -> str:
    return f"{str(path)!r}" if path is not None else "mesh"


def no_floor_message(mesh: MeshData, path: str | Path | None, tried: str) -> str:
    """Why no floor was found under ``tried``, naming the file and suggesting ``--up``."""
    all_fp = floor_footprints(mesh, tuple(_DIRECTIONS))
    best = max(all_fp, key=all_fp.get)
    listed = ", ".join(f"{k} {v:.1f}" for k, v in all_fp.items())
    head = (
        f"{_where(path)}: expected upward-facing floor triangles with up {tried}, found "
        f"{all_fp.get(tried, 0.0):.1f} m^2 of footprint (upward-facing footprint per file axis, "
        f"m^2: {listed})"
    )
    if all_fp[best] >= MIN_FLOOR_AREA:
        return f"{head}; if its floor faces {best}, pass --up {best} (up={best!r})"
    return (
        f"{head}; no axis has a floor: expected a mesh with horizontal, upward-facing floor "
        "triangles (check the file's scale and face winding, or pass --up with a rotation)"
    )


def detect_up_axis(mesh: MeshData, path: str | Path | None = None) -> UpAxisChoice:
    """Decide the up axis of a mesh read from ``path`` (its suffix picks the tie-break).

    +z or +y, whichever has the larger upward-facing footprint (:func:`floor_footprints`);
    ties go to +y for glTF files (.glb, .gltf: +Y up by specification) and to +z otherwise.

    Raises:
        ValueError: neither candidate has a floor (footprint under :data:`MIN_FLOOR_AREA`);
            the message names the file, lists every axis's footprint and suggests ``--up``.
    """
    gltf = path is not None and Path(path).suffix.lower() in GLTF_SUFFIXES
    fp = floor_footprints(mesh, ("+z", "+y"))
    if gltf:
        up = "+z" if fp["+z"] > fp["+y"] else "+y"
        why = "glTF is +Y up" + (", but the geometry's floor faces +z" if up == "+z" else "")
    else:
        up = "+y" if fp["+y"] > fp["+z"] else "+z"
        why = f"the geometry's floor faces {up}"
    if fp[up] < MIN_FLOOR_AREA:
        raise ValueError(no_floor_message(mesh, path, up))
    reason = f"{why} (upward-facing footprint +z {fp['+z']:.1f} m^2, +y {fp['+y']:.1f} m^2)"
    logger.info("%s: up %s: %s", _where(path), up, reason)
    return UpAxisChoice(up, np.array(_ROTATIONS[up], np.float64), fp, reason)
