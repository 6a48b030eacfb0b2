"""Floor occupancy grid, navigability, geodesic distances and shortest paths.

The grid is computed from the mesh by raycasts (open3d RaycastingScene): a column is
free when there is floor under it (within ``floor_tolerance`` of the floor height), nothing
between 2 cm above the floor and the agent's height, and the column is not inside a closed object
(probes hitting back faces, see ``_probe_columns``). The free mask is eroded by the agent
radius (Euclidean distance transform), and the navigable region is the largest 8-connected
component (or the one a caller picks).

Geodesic distances run scipy's Dijkstra (``scipy.sparse.csgraph``) on the grid graph with
16 neighbours (straight, diagonal and knight moves, no corner cutting), whose distances exceed
the true Euclidean-in-free-space length by at most ~2.7 %. Point-to-point paths are then
shortened by string pulling (line-of-sight checks), so :meth:`OccupancyGrid.shortest_path`
lengths are close to exact.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from hnr_taichi.world.mesh import MeshData

__all__ = [
    "AGENT_HEIGHT",
    "AGENT_RADIUS",
    "CELL_SIZE",
    "OccupancyGrid",
    "PathTree",
    "estimate_floor_height",
]

logger = logging.getLogger(__name__)

AGENT_RADIUS: float = 0.1  # metres
AGENT_HEIGHT: float = 1.5  # metres
CELL_SIZE: float = 0.05  # metres

_MOVES = np.array(
    [(1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]
    + [(2, 1), (1, 2), (-1, 2), (-2, 1), (-2, -1), (-1, -2), (1, -2), (2, -1)]
)


def estimate_floor_height(mesh: MeshData, bin_size: float = 0.05) -> float:
    """Height of the main floor: the lowest upward-facing surface height holding at least half
    the area of the largest one (so a ceiling slab's top face does not win)."""
    normals = mesh.face_normals()
    areas = mesh.face_areas()
    up = normals[:, 2] > 0.9
    if not up.any():
        raise ValueError("mesh: expected upward-facing floor triangles, found none")
    z = mesh.vertices[mesh.faces[up]].mean(1)[:, 2].astype(np.float64)
    a = areas[up]
    lo = z.min()
    bins = np.floor((z - lo) / bin_size).astype(np.int64)
    hist = np.bincount(bins, weights=a)
    best = int(np.nonzero(hist >= 0.5 * hist.max())[0][0])
    sel = bins == best
    return float(np.average(z[sel], weights=a[sel]))


class PathTree(NamedTuple):
    """`OccupancyGrid.path_tree`: ``goal [2|3]``, its graph ``node`` and the Dijkstra
    ``predecessors`` (toward the goal) of every navigable cell."""

    goal: np.ndarray
    node: int
    predecessors: np.ndarray


@dataclass
class OccupancyGrid:
    """Navigability on a regular floor grid.

    Cell ``(i, j)`` covers x in ``[origin_x + i c, origin_x + (i + 1) c)`` and y likewise.

    Attributes:
        origin: ``[2]`` world (x, y) of the corner of cell (0, 0).
        cell_size: metres per cell.
        floor_z: floor height in metres.
        free: ``[nx, ny]`` bool, floor present and no obstacle in the column.
        navigable: ``[nx, ny]`` bool, where the agent's centre may be (free, eroded by the
            radius, restricted to the chosen connected component).
        agent_radius, agent_height: the agent the grid was computed for.
    """

    origin: np.ndarray
    cell_size: float
    floor_z: float
    free: np.ndarray
    navigable: np.ndarray
    agent_radius: float = AGENT_RADIUS
    agent_height: float = AGENT_HEIGHT
    _graph: Any = field(default=None, repr=False)
    _index: Any = field(default=None, repr=False)
    _clearance: Any = field(default=None, repr=False)
    _components: Any = field(default=None, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mesh(
        cls,
        mesh: MeshData,
        cell_size: float = CELL_SIZE,
        agent_radius: float = AGENT_RADIUS,
        agent_height: float = AGENT_HEIGHT,
        floor_z: float | None = None,
        floor_tolerance: float = 0.15,
        supersample: int = 2,
        component_point: Any = None,
        scene: o3d.t.geometry.RaycastingScene | None = None,
        max_cells: int = 4_000_000,
    ) -> OccupancyGrid:
        """Compute the grid from a mesh.

        Args:
            mesh: the world's triangles.
            cell_size: grid resolution in metres (> 0).
            agent_radius, agent_height: agent cylinder in metres.
            floor_z: floor height; estimated with :func:`estimate_floor_height` when None.
            floor_tolerance: how far below the probe start a floor hit may be.
            supersample: rays per cell side; a cell is blocked if any of its rays is.
            component_point: ``[2]`` or ``[3]`` world point whose connected component becomes
                the navigable region (default: the largest component).
            scene: an existing RaycastingScene of ``mesh`` to reuse.
            max_cells: refuse grids larger than this (a huge ground plane, a wrong scale).
        """
        if not isinstance(mesh, MeshData):
            raise TypeError(f"mesh: expected a MeshData, got {type(mesh).__name__}")
        for name, v in (
            ("cell_size", cell_size),
            ("agent_radius", agent_radius),
            ("agent_height", agent_height),
        ):
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a positive number of metres, got {v}")
        if int(supersample) < 1:
            raise ValueError(f"supersample: expected an int >= 1, got {supersample}")
        s = int(supersample)
        fz = estimate_floor_height(mesh) if floor_z is None else float(floor_z)
        lo, hi = mesh.bounds[0, :2].astype(np.float64), mesh.bounds[1, :2].astype(np.float64)
        origin = lo - cell_size
        nx, ny = (np.ceil((hi - origin) / cell_size).astype(int) + 1).tolist()
        if scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)),
            )
        if nx * ny > max_cells:
            raise ValueError(
                f"cell_size: the mesh's floor bounds need {nx} x {ny} cells at {cell_size} m, more "
                f"than max_cells={max_cells}; expected a larger cell_size or a smaller mesh"
            )
        sub = (np.arange(s) + 0.5) / s * cell_size
        xs = origin[0] + (np.arange(nx)[:, None] * cell_size + sub[None]).reshape(-1)
        ys = origin[1] + (np.arange(ny)[:, None] * cell_size + sub[None]).reshape(-1)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        xy = np.stack([gx.ravel(), gy.ravel()], 1)
        chunk = 262144
        ok_flat = np.concatenate(
            [
                _probe_columns(scene, xy[i : i + chunk], fz, agent_height, floor_tolerance)
                for i in range(0, len(xy), chunk)
            ]
        )
        ok = ok_flat.reshape(nx, s, ny, s)
        free = ok.all(axis=(1, 3))
        free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
        clearance = ndimage.distance_transform_edt(free) * cell_size
        eroded = clearance > agent_radius + 1e-9
        labels, n_comp = ndimage.label(eroded, structure=np.ones((3, 3), bool))
        if n_comp == 0:
            logger.warning("occupancy: no navigable cell found (floor_z=%.3f)", fz)
            nav = eroded
        else:
            if component_point is not None:
                ij = cls._cell_of(origin, cell_size, np.asarray(component_point, float)[:2])
                if not (0 <= ij[0] < nx and 0 <= ij[1] < ny) or labels[ij[0], ij[1]] == 0:
                    raise ValueError(
                        "component_point: expected a navigable point inside the mesh bounds, "
                        f"got {np.asarray(component_point).tolist()}"
                    )
                keep = labels[ij[0], ij[1]]
            else:
                keep = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1
            nav = labels == keep
        grid = cls(
            origin=origin,
            cell_size=float(cell_size),
            floor_z=fz,
            free=free,
            navigable=nav,
            agent_radius=float(agent_radius),
            agent_height=float(agent_height),
        )
        grid._clearance = clearance
        logger.debug(
            "occupancy: %dx%d cells, floor %.3f m, %.2f m2 navigable", nx, ny, fz, grid.area
        )
        return grid

    # ------------------------------------------------------------------ queries
    @staticmethod
    def _cell_of(origin: np.ndarray, cell: float, xy: np.ndarray) -> np.ndarray:
        return np.floor((xy - origin) / cell).astype(np.int64)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.navigable.shape)  # type: ignore[return-value]

    @property
    def area(self) -> float:
        """Navigable area in square metres."""
        return float(self.navigable.sum()) * self.cell_size**2

    def cell_of(self, points: Any) -> np.ndarray:
        """Integer cells ``[n, 2]`` (or ``[2]``) of world points ``[n, 2|3]`` (or ``[2|3]``)."""
        p = np.asarray(points, np.float64)
        return self._cell_of(self.origin, self.cell_size, p[..., :2])

    def cell_centre(self, cells: Any) -> np.ndarray:
        """World (x, y) ``[n, 2]`` of cell centres ``[n, 2]``."""
        return self.origin + (np.asarray(cells, np.float64) + 0.5) * self.cell_size

    def _inside(self, ij: np.ndarray) -> np.ndarray:
        nx, ny = self.shape
        return (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)

    def is_navigable(self, points: Any) -> np.ndarray:
        """Bool ``[n]`` (or scalar): can the agent's centre stand at world points ``[n, 2|3]``?

        NaN points are not navigable.
        """
        p = np.asarray(points, np.float64)
        single = p.ndim == 1
        p = np.atleast_2d(p)[:, :2]
        finite = np.isfinite(p).all(-1)
        ij = self._cell_of(self.origin, self.cell_size, np.where(finite[:, None], p, 0.0))
        ok = self._inside(ij) & finite
        out = np.zeros(len(p), bool)
        out[ok] = self.navigable[ij[ok, 0], ij[ok, 1]]
        return out[0] if single else out

    def clearance(self, points: Any) -> np.ndarray:
        """Distance ``[n]`` in metres from points ``[n, 2|3]`` to the nearest blocked cell."""
        p = np.asarray(points, np.float64)
        single = p.ndim == 1
        ij = self._cell_of(self.origin, self.cell_size, np.atleast_2d(p)[:, :2])
        ok = self._inside(ij)
        out = np.zeros(len(ij))
        out[ok] = self._clearance_map()[ij[ok, 0], ij[ok, 1]]
        return out[0] if single else out

    def _clearance_map(self) -> np.ndarray:
        if self._clearance is None:
            self._clearance = ndimage.distance_transform_edt(self.free) * self.cell_size
        return self._clearance

    def segment_navigable(self, a: Any, b: Any) -> bool:
        """Whether the straight segment from ``a`` to ``b`` (world ``[2|3]``) stays navigable."""
        a = np.asarray(a, np.float64)[:2]
        b = np.asarray(b, np.float64)[:2]
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / (0.25 * self.cell_size))) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        return bool(self.is_navigable(a + s * (b - a)).all())

    def sample_navigable(self, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """``[n, 3]`` uniformly random navigable points on the floor (a random navigable cell,
        a uniform point inside it)."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
        cells = np.argwhere(self.navigable)
        if len(cells) == 0:
            raise ValueError("grid: has no navigable cell to sample from")
        pick = cells[rng.integers(0, len(cells), size=n)]
        xy = self.cell_centre(pick) + rng.uniform(-0.49, 0.49, size=(n, 2)) * self.cell_size
        return np.concatenate([xy, np.full((n, 1), self.floor_z)], 1)

    # ------------------------------------------------------------------ graph
    def _build_graph(self) -> None:
        nav = self.navigable
        nx, ny = nav.shape
        index = np.full(nav.shape, -1, np.int64)
        cells = np.argwhere(nav)
        index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
        rows, cols, wts = [], [], []
        for di, dj in _MOVES:
            tgt = cells + (di, dj)
            ok = (tgt[:, 0] >= 0) & (tgt[:, 0] < nx) & (tgt[:, 1] >= 0) & (tgt[:, 1] < ny)
            ok[ok] = nav[tgt[ok, 0], tgt[ok, 1]]
            # no corner cutting: every cell the move sweeps through must be navigable
            if abs(di) + abs(dj) >= 2:
                for ci, cj in _swept_cells(di, dj):
                    mid = cells + (ci, cj)
                    inside = (
                        (mid[:, 0] >= 0) & (mid[:, 0] < nx) & (mid[:, 1] >= 0) & (mid[:, 1] < ny)
                    )
                    ok &= inside
                    ok[ok] &= nav[mid[ok, 0], mid[ok, 1]]
            src = np.nonzero(ok)[0]
            rows.append(src)
            cols.append(index[tgt[ok, 0], tgt[ok, 1]])
            wts.append(np.full(len(src), np.hypot(di, dj) * self.cell_size))
        n = len(cells)
        self._graph = csr_matrix(
            (np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        )
        self._index = index

    def _node(self, point: Any, name: str, snap: float = 0.2) -> int:
        """Graph node of a world point; snaps to the nearest navigable cell within ``snap`` m."""
        p = np.asarray(point, np.float64)
        if p.shape not in ((2,), (3,)):
            raise ValueError(f"{name}: expected a world point of shape [2] or [3], got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"{name}: expected a finite point, got {p.tolist()}")
        if self._graph is None:
            self._build_graph()
        ij = self.cell_of(p)
        if self._inside(ij) and self._index[ij[0], ij[1]] >= 0:
            return int(self._index[ij[0], ij[1]])
        r = int(np.ceil(snap / self.cell_size))
        nx, ny = self.shape
        i0, i1 = max(ij[0] - r, 0), min(ij[0] + r + 1, nx)
        j0, j1 = max(ij[1] - r, 0), min(ij[1] + r + 1, ny)
        if i0 < i1 and j0 < j1:
            win = self._index[i0:i1, j0:j1]
            cand = np.argwhere(win >= 0)
            if len(cand):
                centres = self.cell_centre(cand + (i0, j0))
                d = np.linalg.norm(centres - p[:2], axis=1)
                k = int(np.argmin(d))
                if d[k] <= snap:
                    return int(win[cand[k, 0], cand[k, 1]])
        raise ValueError(
            f"{name}: expected a point in the navigable region (within {snap} m), got {p.tolist()}"
        )

    def component_of(self, points: Any) -> np.ndarray:
        """Integer labels ``[n]`` (or a scalar) of the path graph's connected components at
        world points ``[n, 2|3]``; -1 where a point is not navigable (NaN included).

        Two navigable points have the same label exactly when the geodesic distance between
        them is finite: the labels are those of the graph :meth:`geodesic_distance` searches.
        """
        p = np.asarray(points, np.float64)
        if p.ndim not in (1, 2) or p.shape[-1] not in (2, 3):
            raise ValueError(f"points: expected [n, 2|3] or [2|3] world points, got {p.shape}")
        single = p.ndim == 1
        p = np.atleast_2d(p)[:, :2]
        if self._graph is None:
            self._build_graph()
        if self._components is None:
            _, self._components = connected_components(self._graph, directed=False)
        finite = np.isfinite(p).all(-1)
        ij = self._cell_of(self.origin, self.cell_size, np.where(finite[:, None], p, 0.0))
        ok = self._inside(ij) & finite
        node = np.full(len(p), -1, np.int64)
        node[ok] = self._index[ij[ok, 0], ij[ok, 1]]
        out = np.full(len(p), -1, np.int64)
        out[node >= 0] = self._components[node[node >= 0]]
        return out[0] if single else out

    def distance_field(self, point: Any) -> np.ndarray:
        """Geodesic distance ``[nx, ny]`` in metres from a world point to every cell
        (inf where unreachable or not navigable)."""
        src = self._node(point, "point")
        d = dijkstra(self._graph, indices=src)
        out = np.full(self.shape, np.inf)
        cells = np.argwhere(self._index >= 0)
        out[cells[:, 0], cells[:, 1]] = d[self._index[cells[:, 0], cells[:, 1]]]
        return out

    def path_tree(self, goal: Any) -> PathTree:
        """The shortest-path tree toward ``goal`` (one Dijkstra over the grid).

        ``shortest_path(start, goal, tree=tree)`` then only walks the predecessors, for any
        start: what a controller that replans toward one target after every action needs.
        The move graph is symmetric, so the tree rooted at the goal gives shortest paths to it.
        """
        b = self._node(goal, "goal")
        _, pred = dijkstra(self._graph, indices=b, return_predecessors=True)
        return PathTree(np.asarray(goal, np.float64).reshape(-1).copy(), b, pred)

    def shortest_path(self, start: Any, goal: Any, tree: PathTree | None = None) -> np.ndarray:
        """Shortest navigable polyline ``[n_points, 3]`` (floor height) from start to goal.

        The first and last points are ``start`` and ``goal`` themselves (when they are
        navigable; snapped otherwise). Raises ValueError when the goal is unreachable.
        ``tree``: a :meth:`path_tree` of this ``goal`` (reused across starts).
        """
        a = self._node(start, "start")
        if tree is not None:
            g = np.asarray(goal, np.float64).reshape(-1)
            if g.shape != tree.goal.shape or not np.allclose(g, tree.goal):
                raise ValueError(
                    f"tree: expected the path tree of goal {g.tolist()}, got the tree of "
                    f"{tree.goal.tolist()}"
                )
            b = tree.node
            if a != b and tree.predecessors[a] < 0:
                raise ValueError(f"goal: expected a point reachable from start, got {list(goal)}")
            chain = [a]
            while chain[-1] != b:
                chain.append(int(tree.predecessors[chain[-1]]))
        else:
            b = self._node(goal, "goal")
            _, pred = dijkstra(self._graph, indices=a, return_predecessors=True)
            if a != b and pred[b] < 0:
                raise ValueError(f"goal: expected a point reachable from start, got {list(goal)}")
            chain = [b]
            while chain[-1] != a:
                chain.append(int(pred[chain[-1]]))
            chain.reverse()
        cells = np.argwhere(self._index >= 0)
        xy = self.cell_centre(cells[np.asarray(chain)])
        sp = np.asarray(start, np.float64)[:2]
        gp = np.asarray(goal, np.float64)[:2]
        if self.is_navigable(sp):
            xy[0] = sp
        else:
            xy = np.concatenate([xy[:1], xy])
        if self.is_navigable(gp):
            xy[-1] = gp
        xy = self._string_pull(xy)
        return np.concatenate([xy, np.full((len(xy), 1), self.floor_z)], 1)

    def _string_pull(self, xy: np.ndarray) -> np.ndarray:
        """Drop chain points while the shortcut stays navigable (greedy line of sight)."""
        out = [xy[0]]
        anchor = xy[0]
        for k in range(1, len(xy) - 1):
            if not self.segment_navigable(anchor, xy[k + 1]):
                anchor = xy[k]
                out.append(anchor)
        out.append(xy[-1])
        return np.asarray(out)

    def geodesic_distance(self, start: Any, goal: Any) -> float:
        """Length in metres of :meth:`shortest_path` (inf when unreachable)."""
        try:
            path = self.shortest_path(start, goal)
        except ValueError as exc:
            if "reachable" in str(exc):
                return float("inf")
            raise
        return float(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1).sum())


def _probe_columns(
    scene: o3d.t.geometry.RaycastingScene,
    xy: np.ndarray,
    fz: float,
    agent_height: float,
    floor_tolerance: float,
) -> np.ndarray:
    """Bool ``[n]``: is the agent's column at floor points ``xy`` ``[n, 2]`` free?

    Seven probes per column: up from 2 cm above the floor (nothing below the agent's height),
    down from there (floor within ``floor_tolerance``), down from the agent's height (nothing
    between), and four horizontal probes at half height. A probe starting inside a closed object
    hits back faces (normal along the ray): inside = three of the four horizontal probes agree,
    or the upward probe and two horizontal ones do (a wall: its top and both long sides; its
    ends may be hidden inside the neighbouring wall). One mis-oriented ceiling or wall alone
    does not fake it; probes may disagree where faces coincide (a ceiling on a wall top).
    """
    n = len(xy)
    z0, z1, zm = fz + 0.02, fz + agent_height, fz + 0.5 * agent_height
    probes = [(z0, (0, 0, 1)), (z0, (0, 0, -1)), (z1, (0, 0, -1))]
    probes += [(zm, (1, 0, 0)), (zm, (-1, 0, 0)), (zm, (0, 1, 0)), (zm, (0, -1, 0))]
    rays = np.zeros((len(probes), n, 6), np.float32)
    for k, (z, d) in enumerate(probes):
        rays[k, :, :2] = xy
        rays[k, :, 2] = z
        rays[k, :, 3:] = d
    hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)))
    t = hit["t_hit"].numpy().reshape(len(probes), n)
    nrm = hit["primitive_normals"].numpy().reshape(len(probes), n, 3)
    back = np.isfinite(t) & ((nrm * rays[:, :, 3:]).sum(-1) > 0)
    n_side = back[3:].sum(0)
    inside = (n_side >= 3) | (back[0] & (n_side >= 2))
    blocked = (t[0] < agent_height - 0.02) | (t[2] < agent_height - 0.04) | inside
    return (t[1] <= floor_tolerance) & ~blocked


def _swept_cells(di: int, dj: int) -> list[tuple[int, int]]:
    """Cells a move of (di, dj) passes through besides its ends (for corner-cutting checks)."""
    if abs(di) == 1 and abs(dj) == 1:
        return [(di, 0), (0, dj)]
    if abs(di) == 2:
        h = di // 2
        return [(h, 0), (h, dj), (di, 0), (0, dj)]
    h = dj // 2
    return [(0, h), (di, h), (0, dj), (di, 0)]
