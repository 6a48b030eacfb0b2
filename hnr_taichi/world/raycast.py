"""RGB-D rendering of a :class:`~hnr_taichi.world.mesh.MeshData` with open3d's RaycastingScene.

All poses of a call are cast in one batched ``cast_rays`` call. Outputs follow DESIGN.md:
RGB uint8, z-depth float32 in metres (0 = no return, clipped at 10 m), per-pixel object ids
(-1 = structure / none) and room ids (-1 = outside every room / unknown).
"""

from __future__ import annotations

import logging
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
import open3d as o3d
import torch

from hnr_taichi import checks, geometry
from hnr_taichi.world.mesh import MeshData

__all__ = ["RenderResult", "Renderer"]

logger = logging.getLogger(__name__)

_LIGHT = np.array([0.35, 0.55, 0.76], dtype=np.float32)
_LIGHT /= np.linalg.norm(_LIGHT)
_AMBIENT = 0.45


class RenderResult(NamedTuple):
    """Rendered views.

    Attributes:
        rgb: ``[n_views, H, W, 3]`` uint8.
        depth: ``[n_views, H, W]`` float32 z-depth in metres, 0 = no return, at most 10.
        object_id: ``[n_views, H, W]`` int32, -1 where no object.
        room_id: ``[n_views, H, W]`` int32 (the room each visible surface faces), -1 where no
            room is known.
    """

    rgb: np.ndarray
    depth: np.ndarray
    object_id: np.ndarray
    room_id: np.ndarray


@lru_cache(maxsize=16)
def _camera_dirs(height: int, width: int, hfov_deg: float) -> np.ndarray:
    """Cached camera-frame ray directions ``[H*W, 3]`` float32 (unit z component)."""
    d = geometry.ray_directions_camera(height, width, hfov_deg, torch.float32).numpy()
    return np.ascontiguousarray(d.reshape(-1, 3))


class Renderer:
    """Batched RGB-D raycaster for one static mesh.

    Args:
        mesh: the scene's triangles, colours and textures.
        n_threads: threads for open3d (0 = all cores).
    """

    def __init__(self, mesh: MeshData, n_threads: int = 0):
        if not isinstance(mesh, MeshData):
            raise TypeError(f"mesh: expected a MeshData, got {type(mesh).__name__}")
        self.mesh = mesh
        self.n_threads = int(n_threads)
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.n_threads)
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)),
        )
        normals = mesh.face_normals().astype(np.float32)
        shade = _AMBIENT + (1.0 - _AMBIENT) * np.abs(normals @ _LIGHT)
        # pre-shaded face colours, [n_faces + 1, 3] float32; last row = background (black)
        self._shaded = np.concatenate(
            [mesh.face_colors.astype(np.float32) * shade[:, None], np.zeros((1, 3), np.float32)]
        )
        self._shaded_u8 = np.clip(self._shaded + 0.5, 0, 255).astype(np.uint8)
        self._face_object = np.concatenate([mesh.face_object, [-1]]).astype(np.int32)
        self._face_room = np.concatenate([mesh.face_room, [-1]]).astype(np.int32)
        self._textured = mesh.face_uv is not None and bool((mesh.face_texture >= 0).any())
        self._face_texture = np.concatenate([mesh.face_texture, [-1]]).astype(np.int32)
        self._rays: np.ndarray | None = None

    # ------------------------------------------------------------------ rays
    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays ``[n_rays, 3]`` + ``[n_rays, 3]``; returns open3d's hit arrays as numpy."""
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        return self._cast(rays)

    def _cast(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        """Cast contiguous float32 rays ``[n_rays, 6]`` (shared with open3d, not copied)."""
        rays = np.ascontiguousarray(rays, np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.n_threads)
        return {k: v.numpy() for k, v in out.items()}

    def _ray_buffer(self, n_rays: int) -> np.ndarray:
        """A reused ``[n_rays, 6]`` float32 buffer (saves page faults on every call; the
        renderer is therefore not meant to be shared between threads)."""
        if self._rays is None or len(self._rays) != n_rays:
            self._rays = np.empty((n_rays, 6), np.float32)
        return self._rays

    def render(
        self,
        poses: Any,
        height: int = 224,
        width: int | None = None,
        hfov_deg: float = geometry.HFOV_DEG,
        ids: bool = True,
        max_depth: float = geometry.DEPTH_MAX,
    ) -> RenderResult:
        """Render views at camera-to-world ``poses`` ``[n_views, 4, 4]`` (or ``[4, 4]``).

        All views go through one raycast call. ``ids=False`` skips the object / room id
        lookups (their arrays are then filled with -1).
        """
        height = checks.integer("height", height, minimum=1)
        width = height if width is None else checks.integer("width", width, minimum=1)
        m = poses.detach().cpu().numpy() if isinstance(poses, torch.Tensor) else np.asarray(poses)
        if m.dtype == object or not np.issubdtype(m.dtype, np.number):
            raise TypeError(f"poses: expected a numeric array, got dtype {m.dtype}")
        single = m.ndim == 2
        if single:
            m = m[None]
        if m.ndim != 3 or m.shape[1:] != (4, 4):
            raise ValueError(f"poses: expected shape [n_views, 4, 4], got {list(m.shape)}")
        if not np.isfinite(m).all():
            raise ValueError("poses: expected finite camera-to-world matrices, got NaN or inf")
        n = m.shape[0]
        dirs_cam = _camera_dirs(height, width, float(hfov_deg))  # [HW, 3]
        hw = height * width
        rays = self._ray_buffer(n * hw).reshape(n, hw, 6)
        np.matmul(
            dirs_cam[None], m[:, :3, :3].astype(np.float32).transpose(0, 2, 1), out=rays[..., 3:]
        )
        rays[..., :3] = m[:, None, :3, 3].astype(np.float32)
        hit = self._cast(rays.reshape(-1, 6))
        nf = self.mesh.n_faces
        # misses have primitive id 0xFFFFFFFF: clamp them onto the background row
        prim = np.minimum(hit["primitive_ids"], nf).astype(np.intp)
        miss = prim == nf
        depth = np.minimum(hit["t_hit"], np.float32(max_depth))
        depth[miss] = 0.0
        if self._textured:
            rgb = self._texture_colours(prim, hit["primitive_uvs"])
            rgb = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        else:
            rgb = np.take(self._shaded_u8, prim, axis=0)
        if ids:
            object_id = np.take(self._face_object, prim)
            room_id = np.take(self._face_room, prim)
        else:
            object_id = np.full(len(prim), -1, np.int32)
            room_id = np.full(len(prim), -1, np.int32)
        shape = (n, height, width)
        result = RenderResult(
            rgb=rgb.reshape(*shape, 3),
            depth=depth.reshape(shape),
            object_id=object_id.reshape(shape),
            room_id=room_id.reshape(shape),
        )
        if single:
            result = RenderResult(*(a[0] for a in result))
        return result

    def _texture_colours(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Shaded colours ``[n_rays, 3]`` float32 with textures sampled at the hits."""
        rgb = self._shaded[prim].copy()
        tex = self._face_texture[prim]
        hit_tex = np.nonzero(tex >= 0)[0]
        if len(hit_tex) == 0:
            return rgb
        face_uv = self.mesh.face_uv
        assert face_uv is not None
        f = prim[hit_tex]
        b = bary[hit_tex].astype(np.float32)
        w0 = 1.0 - b[:, 0] - b[:, 1]
        uv = face_uv[f, 0] * w0[:, None] + face_uv[f, 1] * b[:, :1] + face_uv[f, 2] * b[:, 1:2]
        for ti in np.unique(tex[hit_tex]):
            sel = tex[hit_tex] == ti
            img = self.mesh.textures[int(ti)]
            h, w = img.shape[:2]
            u = np.mod(uv[sel, 0], 1.0)
            v = np.mod(uv[sel, 1], 1.0)
            col = np.clip((u * w).astype(np.int64), 0, w - 1)
            row = np.clip(((1.0 - v) * h).astype(np.int64), 0, h - 1)
            texel = img[row, col].astype(np.float32) / 255.0
            rows = hit_tex[sel]
            rgb[rows] = rgb[rows] * texel
        return rgb

    def render_panorama(
        self,
        agent_position: Any,
        heading: float,
        height: int = 224,
        width: int | None = None,
        hfov_deg: float = geometry.HFOV_DEG,
        camera_height: float = geometry.CAMERA_HEIGHT,
        n_views: int = geometry.N_VIEWS,
        ids: bool = True,
    ) -> RenderResult:
        """The ``n_views`` panorama at an agent's floor point ``[3]`` and heading (radians)."""
        poses = geometry.panorama_poses(agent_position, heading, camera_height, n_views)
        return self.render(poses, height, width, hfov_deg, ids=ids)
