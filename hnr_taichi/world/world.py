"""A :class:`World`: one mesh (generated house or any mesh file), its renderer and navigability."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from hnr_taichi import geometry
from hnr_taichi.world.catalog import Catalog, load_catalog
from hnr_taichi.world.houses import (
    HouseSpec,
    build_house_mesh,
    cached_house,
    face_rooms,
    generate_house,
    load_house_spec,
)
from hnr_taichi.world.mesh import MeshData, load_mesh, mesh_data_from_trimesh
from hnr_taichi.world.navigation import AGENT_HEIGHT, AGENT_RADIUS, CELL_SIZE, OccupancyGrid
from hnr_taichi.world.raycast import Renderer, RenderResult
from hnr_taichi.world.up_axis import (
    MIN_FLOOR_AREA,
    detect_up_axis,
    floor_footprints,
    no_floor_message,
    rotate_mesh,
    up_label,
    up_rotation,
)

__all__ = ["World"]

logger = logging.getLogger(__name__)


class World:
    """A static 3-D world: mesh, optional house spec, RGB-D renderer and occupancy grid.

    Build one with :meth:`from_spec`, :meth:`from_seed`, :meth:`from_file` (any trimesh-readable
    mesh; a ``.json`` house spec with the same stem is picked up) or the constructor.

    Args:
        mesh: the triangles (world frame: z up, metres).
        spec: the house spec when the mesh is a generated house (gives room ids and floor 0).
        name: a label for logs and file names.
        cell_size, agent_radius, agent_height: occupancy grid parameters.
        source: the mesh file it was read from (named in errors), if any.
        up: which axis of that file became world +z (``"+z"``, ``"+y"``, ``"matrix ..."``).
    """

    def __init__(
        self,
        mesh: MeshData,
        spec: HouseSpec | None = None,
        name: str = "world",
        cell_size: float = CELL_SIZE,
        agent_radius: float = AGENT_RADIUS,
        agent_height: float = AGENT_HEIGHT,
        source: str | None = None,
        up: str = "+z",
    ):
        if not isinstance(mesh, MeshData):
            raise TypeError(f"mesh: expected a MeshData, got {type(mesh).__name__}")
        self.mesh = mesh
        self.spec = spec
        self.name = name
        self.source = source
        self.up = up
        if spec is not None:
            mesh.face_room = face_rooms(mesh, spec)
        self.renderer = Renderer(mesh)
        self._grid: OccupancyGrid | None = None
        self._grid_args = (cell_size, agent_radius, agent_height)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_spec(cls, spec: HouseSpec, catalog: Catalog | None = None, **kw: Any) -> World:
        """Build the mesh of a house spec in memory."""
        data = mesh_data_from_trimesh(build_house_mesh(spec, catalog or load_catalog()))
        return cls(data, spec, name=kw.pop("name", f"house_s{spec.seed}"), **kw)

    @classmethod
    def from_seed(
        cls,
        seed: int,
        n_rooms: int = 4,
        catalog: Catalog | None = None,
        cache: bool = False,
        cache_dir: str | Path | None = None,
        **kw: Any,
    ) -> World:
        """Generate a house (optionally through the on-disk cache of .glb + .json)."""
        if cache:
            glb, _ = cached_house(seed, n_rooms, cache_dir, catalog)
            return cls.from_file(glb, **kw)
        return cls.from_spec(generate_house(seed, n_rooms, catalog), catalog, **kw)

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        spec: str | Path | HouseSpec | None = None,
        up: Any = "auto",
        **kw: Any,
    ) -> World:
        """Load any trimesh-readable mesh; ``spec`` (or ``<stem>.json`` beside it) is optional.

        Args:
            path: the mesh file (.glb, .gltf, .obj, .ply, ...).
            spec: the house spec of a generated house (default: ``<stem>.json`` beside it).
            up: which axis of the file is up (:mod:`hnr_taichi.world.up_axis`): ``"auto"``
                (default: with a house spec z, the project's frame; glTF files +Y, by their
                specification, unless the upward-facing footprint says z; other formats by
                that footprint), a signed axis name (``"z"``, ``"y"``, ``"-y"``, ``"x"``, ...)
                or a rotation matrix ``[3, 3]`` with ``world = R @ file``.
            **kw: ``name`` and the constructor's grid parameters.

        Raises:
            ValueError: the file cannot be read, ``up`` is not a valid value, a house spec's
                mesh is given another up than z, or no floor faces up in the chosen
                orientation (the message names the file and suggests ``--up``).
        """
        p = Path(path)
        data = load_mesh(p)
        if spec is None and p.with_suffix(".json").is_file() and p.suffix != ".json":
            spec = p.with_suffix(".json")
        if spec is not None and not isinstance(spec, HouseSpec):
            spec = load_house_spec(spec)
        auto = isinstance(up, str) and up.strip().lower() == "auto"
        if auto and spec is not None:
            label = "+z"  # a generated house: the project's own frame
        elif auto:
            choice = detect_up_axis(data, p)
            data, label = rotate_mesh(data, choice.rotation), choice.up
        else:
            rotation = up_rotation(up)
            label = up_label(rotation)
            if spec is not None and label != "+z":
                raise ValueError(
                    f"up: expected 'auto' or 'z' for the generated house {str(p)!r} (its spec "
                    f"is z up), got {up_label(up)!r}"
                )
            turned = rotate_mesh(data, rotation)
            if spec is None:
                chosen = floor_footprints(turned, ("+z",))["+z"]
                if chosen < MIN_FLOOR_AREA:
                    raise ValueError(no_floor_message(data, p, _file_axis(rotation)))
                others = floor_footprints(data, ("+z", "+y"))
                best = max(others, key=others.get)
                if others[best] > 4.0 * chosen:
                    logger.warning(
                        "%s: loaded with up %s, whose upward-facing footprint is %.1f m^2, but "
                        "the file's %s axis has %.1f m^2: is --up right? (--up auto decides)",
                        p,
                        label,
                        chosen,
                        best,
                        others[best],
                    )
            data = turned
        return cls(data, spec, name=kw.pop("name", p.stem), source=str(p), up=label, **kw)

    # ------------------------------------------------------------------ navigability
    @property
    def occupancy(self) -> OccupancyGrid:
        """The floor occupancy grid (computed on first use)."""
        if self._grid is None:
            cell, radius, height = self._grid_args
            floor_z = 0.0 if self.spec is not None else None
            try:
                self._grid = OccupancyGrid.from_mesh(
                    self.mesh,
                    cell_size=cell,
                    agent_radius=radius,
                    agent_height=height,
                    floor_z=floor_z,
                    scene=self.renderer.scene,
                )
            except ValueError as exc:
                if self.source is None or "floor" not in str(exc):
                    raise
                raise ValueError(
                    f"{self.source!r} (loaded with up {self.up}): {exc}; pass --up (up=...) "
                    "with the file's up axis"
                ) from exc
            if self.source is not None and self._grid.area == 0.0:
                logger.warning(
                    "%s (loaded with up %s): no navigable floor found; is its up axis right? "
                    "(--up)",
                    self.source,
                    self.up,
                )
        return self._grid

    @property
    def floor_z(self) -> float:
        return self.occupancy.floor_z

    def is_navigable(self, points: Any) -> np.ndarray:
        """Bool ``[n]``: navigable world points ``[n, 2|3]``."""
        return self.occupancy.is_navigable(points)

    def geodesic_distance(self, start: Any, goal: Any) -> float:
        """Shortest navigable path length in metres (inf if unreachable)."""
        return self.occupancy.geodesic_distance(start, goal)

    def shortest_path(self, start: Any, goal: Any, tree: Any = None) -> np.ndarray:
        """Shortest navigable polyline ``[n_points, 3]`` (``tree``: a reusable
        ``occupancy.path_tree(goal)``)."""
        return self.occupancy.shortest_path(start, goal, tree)

    def sample_navigable_point(self, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """``[n, 3]`` random navigable floor points."""
        return self.occupancy.sample_navigable(rng, n)

    def room_at(self, points: Any) -> np.ndarray:
        """Room ids ``[n]`` at world points ``[n, 2|3]`` (-1 without a spec or outside)."""
        p = np.atleast_2d(np.asarray(points, float))
        if self.spec is None:
            return np.full(len(p), -1, np.int32)
        return self.spec.room_at(p[:, :2])

    # ------------------------------------------------------------------ rendering
    def _check_position(self, position: Any, name: str) -> np.ndarray:
        p = np.asarray(
            position.detach().cpu().numpy() if hasattr(position, "detach") else position, float
        )
        if p.shape[-1:] != (3,):
            raise ValueError(
                f"{name}: expected a world point of shape [..., 3], got {list(p.shape)}"
            )
        if not np.isfinite(p).all():
            raise ValueError(f"{name}: expected finite coordinates, got {p.tolist()}")
        lo, hi = self.mesh.bounds
        q = p.reshape(-1, 3)
        outside = (q[:, :2] < lo[:2] - 1e-6).any(1) | (q[:, :2] > hi[:2] + 1e-6).any(1)
        if outside.any():
            raise ValueError(
                f"{name}: expected points inside the house bounds x in [{lo[0]:.2f}, {hi[0]:.2f}],"
                f" y in [{lo[1]:.2f}, {hi[1]:.2f}], got {q[outside][0].tolist()}"
            )
        return p

    def render_panorama(
        self,
        position: Any,
        heading: float,
        resolution: int = 224,
        hfov_deg: float = geometry.HFOV_DEG,
        n_views: int = geometry.N_VIEWS,
        ids: bool = True,
    ) -> RenderResult:
        """The panorama ``[n_views, res, res, ...]`` at an agent's floor point ``[3]``.

        View k looks at ``heading + k * 360 / n_views`` deg; cameras are 1.25 m above the
        given point. Raises ValueError for NaN or out-of-house positions or headings.
        """
        p = self._check_position(position, "position")
        if p.shape != (3,):
            raise ValueError(f"position: expected shape [3], got {list(p.shape)}")
        if not math.isfinite(float(heading)):
            raise ValueError(f"heading: expected a finite angle in radians, got {heading}")
        return self.renderer.render_panorama(
            p, float(heading), resolution, resolution, hfov_deg, n_views=n_views, ids=ids
        )

    def render_views(
        self,
        positions: Any,
        yaws: Any,
        resolution: int = 224,
        hfov_deg: float = geometry.HFOV_DEG,
        camera_height: float = geometry.CAMERA_HEIGHT,
        ids: bool = True,
    ) -> RenderResult:
        """Single views at any headings: floor points ``[n, 3]`` and yaws ``[n]`` (radians), all
        in one raycast call (e.g. future-view targets at candidate locations)."""
        p = self._check_position(positions, "positions").reshape(-1, 3)
        y = np.asarray(yaws, float).reshape(-1)
        if len(y) != len(p):
            raise ValueError(f"yaws: expected {len(p)} values (one per position), got {len(y)}")
        if not np.isfinite(y).all():
            raise ValueError("yaws: expected finite angles, got NaN or inf")
        cam = p.copy()
        cam[:, 2] += camera_height
        poses = geometry.camera_to_world(cam, y)
        return self.renderer.render(poses, resolution, resolution, hfov_deg, ids=ids)

    def render(
        self,
        poses: Any,
        resolution: int = 224,
        hfov_deg: float = geometry.HFOV_DEG,
        ids: bool = True,
    ) -> RenderResult:
        """Views at arbitrary camera-to-world poses ``[n, 4, 4]``."""
        return self.renderer.render(poses, resolution, resolution, hfov_deg, ids=ids)


def _file_axis(rotation: np.ndarray) -> str:
    """The signed file axis that ``rotation`` turns into world +z (its nearest one)."""
    up = np.asarray(rotation, np.float64)[2]  # world z = row 2 . file coordinates
    k = int(np.argmax(np.abs(up)))
    return ("+" if up[k] > 0 else "-") + "xyz"[k]
