"""Spatial-hash grid and exact radius-limited k-nearest-neighbour search."""

from __future__ import annotations

import functools
import logging
import math
from typing import Any, NamedTuple

import torch

from .. import checks
from . import _checks

logger = logging.getLogger(__name__)

MAX_K = 64
CHUNK = 8  # points per culling chunk
# cells each way a query may visit: (2 * 32 + 1) ** 3 = 274,625 cells per query at most
MAX_STENCIL_EXTENT = 32
# |coordinate / cell_size| must stay well inside int64 hashing and float precision
_MAX_CELL_COORD = 2.0**40


class HashGrid(NamedTuple):
    """A neighbour grid of a point cloud, built by :func:`build_hash_grid`.

    Cells of edge ``cell_size`` map to slots: in the *dense* layout every cell of the cloud's
    bounding box (padded by one cell) has its own slot and a cell outside it maps to an empty
    sentinel slot; in the *hash* layout (the fallback for sparse clouds in large boxes) cells
    are hashed into a power-of-two table and may share a slot.

    Fields:
        points: ``[n_points, 3]`` the cloud, in its original order.
        sorted_points: ``[n_points, 3]`` the cloud ordered by slot (contiguous per slot).
        order: ``[n_points]`` int32, original index of each sorted point.
        cell_start: ``[table_size + 1]`` int32, first sorted position of each slot.
        cell_count: ``[table_size + 1]`` int32, number of points in each slot.
        cell_lo, cell_hi: ``[table_size + 1, 3]`` bounding box of each slot's points (queries
            skip slots whose box is farther than the radius or the current k-th distance).
        chunk_first: ``[table_size + 2]`` int32, each slot's chunks are
            ``chunk_first[s] .. chunk_first[s + 1] - 1``; a chunk is at most ``CHUNK``
            consecutive sorted points, Morton-ordered within the cell.
        chunk_offsets: ``[n_chunks + 1]`` int32, sorted-point range of each chunk.
        chunk_lo, chunk_hi: ``[n_chunks, 3]`` bounding box of each chunk (a second culling
            level inside a cell).
        neighbor_mask: ``[table_size + 1]`` int32; bit s of a slot is set when a cell mapping
            to it has an occupied neighbour at offset ``stencil(1)[s]`` (exact in the dense
            layout, a superset under hash collisions: skipping unset bits is exact either way).
            Used when radius <= cell_size.
        cell_size: edge of a cubic cell, metres.
        table_size: number of real slots (the tables have one more, the empty sentinel).
        layout: ``"dense"`` or ``"hash"``.
        tables: the packed buffers the kernels read (the tables above are views of them).
        lengths: for a batched grid (:func:`build_batched_grid`), ``[batch]`` int64 points
            of each cloud (``points`` holds them packed, cloud after cloud); else None.
    """

    points: torch.Tensor
    sorted_points: torch.Tensor
    order: torch.Tensor
    cell_start: torch.Tensor
    cell_count: torch.Tensor
    cell_lo: torch.Tensor
    cell_hi: torch.Tensor
    chunk_first: torch.Tensor
    chunk_offsets: torch.Tensor
    chunk_lo: torch.Tensor
    chunk_hi: torch.Tensor
    neighbor_mask: torch.Tensor
    cell_size: float
    table_size: int
    layout: str
    tables: Any
    lengths: torch.Tensor | None = None

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def slots(self, cells: torch.Tensor) -> torch.Tensor:
        """The slots ``[n]`` (int64) of integer cells ``[n, 3]`` (int64), as queries find them."""
        return self.tables.layout.slots(cells)


class Neighbors(NamedTuple):
    """Result of :func:`radius_knn`.

    Fields:
        idx: ``[n_queries, k]`` int64 indices into the cloud, sorted by (distance, index);
            -1 where fewer than k points lie within the radius.
        dist: ``[n_queries, k]`` Euclidean distances; inf where idx is -1.
        counts: ``[n_queries]`` int64 number of valid neighbours (<= k).
    """

    idx: torch.Tensor
    dist: torch.Tensor
    counts: torch.Tensor


LAYOUTS = ("auto", "dense", "hash")
MAX_DENSE_CELLS = 1 << 27  # a forced dense layout's table limit (about 2 GB of tables)


def build_hash_grid(points: torch.Tensor, cell_size: float, layout: str = "auto") -> HashGrid:
    """Build a neighbour grid of ``points [n_points, 3]`` with cubic cells of ``cell_size``.

    Points are bucketed by integer cell and the cells mapped to slots (``layout``: ``"dense"``,
    one slot per cell of the padded bounding box; ``"hash"``, a power-of-two hash table;
    ``"auto"``, dense when the box has at most ``max(8 n_points, 65,536)`` cells); a counting
    sort (per-slot counts, exclusive prefix sum, stable key order) makes each slot's points
    contiguous. The result is deterministic: same input, same grid, any thread count. Queries
    are exact for any radius and either layout; a cell size near the query radius is fastest.

    Example:
        >>> grid = build_hash_grid(torch.rand(1000, 3), cell_size=0.1)
    """
    _checks.tensor("points", points, ndim=2, last=3, shape_doc="[n_points, 3]")
    cell = _checks.positive_float("cell_size", cell_size)
    return _build(points.detach().contiguous(), cell, layout)


def _build(
    pts: torch.Tensor,
    cell: float,
    layout: str,
    batch: torch.Tensor | None = None,
    batches: int = 1,
    lengths: torch.Tensor | None = None,
) -> HashGrid:
    """The checks and the build shared by :func:`build_hash_grid` and
    :func:`build_batched_grid` (``pts`` packed, ``batch`` each point's cloud)."""
    from ..kernels.neighbors import build_tables, choose_layout

    checks.one_of("layout", layout, LAYOUTS)
    n = pts.shape[0]
    if cell >= _max_squarable(pts.dtype):
        raise ValueError(
            f"cell_size: expected a value < {_max_squarable(pts.dtype):.3g} for {pts.dtype} "
            f"points, got {cell!r}"
        )
    if n > 0:
        m = _checks.magnitude("points", pts)
        limit = max_coordinate(pts.dtype, cell)
        if m >= limit:
            raise ValueError(
                f"points: coordinates up to {m:.3g} are too large for cell_size {cell} and "
                f"{pts.dtype} (|coordinate| must be < {limit:.3g}: cell indices below 2**40, "
                f"squared distances finite)"
            )
    stencil27 = _stencil_cpu(1).to(pts.device)
    if n == 0:  # the tables of one point at the origin, then emptied
        one = torch.zeros((1, 3), dtype=pts.dtype, device=pts.device)
        empty = _empty_grid(pts, cell, build_tables(one, cell, CHUNK, stencil27, "dense"))
        return empty._replace(lengths=lengths)
    if layout == "dense":
        cells = choose_layout(pts, cell, "dense", batch, batches).table_size
        if cells > MAX_DENSE_CELLS:
            raise ValueError(
                f"layout: 'dense' needs {cells} cells for these points at cell_size {cell} "
                f"(at most {MAX_DENSE_CELLS}); use 'auto' or 'hash'"
            )
    t = build_tables(pts, cell, CHUNK, stencil27, layout, batch, batches)
    v = t.views()
    return HashGrid(
        points=pts,
        sorted_points=t.sorted_points,
        order=v["order"],
        cell_start=t.cell_start,
        cell_count=t.cell_count,
        cell_lo=v["cell_lo"],
        cell_hi=v["cell_hi"],
        chunk_first=v["chunk_first"],
        chunk_offsets=v["chunk_offsets"],
        chunk_lo=v["chunk_lo"],
        chunk_hi=v["chunk_hi"],
        neighbor_mask=v["neighbor_mask"],
        cell_size=cell,
        table_size=t.layout.table_size,
        layout="dense" if t.layout.dense else "hash",
        tables=t,
        lengths=lengths,
    )


def _empty_grid(pts: torch.Tensor, cell: float, t: Any) -> HashGrid:
    """A grid of no points: every slot empty (the tables of one point, with its entries
    removed), so queries find nothing without a special case."""
    t.itab[: t.layout.table_size + 2] = 0  # chunk_first: no chunks anywhere
    t.itab[t.offsets[4] : t.offsets[5]] = 0  # neighbour masks: nothing occupied
    v = t.views()
    return HashGrid(
        points=pts,
        sorted_points=pts,
        order=v["order"][:0],
        cell_start=torch.zeros_like(t.cell_start),
        cell_count=torch.zeros_like(t.cell_count),
        cell_lo=v["cell_lo"],
        cell_hi=v["cell_hi"],
        chunk_first=v["chunk_first"],
        chunk_offsets=v["chunk_offsets"][:1] * 0,
        chunk_lo=v["chunk_lo"][:0],
        chunk_hi=v["chunk_hi"][:0],
        neighbor_mask=v["neighbor_mask"],
        cell_size=cell,
        table_size=t.layout.table_size,
        layout="dense",
        tables=t,
    )


@functools.lru_cache(maxsize=32)
def _stencil_cpu(extent: int) -> torch.Tensor:
    """Cell offsets within ``extent``, nearest first (by the least possible distance)."""
    r = torch.arange(-extent, extent + 1)
    off = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    gap = (off.abs() - 1).clamp(min=0)
    key = (gap * gap).sum(1) * 1000 + (off * off).sum(1)
    return off[torch.argsort(key, stable=True)].to(torch.int32).contiguous()


def _max_squarable(dtype: torch.dtype) -> float:
    """Largest magnitude whose squared distances (sums of three squared differences of two
    such coordinates) stay finite in ``dtype``."""
    return math.sqrt(torch.finfo(dtype).max / 12.0)


def max_coordinate(dtype: torch.dtype, cell_size: float) -> float:
    """Largest ``|coordinate|`` (exclusive) a grid of ``cell_size`` over ``dtype`` points
    handles: cell indices stay below 2**40 and squared distances stay finite."""
    return min(_MAX_CELL_COORD * cell_size, _max_squarable(dtype))


def _check_radius(radius: object, grid: HashGrid) -> float:
    r = _checks.positive_float("radius", radius)
    limit = _max_squarable(grid.points.dtype)
    if r >= limit:
        raise ValueError(
            f"radius: expected a value < {limit:.3g} for {grid.points.dtype} points, got {r!r}"
        )
    if r / grid.cell_size > MAX_STENCIL_EXTENT:
        raise ValueError(
            f"radius: expected at most {MAX_STENCIL_EXTENT} cells of the grid's cell_size "
            f"{grid.cell_size:.3g} (radius <= {MAX_STENCIL_EXTENT * grid.cell_size:.3g}), got "
            f"{r!r}; build the grid with a cell size near the radius"
        )
    return r


def stencil(grid: HashGrid, radius: float) -> torch.Tensor:
    """Offsets ``[n_cells, 3]`` int32 of the cells a query within ``radius`` must visit."""
    extent = max(1, math.ceil(radius / grid.cell_size))
    if extent > 4:
        logger.warning(
            "radius %.3g is %d cells of size %.3g: each query visits %d cells; "
            "a cell size near the radius is faster",
            radius,
            extent,
            grid.cell_size,
            (2 * extent + 1) ** 3,
        )
    return _stencil_cpu(extent).to(grid.points.device)


def _check_grid(grid: object) -> HashGrid:
    if not isinstance(grid, HashGrid):
        raise TypeError(
            f"grid: expected a HashGrid from build_hash_grid, got {type(grid).__name__}"
        )
    return grid


def _check_single(grid: HashGrid) -> HashGrid:
    if grid.lengths is not None:
        raise ValueError(
            "grid: expected a grid of one cloud (build_hash_grid); this one is batched "
            "(build_batched_grid): query it with radius_knn_batched"
        )
    return grid


def _check_queries(name: str, queries: object, grid: HashGrid) -> torch.Tensor:
    q = _checks.tensor(name, queries, ndim=2, last=3, shape_doc=f"[n_{name}, 3]")
    _checks.same_dtype(name, q, "the grid's points", grid.points)
    m = _checks.magnitude(name, q)
    limit = max_coordinate(q.dtype, grid.cell_size)
    if m >= limit:
        raise ValueError(
            f"{name}: coordinates up to {m:.3g} are too large for the grid's cell_size "
            f"{grid.cell_size:.3g} (|coordinate| must be < {limit:.3g})"
        )
    return q.detach().contiguous()


def radius_knn(grid: HashGrid, queries: torch.Tensor, k: int, radius: float) -> Neighbors:
    """The ``k`` nearest points of the grid within ``radius`` of each query.

    Args:
        grid: from :func:`build_hash_grid`.
        queries: ``[n_queries, 3]``, same dtype and device as the grid's points.
        k: neighbours per query, 1 .. 64.
        radius: search radius (inclusive: a point at exactly ``radius`` is a neighbour), at
            most ``MAX_STENCIL_EXTENT`` (32) cells of the grid's cell size.

    Returns:
        :class:`Neighbors` (idx, dist, counts), exact: identical to brute force, sorted by
        distance then index, missing entries idx = -1 and dist = inf. Not differentiable
        (indices); gather the points and recompute distances where gradients are needed.

    Example:
        >>> nb = radius_knn(grid, torch.rand(10, 3), k=4, radius=0.2)
        >>> nb.idx.shape
        torch.Size([10, 4])
    """
    from ..kernels.neighbors import knn_query

    g = _check_single(_check_grid(grid))
    kk = _checks.positive_int("k", k, maximum=MAX_K)
    r = _check_radius(radius, g)
    q = _check_queries("queries", queries, g)
    n = q.shape[0]
    if n == 0 or g.n_points == 0:
        return Neighbors(
            idx=torch.full((n, kk), -1, dtype=torch.int64, device=q.device),
            dist=torch.full((n, kk), math.inf, dtype=q.dtype, device=q.device),
            counts=torch.zeros((n,), dtype=torch.int64, device=q.device),
        )
    idx, dist, counts = knn_query(q, g.tables, stencil(g, r), cell_size=g.cell_size, radius=r, k=kk)
    return Neighbors(idx=idx, dist=dist, counts=counts)


def any_within(grid: HashGrid, queries: torch.Tensor, radius: float) -> torch.Tensor:
    """``[n_queries]`` bool: whether any point of the grid lies within ``radius`` (inclusive)."""
    from ..kernels.neighbors import any_within as _any_within

    g = _check_single(_check_grid(grid))
    r = _check_radius(radius, g)
    q = _check_queries("queries", queries, g)
    if q.shape[0] == 0 or g.n_points == 0:
        return torch.zeros((q.shape[0],), dtype=torch.bool, device=q.device)
    out = _any_within(q, g.tables, stencil(g, r), cell_size=g.cell_size, radius=r)
    return out.bool()


def first_within(grid: HashGrid, samples: torch.Tensor, radius: float, cap: int) -> torch.Tensor:
    """``[n_rays, n]`` bool: ``any_within`` of the samples ``[n_rays, n, 3]`` of each ray, kept
    only for the first ``cap`` samples of the ray that pass (the later ones are False and are
    never tested): ``m = any_within(...); m & (cumsum(m, 1) <= cap)``, in one pass that stops
    each ray at its ``cap``-th hit."""
    from ..kernels.neighbors import any_within_capped

    g = _check_single(_check_grid(grid))
    r = _check_radius(radius, g)
    cap = _checks.positive_int("cap", cap)
    x = _checks.tensor("samples", samples, ndim=3, last=3, shape_doc="[n_rays, n, 3]")
    q = _check_queries("samples", x.reshape(-1, 3), g).reshape(x.shape)
    if q.shape[0] * q.shape[1] == 0 or g.n_points == 0:
        return torch.zeros(q.shape[:2], dtype=torch.bool, device=q.device)
    out = any_within_capped(
        q.contiguous(), g.tables, stencil(g, r), cell_size=g.cell_size, radius=r, cap=cap
    )
    return out.bool()


def build_batched_grid(
    points: torch.Tensor,
    cell_size: float,
    lengths: torch.Tensor | None = None,
    layout: str = "auto",
) -> HashGrid:
    """One grid over a batch of clouds ``points [batch, max_points, 3]`` (padded; cloud b's
    points are ``points[b, :lengths[b]]``, pytorch3d's ``lengths`` convention, default all),
    for :func:`radius_knn_batched`: one build and one query launch serve every cloud (the
    views or environments of a decision), each query seeing its own cloud only.

    Example:
        >>> grid = build_batched_grid(torch.rand(4, 500, 3), 0.1, torch.tensor([500, 20, 0, 7]))
    """
    x = _checks.tensor("points", points, ndim=3, last=3, shape_doc="[batch, max_points, 3]")
    cell = _checks.positive_float("cell_size", cell_size)
    n_b, n_p = x.shape[0], x.shape[1]
    lens = _check_lengths("lengths", lengths, n_b, n_p, x.device)
    valid = torch.arange(n_p, device=x.device)[None, :] < lens[:, None]
    packed = x.detach()[valid].contiguous()
    batch = torch.repeat_interleave(
        torch.arange(n_b, dtype=torch.int32, device=x.device), lens
    ).contiguous()
    return _build(packed, cell, layout, batch, max(n_b, 1), lens)


def _check_lengths(
    name: str, lengths: object, batch: int, maximum: int, device: torch.device
) -> torch.Tensor:
    if lengths is None:
        return torch.full((batch,), maximum, dtype=torch.int64, device=device)
    if not isinstance(lengths, torch.Tensor) or lengths.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"{name}: expected an int32 or int64 tensor [{batch}], got {lengths!r}")
    if lengths.shape != (batch,):
        raise ValueError(f"{name}: expected shape [{batch}], got {list(lengths.shape)}")
    lens = lengths.to(device=device, dtype=torch.int64)
    if batch and (int(lens.min()) < 0 or int(lens.max()) > maximum):
        raise ValueError(
            f"{name}: expected values in [0, {maximum}], got {lens.min()} .. {lens.max()}"
        )
    return lens


def radius_knn_batched(
    grid: HashGrid,
    queries: torch.Tensor,
    k: int,
    radius: float,
    lengths: torch.Tensor | None = None,
) -> Neighbors:
    """:func:`radius_knn` of every cloud of a batched grid in one launch.

    Args:
        grid: from :func:`build_batched_grid` over ``batch`` clouds.
        queries: ``[batch, max_queries, 3]``, cloud b's queries ``queries[b, :lengths[b]]``.
        k, radius: as :func:`radius_knn`.
        lengths: ``[batch]`` valid queries per cloud (default all).

    Returns:
        :class:`Neighbors` with ``idx`` / ``dist`` ``[batch, max_queries, k]`` (indices into
        the query's own cloud, ``points[b]``) and ``counts`` ``[batch, max_queries]``; exactly
        ``radius_knn(build_hash_grid(points[b, :n_b]), queries[b, :m_b], k, radius)`` for
        each b; padding queries get -1 / inf / 0.
    """
    from ..kernels.neighbors import knn_query_batched

    g = _check_grid(grid)
    if g.lengths is None:
        raise ValueError("grid: expected a batched grid from build_batched_grid")
    kk = _checks.positive_int("k", k, maximum=MAX_K)
    r = _check_radius(radius, g)
    x = _checks.tensor("queries", queries, ndim=3, last=3, shape_doc="[batch, max_queries, 3]")
    n_b, n_q = x.shape[0], x.shape[1]
    if n_b != g.lengths.shape[0]:
        raise ValueError(
            f"queries: expected {g.lengths.shape[0]} clouds (the grid's batch), got {n_b}"
        )
    qlens = _check_lengths("lengths", lengths, n_b, n_q, x.device)
    valid = torch.arange(n_q, device=x.device)[None, :] < qlens[:, None]
    packed = _check_queries("queries", x[valid], g)
    idx = torch.full((n_b, n_q, kk), -1, dtype=torch.int64, device=x.device)
    dist = torch.full((n_b, n_q, kk), math.inf, dtype=x.dtype, device=x.device)
    counts = torch.zeros((n_b, n_q), dtype=torch.int64, device=x.device)
    if packed.shape[0] == 0 or g.n_points == 0:
        return Neighbors(idx=idx, dist=dist, counts=counts)
    qbatch = torch.repeat_interleave(
        torch.arange(n_b, dtype=torch.int32, device=x.device), qlens
    ).contiguous()
    i, d, c = knn_query_batched(
        packed, qbatch, g.tables, stencil(g, r), cell_size=g.cell_size, radius=r, k=kk
    )
    idx[valid], dist[valid], counts[valid] = i, d, c
    return Neighbors(idx=idx, dist=dist, counts=counts)
