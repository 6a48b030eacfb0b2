"""Pictures of worlds and clouds: headless open3d renderings and panorama strips.

- :func:`render_scene_png`: open3d ``OffscreenRenderer`` (headless; EGL / Vulkan software
  rendering) of point clouds, meshes, a path and candidate points to a PNG, from a given or an
  automatic viewpoint. :func:`show` opens the interactive open3d window instead.
- top-down maps are matplotlib figures: :func:`hnr_taichi.plots.world_map_figure`.
- :func:`panorama_strip`: the 12 views of a panorama side by side.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from PIL import Image

from hnr_taichi import checks
from hnr_taichi.files import atomic_open
from hnr_taichi.world.mesh import MeshData

__all__ = [
    "OffscreenUnavailableError",
    "mesh_to_open3d",
    "panorama_strip",
    "path_to_open3d",
    "points_to_spheres",
    "render_scene_png",
    "show",
]

logger = logging.getLogger(__name__)

_HINTS = (
    ("vulkan", "libvulkan1 and mesa-vulkan-drivers (Vulkan loader + lavapipe software driver)"),
    ("egl", "libegl1 (and libgl1-mesa-dri for the software EGL driver)"),
    ("libgl", "libgl1"),
    ("libgomp", "libgomp1"),
    ("libusb", "libusb-1.0-0"),
)


class OffscreenUnavailableError(RuntimeError):
    """open3d's offscreen renderer could not start; the message names the missing library."""


def _explain(exc: BaseException) -> str:
    text = str(exc)
    low = text.lower()
    for key, lib in _HINTS:
        if key in low:
            return (
                f"open3d offscreen rendering is unavailable: {text}. Missing system library: "
                f"{lib}. On Debian/Ubuntu: apt-get install -y libegl1 libgl1 libgomp1 "
                "libusb-1.0-0 libvulkan1 mesa-vulkan-drivers"
            )
    return (
        f"open3d offscreen rendering is unavailable: {text}. It needs EGL or Vulkan "
        "(apt-get install -y libegl1 libgl1 libvulkan1 mesa-vulkan-drivers)"
    )


def mesh_to_open3d(mesh: MeshData, drop_ceilings: bool = True) -> o3d.geometry.TriangleMesh:
    """An open3d triangle mesh with per-vertex colours from the shaded face colours (unshared
    vertices). ``drop_ceilings`` removes downward-facing faces high above the floor, so the
    inside of a house shows from above."""
    faces = mesh.faces
    keep = np.ones(len(faces), bool)
    if drop_ceilings:
        n = mesh.face_normals()
        zc = mesh.vertices[faces].mean(1)[:, 2]
        lo = mesh.bounds[0, 2]
        keep = ~((n[:, 2] < -0.5) & (zc > lo + 1.8))
    f = faces[keep]
    verts = mesh.vertices[f].reshape(-1, 3).astype(np.float64)
    # baked headlight-free shading (the renderer draws unlit: fast and deterministic)
    light = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    shade = 0.45 + 0.55 * np.abs(mesh.face_normals()[keep] @ light)
    cols = mesh.face_colors[keep].astype(np.float64) / 255.0 * shade[:, None]
    cols = np.repeat(cols, 3, axis=0)
    tm = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts),
        o3d.utility.Vector3iVector(np.arange(len(verts)).reshape(-1, 3).astype(np.int32)),
    )
    tm.vertex_colors = o3d.utility.Vector3dVector(cols)
    tm.compute_vertex_normals()
    return tm


def path_to_open3d(path: Any, colour: Any = (0.9, 0.1, 0.1)) -> o3d.geometry.LineSet:
    """A polyline ``[n_points, 3]`` as an open3d LineSet.

    Repeated consecutive points (zero-length segments, e.g. a turn in place) are dropped:
    open3d's offscreen line shader crashes the process on them. Fewer than two distinct
    points give an empty LineSet, which `render_offscreen` skips.
    """
    p = np.asarray(path, np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise ValueError("path: expected finite points, got NaN or inf")
    if len(p) > 1:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
        p = p[keep]
    if len(p) < 2:
        return o3d.geometry.LineSet()
    ls = o3d.geometry.LineSet(
        o3d.utility.Vector3dVector(p),
        o3d.utility.Vector2iVector(np.stack([np.arange(len(p) - 1), np.arange(1, len(p))], 1)),
    )
    ls.colors = o3d.utility.Vector3dVector(
        np.tile(np.asarray(colour, float), (max(len(p) - 1, 0), 1))
    )
    return ls


def points_to_spheres(
    points: Any, radius: float = 0.12, colour: Any = (0.1, 0.8, 0.2)
) -> o3d.geometry.TriangleMesh:
    """Small spheres at points ``[n, 3]`` (e.g. candidate waypoints), merged into one mesh."""
    out = o3d.geometry.TriangleMesh()
    for p in np.asarray(points, np.float64).reshape(-1, 3):
        s = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=8)
        s.translate(p)
        out += s
    out.paint_uniform_color(np.asarray(colour, float))
    out.compute_vertex_normals()
    return out


def _auto_camera(geoms: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Eye and centre looking down at the scene from the south, 55 deg elevation."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for g in geoms:
        b = g.get_axis_aligned_bounding_box()
        lo = np.minimum(lo, b.get_min_bound())
        hi = np.maximum(hi, b.get_max_bound())
    centre = 0.5 * (lo + hi)
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    elev = np.radians(55.0)
    direction = np.array([0.0, -np.cos(elev), np.sin(elev)])
    return centre + direction * radius * 2.0, centre


def render_scene_png(
    geometries: list[Any],
    path: str | Path,
    width: int = 800,
    height: int = 600,
    eye: Any = None,
    centre: Any = None,
    up: Any = (0.0, 0.0, 1.0),
    fov_deg: float = 60.0,
    point_size: float = 4.0,
    background: Any = (1.0, 1.0, 1.0),
) -> Path:
    """Render open3d geometries headless to a PNG (unlit colours; points as squares).

    Raises:
        OffscreenUnavailableError: the renderer cannot start (message names the missing library).
    """
    if not geometries:
        raise ValueError("geometries: expected at least one geometry, got none")
    geometries = [g for g in geometries if not _is_empty(g)]
    if not geometries:
        raise ValueError("geometries: expected at least one non-empty geometry, all are empty")
    pixels = "a positive int of pixels"
    width = checks.integer("width", width, minimum=1, what=pixels, wrong_type=ValueError)
    height = checks.integer("height", height, minimum=1, what=pixels, wrong_type=ValueError)
    rendering = o3d.visualization.rendering
    try:
        r = rendering.OffscreenRenderer(width, height)
    except Exception as exc:  # open3d raises RuntimeError with the loader's message
        raise OffscreenUnavailableError(_explain(exc)) from exc
    try:
        r.scene.set_background(list(background) + [1.0])
        r.scene.view.set_post_processing(False)
        for i, g in enumerate(geometries):
            mat = rendering.MaterialRecord()
            if isinstance(g, o3d.geometry.LineSet):
                mat.shader = "unlitLine"
                mat.line_width = 3.0
            elif isinstance(g, o3d.geometry.TriangleMesh):
                mat.shader = "defaultUnlit"  # colours carry baked shading
            else:
                mat.shader = "defaultUnlit"
                mat.point_size = float(point_size)
            r.scene.add_geometry(f"g{i}", g, mat)
        if eye is None or centre is None:
            auto_eye, auto_centre = _auto_camera(geometries)
            eye = auto_eye if eye is None else eye
            centre = auto_centre if centre is None else centre
        r.setup_camera(
            float(fov_deg),
            np.asarray(centre, np.float32),
            np.asarray(eye, np.float32),
            np.asarray(up, np.float32),
        )
        img = np.asarray(r.render_to_image())
    finally:
        del r
    out = Path(path)
    with atomic_open(out, "wb") as f:
        Image.fromarray(img).save(f, format=Image.registered_extensions().get(out.suffix, "PNG"))
    logger.debug("wrote %s (%dx%d)", out, width, height)
    return out


def _is_empty(g: Any) -> bool:
    """An open3d geometry with nothing to draw."""
    if isinstance(g, o3d.geometry.LineSet):
        return len(g.lines) == 0
    if isinstance(g, o3d.geometry.TriangleMesh):
        return len(g.triangles) == 0
    if isinstance(g, o3d.geometry.PointCloud):
        return len(g.points) == 0
    return False


def show(geometries: list[Any], title: str = "hnr-viz") -> None:
    """Open the interactive open3d window (needs a display)."""
    o3d.visualization.draw_geometries(geometries, window_name=title)


def panorama_strip(rgb: np.ndarray, depth: np.ndarray | None = None) -> Image.Image:
    """The views ``[n_views, H, W, 3]`` side by side; with ``depth``, a depth row below
    (near = bright, far = dark grey scaled to the 99th percentile, no return = black)."""
    rows = [np.concatenate(list(rgb), axis=1)]
    if depth is not None:
        d = np.asarray(depth, np.float32)
        valid = d > 0
        far = max(1.0, float(np.percentile(d[valid], 99))) if valid.any() else 1.0
        g = np.where(valid, 215.0 * (1.0 - np.clip(d / far, 0, 1)) + 40, 0).astype(np.uint8)
        rows.append(np.repeat(np.concatenate(list(g), axis=1)[..., None], 3, axis=2))
    return Image.fromarray(np.concatenate(rows, axis=0))
