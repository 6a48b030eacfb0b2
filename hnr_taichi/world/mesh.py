"""Loading any trimesh-readable mesh into one flat, render-ready triangle soup.

A :class:`MeshData` holds every triangle of a scene in world coordinates with per-face base
colour, optional per-face texture coordinates and texture images, and per-face object ids.
Geometry named ``obj_<id>_<category>`` (as the house generator writes it) carries the object id
``<id>``; everything else has object id -1.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["MeshData", "load_mesh", "mesh_data_from_trimesh"]

logger = logging.getLogger(__name__)

_OBJECT_NAME = re.compile(r"^obj_(\d+)_")
_DEFAULT_GREY = np.array([180, 180, 180], dtype=np.uint8)


@dataclass
class MeshData:
    """A scene flattened into one triangle soup in world coordinates (z up, metres).

    Attributes:
        vertices: ``[n_vertices, 3]`` float32.
        faces: ``[n_faces, 3]`` int32 vertex indices.
        face_colors: ``[n_faces, 3]`` uint8 base colour (multiplied with the texture if any).
        face_uv: ``[n_faces, 3, 2]`` float32 texture coordinates of the corners (trimesh
            convention: origin bottom-left), or None when no face is textured.
        face_texture: ``[n_faces]`` int32 index into ``textures`` (-1 = untextured).
        textures: list of ``[h, w, 3]`` uint8 images.
        face_object: ``[n_faces]`` int32 object id (-1 = structure or unknown).
        face_geometry: ``[n_faces]`` int32 index into ``geometry_names``.
        face_room: ``[n_faces]`` int32 id of the room the face looks into (-1 = unknown).
        geometry_names: names of the source geometries.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray
    face_uv: np.ndarray | None
    face_texture: np.ndarray
    textures: list[np.ndarray] = field(default_factory=list)
    face_object: np.ndarray | None = None
    face_geometry: np.ndarray | None = None
    geometry_names: list[str] = field(default_factory=list)
    face_room: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.faces)
        if self.face_room is None:
            self.face_room = np.full(n, -1, dtype=np.int32)
        if self.face_object is None:
            self.face_object = np.full(n, -1, dtype=np.int32)
        if self.face_geometry is None:
            self.face_geometry = np.zeros(n, dtype=np.int32)
        if n == 0:
            raise ValueError("mesh: expected at least one triangle, got an empty mesh")
        for name in ("face_colors", "face_texture", "face_object", "face_geometry", "face_room"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: expected {n} rows, got {len(getattr(self, name))}")

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds ``[2, 3]`` (min, max)."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def face_normals(self) -> np.ndarray:
        """Unit face normals ``[n_faces, 3]`` (zero for degenerate faces)."""
        tri = self.vertices[self.faces].astype(np.float64)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    def face_areas(self) -> np.ndarray:
        """Face areas ``[n_faces]`` in square metres."""
        tri = self.vertices[self.faces].astype(np.float64)
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def to_trimesh(self) -> trimesh.Trimesh:
        """One trimesh with face colours (textures are dropped)."""
        m = trimesh.Trimesh(self.vertices, self.faces, process=False)
        m.visual.face_colors = np.concatenate(
            [self.face_colors, np.full((self.n_faces, 1), 255, np.uint8)], 1
        )
        return m


def _image_to_array(image: object) -> np.ndarray | None:
    if image is None:
        return None
    arr = np.asarray(image.convert("RGB") if hasattr(image, "convert") else image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    return np.ascontiguousarray(arr[..., :3]).astype(np.uint8)


def _material_colour_and_image(material: object) -> tuple[np.ndarray, np.ndarray | None]:
    """Base colour ``[3]`` uint8 and texture image of a trimesh material."""
    colour, image = None, None
    if isinstance(material, trimesh.visual.material.PBRMaterial):
        colour = material.baseColorFactor
        image = material.baseColorTexture
    elif isinstance(material, trimesh.visual.material.SimpleMaterial):
        colour = material.diffuse
        image = material.image
    if colour is None:
        colour = _DEFAULT_GREY if image is None else np.array([255, 255, 255], np.uint8)
    colour = np.asarray(colour)
    if colour.dtype.kind == "f":
        colour = np.clip(colour * 255.0 if colour.max() <= 1.0 else colour, 0, 255)
    return colour[:3].astype(np.uint8), _image_to_array(image)


def _object_id(name: str | None) -> int:
    if not name:
        return -1
    m = _OBJECT_NAME.match(name)
    return int(m.group(1)) if m else -1


def mesh_data_from_trimesh(geom: trimesh.Scene | trimesh.Trimesh) -> MeshData:
    """Flatten a trimesh scene (or mesh) into :class:`MeshData` in world coordinates."""
    if isinstance(geom, trimesh.Trimesh):
        geom = trimesh.Scene(geom)
    if not isinstance(geom, trimesh.Scene):
        raise TypeError(f"geom: expected a trimesh.Scene or Trimesh, got {type(geom).__name__}")
    meshes = [m for m in geom.dump() if isinstance(m, trimesh.Trimesh) and len(m.faces)]
    if not meshes:
        raise ValueError("geom: expected a scene with at least one triangle mesh, got none")
    verts, faces, colours, uvs, tex_ids, obj_ids, geo_ids = [], [], [], [], [], [], []
    textures: list[np.ndarray] = []
    names: list[str] = []
    offset = 0
    any_uv = False
    for gi, m in enumerate(meshes):
        name = str(m.metadata.get("name") or m.metadata.get("node") or f"geometry_{gi}")
        node = str(m.metadata.get("node") or "")
        names.append(name)
        nf = len(m.faces)
        vis = m.visual
        face_uv = np.zeros((nf, 3, 2), np.float32)
        tex = -1
        if isinstance(vis, trimesh.visual.TextureVisuals):
            colour, image = _material_colour_and_image(vis.material)
            col = np.broadcast_to(colour, (nf, 3))
            if image is not None and vis.uv is not None and len(vis.uv) == len(m.vertices):
                textures.append(image)
                tex = len(textures) - 1
                face_uv = np.asarray(vis.uv, np.float32)[m.faces]
                any_uv = True
        elif isinstance(vis, trimesh.visual.ColorVisuals) and vis.defined:
            col = np.asarray(vis.face_colors)[:, :3]
        else:
            col = np.broadcast_to(_DEFAULT_GREY, (nf, 3))
        verts.append(np.asarray(m.vertices, np.float32))
        faces.append(np.asarray(m.faces, np.int64) + offset)
        colours.append(np.asarray(col, np.uint8))
        uvs.append(face_uv)
        tex_ids.append(np.full(nf, tex, np.int32))
        oid = _object_id(name)
        if oid < 0:
            oid = _object_id(node)
        obj_ids.append(np.full(nf, oid, np.int32))
        geo_ids.append(np.full(nf, gi, np.int32))
        offset += len(m.vertices)
    data = MeshData(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.int32),
        face_colors=np.concatenate(colours),
        face_uv=np.concatenate(uvs) if any_uv else None,
        face_texture=np.concatenate(tex_ids),
        textures=textures,
        face_object=np.concatenate(obj_ids),
        face_geometry=np.concatenate(geo_ids),
        geometry_names=names,
    )
    if not np.isfinite(data.vertices).all():
        raise ValueError("geom: expected finite vertex coordinates, got NaN or inf")
    logger.debug(
        "mesh: %d faces, %d geometries, %d textures", data.n_faces, len(names), len(textures)
    )
    return data


def load_mesh(path: str | Path) -> MeshData:
    """Load any trimesh-readable mesh file (.glb, .gltf, .obj, .ply, ...) as :class:`MeshData`.

    The file's coordinates are taken as the world frame (z up, metres).

    Raises:
        ValueError: the file does not exist, cannot be parsed, or holds no triangles.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: expected an existing mesh file, got {str(p)!r} (not found)")
    try:
        geom = trimesh.load(str(p), force="scene")
    except Exception as exc:  # trimesh raises many different types on bad files
        raise ValueError(
            f"path: expected a mesh file trimesh can read, got {str(p)!r}: {exc}"
        ) from exc
    try:
        return mesh_data_from_trimesh(geom)
    except ValueError as exc:
        raise ValueError(f"path: {str(p)!r}: {exc}") from exc
