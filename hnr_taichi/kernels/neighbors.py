"""Neighbour-grid kernels (private).

A grid maps each integer cell (ix, iy, iz) of edge ``cell_size`` to a *slot*. Two layouts:

- dense: the cells of the cloud's bounding box padded by one cell on each side, in row-major
  order, ``slot = ((ix - ox) * ny + (iy - oy)) * nz + (iz - oz)``; every cell has its own slot,
  and a cell outside the box maps to the sentinel slot ``nx * ny * nz``, which is empty. Used
  when the box has at most ``max(8 n, 65,536)`` cells.
- hash: ``((ix * P1) ^ (iy * P2) ^ (iz * P3)) & (table_size - 1)`` in 64-bit two's complement
  arithmetic, identical in torch and in the kernels; cells may share a slot. The fallback for
  sparse clouds in large boxes.

Both share one table format: per slot a point range (points sorted by slot, then by Morton code
inside the cell), a bounding box and a neighbour-occupancy mask; per chunk of at most ``CHUNK``
consecutive points a bounding box. The tables are packed into one float buffer (boxes) and one
int32 buffer (ranges, masks, the sort order), so that a query kernel takes few arguments: a
launch costs about 40 us per tensor argument on the CPU backend.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti
import torch

from ._runtime import ensure_init

P1 = 73856093
P2 = 19349663
P3 = 83492791
P4 = 50331653  # the batch's term (0 for an unbatched grid, whose hash is the three-term one)

TILE = 64  # queries walked in order by one thread: each starts from its predecessor's result

_TI_DTYPES = {torch.float32: ti.f32, torch.float64: ti.f64}
_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


def hash_cells(cells: torch.Tensor, table_size: int) -> torch.Tensor:
    """Hash integer cells ``[n, 3]`` (int64) into slots ``[n]`` (int64) of a power-of-two table."""
    h = (cells[:, 0] * P1) ^ (cells[:, 1] * P2) ^ (cells[:, 2] * P3)
    return h & (table_size - 1)


@dataclass(frozen=True)
class Layout:
    """Where cells go: ``dense`` with the padded box's first cell ``origin`` and its ``dims``
    (one such box per batch, batch b's at slots ``b * prod(dims) ..``), or hashed into
    ``table_size`` (a power of two) slots. ``table_size`` counts the real slots; the tables
    have one more, the empty sentinel."""

    dense: bool
    origin: tuple[int, int, int]
    dims: tuple[int, int, int]
    table_size: int
    batches: int = 1

    def scalars(self) -> tuple[int, ...]:
        """The kernels' geometry arguments: hash mask, origin, dims, dense flag, batches."""
        mask = 0 if self.dense else self.table_size - 1
        return (mask, *self.origin, *self.dims, int(self.dense), self.batches)

    def slots(self, cells: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        """Slots ``[n]`` (int64) of integer cells ``[n, 3]`` (of batch ``batch [n]``, default
        0), as the kernels compute them."""
        b = torch.zeros_like(cells[:, 0]) if batch is None else batch.to(torch.int64)
        if not self.dense:
            return hash_cells(cells, self.table_size) ^ ((b * P4) & (self.table_size - 1))
        local = cells - torch.tensor(self.origin, dtype=torch.int64, device=cells.device)
        dims = torch.tensor(self.dims, dtype=torch.int64, device=cells.device)
        inside = ((local >= 0) & (local < dims)).all(1)
        flat = (local[:, 0] * dims[1] + local[:, 1]) * dims[2] + local[:, 2]
        flat = flat + b * int(dims.prod())
        return torch.where(inside, flat, torch.full_like(flat, self.table_size))


@ti.func
def _hash(ix: ti.i64, iy: ti.i64, iz: ti.i64, mask: ti.i64) -> ti.i64:
    return ((ix * P1) ^ (iy * P2) ^ (iz * P3)) & mask


@ti.func
def _slot(ix: ti.i64, iy: ti.i64, iz: ti.i64, b: ti.i64, geo: ti.template()) -> ti.i64:
    """The slot of cell (ix, iy, iz) of batch b; ``geo`` = (mask, ox, oy, oz, nx, ny, nz,
    dense, batches)."""
    s = ti.cast(0, ti.i64)
    if geo[7] != 0:
        lx = ix - geo[1]
        ly = iy - geo[2]
        lz = iz - geo[3]
        box = geo[4] * geo[5] * geo[6]
        s = box * geo[8]  # the empty sentinel
        if lx >= 0 and lx < geo[4] and ly >= 0 and ly < geo[5] and lz >= 0 and lz < geo[6]:
            s = b * box + (lx * geo[5] + ly) * geo[6] + lz
    else:
        s = _hash(ix, iy, iz, geo[0]) ^ ((b * P4) & geo[0])
    return s


@functools.cache
def _gap_funcs(dtype: torch.dtype):
    """The two lower-bound ti.funcs shared by the query kernels, typed by ``dtype``."""
    dt = _TI_DTYPES[dtype]

    @ti.func
    def _box_gap2(boxes: ti.template(), lo: ti.i32, hi: ti.i32, px: dt, py: dt, pz: dt) -> dt:
        # exact lower bound on the computed distance of any point inside the box at boxes[lo..]
        # and boxes[hi..]: rounding is monotonic, so it never exceeds a contained point's
        # dx*dx + dy*dy + dz*dz
        gx = ti.max(boxes[lo] - px, px - boxes[hi], 0.0)
        gy = ti.max(boxes[lo + 1] - py, py - boxes[hi + 1], 0.0)
        gz = ti.max(boxes[lo + 2] - pz, pz - boxes[hi + 2], 0.0)
        return gx * gx + gy * gy + gz * gz

    @ti.func
    def _axis_gap(s: ti.i32, o: dt, cell: dt, tol: dt) -> dt:
        # distance along one axis from a query at offset o in its cell to the cell s cells
        # away, shrunk by tol (a conservative lower bound)
        above = ti.cast(s, dt) * cell - o
        below = o - ti.cast(s + 1, dt) * cell
        g = ti.select(s > 0, above, ti.select(s < 0, below, ti.cast(0.0, dt)))
        return ti.max(g - tol, 0.0)

    @ti.func
    def _cell_gap2(
        sx: ti.i32, sy: ti.i32, sz: ti.i32, ox: dt, oy: dt, oz: dt, cell: dt, tol: dt
    ) -> dt:
        gx = _axis_gap(sx, ox, cell, tol)
        gy = _axis_gap(sy, oy, cell, tol)
        gz = _axis_gap(sz, oz, cell, tol)
        return gx * gx + gy * gy + gz * gz

    @ti.func
    def _cell_chunks(
        s: ti.i32,
        stencil: ti.template(),
        cell: ti.template(),
        b: ti.i64,
        geo: ti.template(),
        offset: ti.template(),
        p: ti.template(),
        cell_size: dt,
        lim: dt,
        ftab: ti.template(),
        itab: ti.template(),
        o_chi: ti.i32,
    ):
        """The chunk range ``[c0, c1)`` of the stencil cell ``s`` of a query at ``p`` (in the
        cell ``cell``, at ``offset`` = (ox, oy, oz, tol) inside it); empty when the cell or its
        points' box is farther than ``lim``."""
        sx = stencil[s, 0]
        sy = stencil[s, 1]
        sz = stencil[s, 2]
        glb = _cell_gap2(sx, sy, sz, offset[0], offset[1], offset[2], cell_size, offset[3])
        c0 = 0
        c1 = 0
        if glb <= lim:
            slot = ti.cast(_slot(cell[0] + sx, cell[1] + sy, cell[2] + sz, b, geo), ti.i32)
            c0 = itab[slot]
            c1 = itab[slot + 1]
            if c1 > c0:
                if _box_gap2(ftab, 3 * slot, o_chi + 3 * slot, p[0], p[1], p[2]) > lim:
                    c1 = c0
        return ti.Vector([c0, c1])

    @ti.func
    def _query_cell(px: dt, py: dt, pz: dt, cell_size: dt):
        """The query's cell, and its offset inside it with the rounding tolerance of
        point-to-cell assignment (ox, oy, oz, tol): a memory-free bound on each stencil cell."""
        fx = ti.floor(px / cell_size)
        fy = ti.floor(py / cell_size)
        fz = ti.floor(pz / cell_size)
        tol = ti.cast(1e-6, dt) * (ti.abs(px) + ti.abs(py) + ti.abs(pz) + cell_size)
        cell = ti.Vector([ti.cast(fx, ti.i64), ti.cast(fy, ti.i64), ti.cast(fz, ti.i64)])
        offset = ti.Vector([px - fx * cell_size, py - fy * cell_size, pz - fz * cell_size, tol])
        return cell, offset

    return _box_gap2, _cell_chunks, _query_cell


@ti.func
def _next_offset(nmask: ti.i32, s: ti.i32, use_mask: ti.i32, n_st: ti.i32):
    """The stencil walk's next step, (nmask, s, done): with the 27-cell stencil only the
    neighbours flagged as occupied, by the set bits of the cell's mask (lowest = nearest
    offset first); with a larger one every offset in turn."""
    done = 0
    if use_mask:
        if nmask == 0:
            done = 1
        else:
            low = nmask & (-nmask)
            s = 31 - ti.math.clz(low)
            nmask = nmask ^ low
    else:
        s += 1
        if s >= n_st:
            done = 1
    return ti.Vector([nmask, s, done])


@functools.cache
def _knn_kernel(dtype: torch.dtype, k: int):
    """Kernel factory: exact k nearest within radius, sorted by (distance, index).

    Queries are taken in tiles of ``TILE`` consecutive queries, walked in order by one thread;
    each query's search bound starts at the farthest of its predecessor's k neighbours measured
    from it (k real points lie within that bound, so every point of the result does too), which
    prunes most cells and chunks from the start where consecutive queries are near each other
    (samples along a ray). The result does not depend on the bound, only the work does.
    """
    ensure_init()
    dt = _TI_DTYPES[dtype]
    _box_gap2, _cell_chunks, _query_cell = _gap_funcs(dtype)

    @ti.func
    def _better(d: dt, i: ti.i32, d2: dt, i2: ti.i32) -> ti.i32:
        return (d < d2) or (d == d2 and i < i2)

    @ti.kernel
    def _radius_knn_fwd(
        queries: ti.types.ndarray(dtype=dt, ndim=2),
        points: ti.types.ndarray(dtype=dt, ndim=2),
        ftab: ti.types.ndarray(dtype=dt, ndim=1),
        itab: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        qbatch: ti.types.ndarray(dtype=ti.i32, ndim=1),
        mask: ti.i64,
        ox: ti.i64,
        oy: ti.i64,
        oz: ti.i64,
        nx: ti.i64,
        ny: ti.i64,
        nz: ti.i64,
        dense: ti.i64,
        batches: ti.i64,
        batched: ti.i32,
        cell_size: dt,
        r2: dt,
        out_idx: ti.types.ndarray(dtype=ti.i64, ndim=2),
        out_dist2: ti.types.ndarray(dtype=dt, ndim=2),
        out_count: ti.types.ndarray(dtype=ti.i64, ndim=1),
    ):
        geo = ti.Vector([mask, ox, oy, oz, nx, ny, nz, dense, batches], dt=ti.i64)
        inf = ti.cast(ti.math.inf, dt)
        # offsets into the packed tables (see build_tables)
        o_chi = offsets[0]
        o_klo = offsets[1]
        o_khi = offsets[2]
        o_co = offsets[3]
        o_nm = offsets[4]
        o_ord = offsets[5]
        o_ps = offsets[6]
        o_pb = offsets[7]
        n = queries.shape[0]
        n_st = stencil.shape[0]
        use_mask = n_st == 27
        for tile in range((n + TILE - 1) // TILE):
            seed = ti.Vector([-1] * k, dt=ti.i32)  # sorted positions of the previous result
            prev_b = 0
            for q in range(tile * TILE, ti.min(tile * TILE + TILE, n)):
                px = queries[q, 0]
                py = queries[q, 1]
                pz = queries[q, 2]
                b = 0  # the query's batch: its cloud's cells and points only
                if batched != 0:
                    b = qbatch[q]
                if b != prev_b:  # another cloud's points bound nothing
                    seed = ti.Vector([-1] * k, dt=ti.i32)
                    prev_b = b
                # the search bound: the radius, or the farthest of the k seeds if closer
                bound = r2
                far = ti.cast(0.0, dt)
                full = 1
                for m in ti.static(range(k)):
                    j = seed[m]
                    if j < 0:
                        full = 0
                    else:
                        dx = points[j, 0] - px
                        dy = points[j, 1] - py
                        dz = points[j, 2] - pz
                        far = ti.max(far, dx * dx + dy * dy + dz * dz)
                if full == 1 and far < bound:
                    bound = far
                p = ti.Vector([px, py, pz])
                cell, offset = _query_cell(px, py, pz, cell_size)
                nmask = 0
                if use_mask:
                    nmask = itab[o_nm + ti.cast(_slot(cell[0], cell[1], cell[2], b, geo), ti.i32)]
                bd = ti.Vector([inf] * k, dt=dt)
                bi = ti.Vector([-1] * k, dt=ti.i32)
                bj = ti.Vector([-1] * k, dt=ti.i32)
                s = -1
                while True:
                    step = _next_offset(nmask, s, use_mask, n_st)
                    nmask = step[0]
                    s = step[1]
                    if step[2] == 1:
                        break
                    lim = ti.min(bound, bd[k - 1])
                    rng = _cell_chunks(
                        s, stencil, cell, b, geo, offset, p, cell_size, lim, ftab, itab, o_chi
                    )
                    for c in range(rng[0], rng[1]):
                        lim = ti.min(bound, bd[k - 1])
                        if _box_gap2(ftab, o_klo + 3 * c, o_khi + 3 * c, px, py, pz) <= lim:
                            for j in range(itab[o_co + c], itab[o_co + c + 1]):
                                dx = points[j, 0] - px
                                dy = points[j, 1] - py
                                dz = points[j, 2] - pz
                                d = dx * dx + dy * dy + dz * dz
                                if batched != 0 and dense == 0:
                                    if itab[o_pb + j] != b:  # a colliding cloud's point
                                        d = inf
                                if d <= bound:
                                    i = itab[o_ord + j]
                                    if _better(d, i, bd[k - 1], bi[k - 1]):
                                        # a hash collision can bring a cell twice
                                        dup = 0
                                        if dense == 0:
                                            for m in ti.static(range(k)):
                                                if bi[m] == i:
                                                    dup = 1
                                        if dup == 0:
                                            bd[k - 1] = d
                                            bi[k - 1] = i
                                            bj[k - 1] = j
                                            for m in ti.static(range(k - 1, 0, -1)):
                                                if _better(bd[m], bi[m], bd[m - 1], bi[m - 1]):
                                                    td = bd[m]
                                                    bd[m] = bd[m - 1]
                                                    bd[m - 1] = td
                                                    t_i = bi[m]
                                                    bi[m] = bi[m - 1]
                                                    bi[m - 1] = t_i
                                                    t_j = bj[m]
                                                    bj[m] = bj[m - 1]
                                                    bj[m - 1] = t_j
                count = 0
                base = 0  # indices into the query's own cloud
                if batched != 0:
                    base = itab[o_ps + b]
                for m in ti.static(range(k)):
                    if bi[m] >= 0:
                        count += 1
                        out_idx[q, m] = ti.cast(bi[m] - base, ti.i64)
                        out_dist2[q, m] = bd[m]
                    else:  # 0, not inf: torch's sqrt is slow on inf (the caller fills them)
                        out_idx[q, m] = -1
                        out_dist2[q, m] = 0.0
                out_count[q] = count
                seed = bj

    return _radius_knn_fwd


@functools.cache
def _occupied_kernel(dtype: torch.dtype):
    """Kernel factory: ``(per_query, per_ray)``. ``per_query``: for each query, 1 if some point
    lies within the radius, else 0. ``per_ray``: the same test on the ``[n_rays, n]`` samples
    of each ray, front to back, stopping after the first ``cap`` hits of the ray (the
    samples after them are left 0): what a capped ``sample_rays`` keeps, without testing the
    samples it would drop."""
    ensure_init()
    dt = _TI_DTYPES[dtype]
    _box_gap2, _cell_chunks, _query_cell = _gap_funcs(dtype)

    @ti.func
    def _occupied(
        px: dt,
        py: dt,
        pz: dt,
        points: ti.template(),
        ftab: ti.template(),
        itab: ti.template(),
        stencil: ti.template(),
        offsets: ti.template(),
        geo: ti.template(),
        cell_size: dt,
        r2: dt,
    ) -> ti.i32:
        o_chi = offsets[0]
        o_klo = offsets[1]
        o_khi = offsets[2]
        o_co = offsets[3]
        o_nm = offsets[4]
        p = ti.Vector([px, py, pz])
        cell, offset = _query_cell(px, py, pz, cell_size)
        n_st = stencil.shape[0]
        use_mask = n_st == 27
        nmask = 0
        if use_mask:
            nmask = itab[o_nm + ti.cast(_slot(cell[0], cell[1], cell[2], 0, geo), ti.i32)]
        found = 0
        s = -1
        while True:
            step = _next_offset(nmask, s, use_mask, n_st)
            nmask = step[0]
            s = step[1]
            if step[2] == 1:
                break
            rng = _cell_chunks(
                s, stencil, cell, 0, geo, offset, p, cell_size, r2, ftab, itab, o_chi
            )
            for c in range(rng[0], rng[1]):
                if _box_gap2(ftab, o_klo + 3 * c, o_khi + 3 * c, px, py, pz) <= r2:
                    for j in range(itab[o_co + c], itab[o_co + c + 1]):
                        dx = points[j, 0] - px
                        dy = points[j, 1] - py
                        dz = points[j, 2] - pz
                        if dx * dx + dy * dy + dz * dz <= r2:
                            found = 1
                            break
                if found == 1:
                    break
            if found == 1:
                break
        return found

    @ti.kernel
    def _per_query(
        queries: ti.types.ndarray(dtype=dt, ndim=2),
        points: ti.types.ndarray(dtype=dt, ndim=2),
        ftab: ti.types.ndarray(dtype=dt, ndim=1),
        itab: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        mask: ti.i64,
        ox: ti.i64,
        oy: ti.i64,
        oz: ti.i64,
        nx: ti.i64,
        ny: ti.i64,
        nz: ti.i64,
        dense: ti.i64,
        batches: ti.i64,
        cell_size: dt,
        r2: dt,
        out: ti.types.ndarray(dtype=ti.u8, ndim=1),
    ):
        geo = ti.Vector([mask, ox, oy, oz, nx, ny, nz, dense, batches], dt=ti.i64)
        for q in range(queries.shape[0]):
            found = _occupied(
                queries[q, 0],
                queries[q, 1],
                queries[q, 2],
                points,
                ftab,
                itab,
                stencil,
                offsets,
                geo,
                cell_size,
                r2,
            )
            out[q] = ti.cast(found, ti.u8)

    @ti.kernel
    def _per_ray(
        samples: ti.types.ndarray(dtype=dt, ndim=3),
        points: ti.types.ndarray(dtype=dt, ndim=2),
        ftab: ti.types.ndarray(dtype=dt, ndim=1),
        itab: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        mask: ti.i64,
        ox: ti.i64,
        oy: ti.i64,
        oz: ti.i64,
        nx: ti.i64,
        ny: ti.i64,
        nz: ti.i64,
        dense: ti.i64,
        batches: ti.i64,
        cell_size: dt,
        r2: dt,
        cap: ti.i32,
        out: ti.types.ndarray(dtype=ti.u8, ndim=2),
    ):
        geo = ti.Vector([mask, ox, oy, oz, nx, ny, nz, dense, batches], dt=ti.i64)
        for ray in range(samples.shape[0]):
            hits = 0
            for i in range(samples.shape[1]):
                found = 0
                if hits < cap:
                    found = _occupied(
                        samples[ray, i, 0],
                        samples[ray, i, 1],
                        samples[ray, i, 2],
                        points,
                        ftab,
                        itab,
                        stencil,
                        offsets,
                        geo,
                        cell_size,
                        r2,
                    )
                hits += found
                out[ray, i] = ti.cast(found, ti.u8)

    return _per_query, _per_ray


def knn_query(queries, tables, stencil, *, cell_size, radius, k):
    """Run the k-nearest kernel; returns (idx int64, distances, counts): the squared distances
    come back from the kernel with 0 for missing entries, and their square roots are taken in
    torch (IEEE sqrt: the reference's bits; Taichi's differs in the last place)."""
    n = queries.shape[0]
    dev = queries.device
    out_idx = torch.empty((n, k), dtype=torch.int64, device=dev)
    out_dist2 = torch.empty((n, k), dtype=queries.dtype, device=dev)
    out_count = torch.empty((n,), dtype=torch.int64, device=dev)
    _knn_kernel(queries.dtype, k)(
        queries,
        *tables.arrays(),
        stencil,
        tables.offsets,
        _no_batch(dev),
        *tables.layout.scalars(),
        0,
        cell_size,
        radius * radius,
        out_idx,
        out_dist2,
        out_count,
    )
    dist = out_dist2.sqrt_().masked_fill_(out_idx < 0, math.inf)
    return out_idx, dist, out_count


def knn_query_batched(queries, query_batch, tables, stencil, *, cell_size, radius, k):
    """:func:`knn_query` of a batched grid: query q searches the cloud ``query_batch[q]``
    (int32) only; indices are into that cloud."""
    n = queries.shape[0]
    dev = queries.device
    out_idx = torch.empty((n, k), dtype=torch.int64, device=dev)
    out_dist2 = torch.empty((n, k), dtype=queries.dtype, device=dev)
    out_count = torch.empty((n,), dtype=torch.int64, device=dev)
    _knn_kernel(queries.dtype, k)(
        queries,
        *tables.arrays(),
        stencil,
        tables.offsets,
        query_batch,
        *tables.layout.scalars(),
        1,
        cell_size,
        radius * radius,
        out_idx,
        out_dist2,
        out_count,
    )
    dist = out_dist2.sqrt_().masked_fill_(out_idx < 0, math.inf)
    return out_idx, dist, out_count


def any_within(queries, tables, stencil, *, cell_size, radius):
    """``[n_queries]`` uint8 mask: 1 where some point lies within ``radius`` of the query."""
    out = torch.empty((queries.shape[0],), dtype=torch.uint8, device=queries.device)
    _occupied_kernel(queries.dtype)[0](
        queries,
        *tables.arrays(),
        stencil,
        tables.offsets,
        *tables.layout.scalars(),
        cell_size,
        radius * radius,
        out,
    )
    return out


def any_within_capped(samples, tables, stencil, *, cell_size, radius, cap):
    """``[n_rays, n]`` uint8 mask of the samples ``[n_rays, n, 3]`` that have a point within
    ``radius``, keeping only the first ``cap`` such samples of each ray (the rest 0)."""
    out = torch.empty(samples.shape[:2], dtype=torch.uint8, device=samples.device)
    _occupied_kernel(samples.dtype)[1](
        samples,
        *tables.arrays(),
        stencil,
        tables.offsets,
        *tables.layout.scalars(),
        cell_size,
        radius * radius,
        cap,
        out,
    )
    return out


@functools.cache
def _build_kernels(dtype: torch.dtype):
    """Kernels that build the tables: hash sizing, cell keys, then everything else."""
    ensure_init()
    dt = _TI_DTYPES[dtype]

    @ti.func
    def _cell_of(points: ti.template(), i: ti.i32, cell_size: dt):
        return ti.Vector(
            [
                ti.cast(ti.floor(points[i, 0] / cell_size), ti.i64),
                ti.cast(ti.floor(points[i, 1] / cell_size), ti.i64),
                ti.cast(ti.floor(points[i, 2] / cell_size), ti.i64),
            ]
        )

    @ti.func
    def _batch_of(pbatch: ti.template(), batched: ti.i32, i: ti.i32) -> ti.i64:
        b = ti.cast(0, ti.i64)
        if batched != 0:
            b = ti.cast(pbatch[i], ti.i64)
        return b

    @ti.kernel
    def _mark_cells(
        points: ti.types.ndarray(dtype=dt, ndim=2),
        pbatch: ti.types.ndarray(dtype=ti.i32, ndim=1),
        batched: ti.i32,
        cell_size: dt,
        mask: ti.i64,
        flags: ti.types.ndarray(dtype=ti.u8, ndim=1),
    ):
        for i in range(points.shape[0]):
            c = _cell_of(points, i, cell_size)
            b = _batch_of(pbatch, batched, i)
            flags[_hash(c[0], c[1], c[2], mask) ^ ((b * P4) & mask)] = ti.u8(1)

    @ti.kernel
    def _cell_keys(
        points: ti.types.ndarray(dtype=dt, ndim=2),
        pbatch: ti.types.ndarray(dtype=ti.i32, ndim=1),
        batched: ti.i32,
        cell_size: dt,
        mask: ti.i64,
        ox: ti.i64,
        oy: ti.i64,
        oz: ti.i64,
        nx: ti.i64,
        ny: ti.i64,
        nz: ti.i64,
        dense: ti.i64,
        batches: ti.i64,
        keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
    ):
        # key = slot * 512 + Morton code of the point's cell in an 8^3 sub-grid of its cell
        geo = ti.Vector([mask, ox, oy, oz, nx, ny, nz, dense, batches], dt=ti.i64)
        for i in range(points.shape[0]):
            c = _cell_of(points, i, cell_size)
            code = ti.cast(0, ti.i64)
            for a in ti.static(range(3)):
                f = points[i, a] / cell_size - ti.cast(c[a], dt)
                sub = ti.min(ti.max(ti.cast(f * 8.0, ti.i64), 0), 7)
                for bit in ti.static(range(3)):
                    code |= ((sub >> bit) & 1) << (3 * bit + a)
            b = _batch_of(pbatch, batched, i)
            keys[i] = _slot(c[0], c[1], c[2], b, geo) * 512 + code

    @ti.kernel
    def _tables(
        points: ti.types.ndarray(dtype=dt, ndim=2),
        pbatch: ti.types.ndarray(dtype=ti.i32, ndim=1),
        batched: ti.i32,
        keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
        order: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_size: dt,
        mask: ti.i64,
        ox: ti.i64,
        oy: ti.i64,
        oz: ti.i64,
        nx: ti.i64,
        ny: ti.i64,
        nz: ti.i64,
        dense: ti.i64,
        batches: ti.i64,
        chunk_size: ti.i32,
        sorted_points: ti.types.ndarray(dtype=dt, ndim=2),
        ftab: ti.types.ndarray(dtype=dt, ndim=1),
        itab: ti.types.ndarray(dtype=ti.i32, ndim=1),
    ):
        geo = ti.Vector([mask, ox, oy, oz, nx, ny, nz, dense, batches], dt=ti.i64)
        o_chi = offsets[0]
        o_klo = offsets[1]
        o_khi = offsets[2]
        o_co = offsets[3]
        o_nm = offsets[4]
        o_ord = offsets[5]
        o_pb = offsets[7]
        n = order.shape[0]
        n_slots = cell_start.shape[0]
        n_chunks = offsets[4] - offsets[3] - 1
        inf = ti.cast(ti.math.inf, dt)
        for j in range(n):  # the points in slot order, their original indices and batches
            i = order[j]
            for a in ti.static(range(3)):
                sorted_points[j, a] = points[i, a]
            itab[o_ord + j] = i
            if batched != 0:
                itab[o_pb + j] = pbatch[i]
        # chunk ranges and occupancy masks; "or" is order-independent, so the (rare: once per
        # cell) atomics are deterministic
        for j in range(n):
            slot = ti.cast(keys[j] >> 9, ti.i32)
            pos = j - cell_start[slot]
            if pos % chunk_size == 0:
                itab[o_co + itab[slot] + pos // chunk_size] = j
            if dense == 0:
                c = _cell_of(sorted_points, j, cell_size)
                b = _batch_of(pbatch, batched, order[j])
                first = pos == 0
                if not first:  # a new (cell, batch) run: colliding ones may interleave in a slot
                    p = _cell_of(sorted_points, j - 1, cell_size)
                    pb = _batch_of(pbatch, batched, order[j - 1])
                    first = p[0] != c[0] or p[1] != c[1] or p[2] != c[2] or pb != b
                if first:
                    # the cell c - offset sees an occupied neighbour at stencil offset s
                    for s in range(27):
                        q = _slot(
                            c[0] - stencil[s, 0],
                            c[1] - stencil[s, 1],
                            c[2] - stencil[s, 2],
                            b,
                            geo,
                        )
                        ti.atomic_or(itab[o_nm + ti.cast(q, ti.i32)], 1 << s)
        # dense: the same masks gathered, one thread per slot and no atomics: bit s of a
        # cell's mask is set when the cell at stencil offset s is occupied (a cell is one slot;
        # every point's cell lies inside the padded box, so the sentinel's mask stays 0; a real
        # slot's points end where the next slot's begin, the sentinel is last). A top-level
        # loop (empty for the hash layout), so that it runs in parallel.
        box = nx * ny * nz
        for q in range((n_slots - 1) * ti.cast(dense != 0, ti.i32)):
            r = ti.cast(q, ti.i64) % box
            lx = r // (ny * nz)
            ly = (r // nz) % ny
            lz = r % nz
            bits = 0
            for s in ti.static(range(27)):
                jx = lx + stencil[s, 0]
                jy = ly + stencil[s, 1]
                jz = lz + stencil[s, 2]
                if jx >= 0 and jx < nx and jy >= 0 and jy < ny and jz >= 0 and jz < nz:
                    o = ti.cast(ti.cast(q, ti.i64) - r + (jx * ny + jy) * nz + jz, ti.i32)
                    if cell_start[o + 1] > cell_start[o]:  # occupied: a slot with points
                        bits |= 1 << s
            itab[o_nm + q] = bits
        itab[o_co + n_chunks] = n
        # bounding boxes by plain reductions (one thread per chunk, then per slot): no atomics
        for c in range(n_chunks):
            for a in ti.static(range(3)):
                lo = inf
                hi = -inf
                for j in range(itab[o_co + c], itab[o_co + c + 1]):
                    lo = ti.min(lo, sorted_points[j, a])
                    hi = ti.max(hi, sorted_points[j, a])
                ftab[o_klo + 3 * c + a] = lo
                ftab[o_khi + 3 * c + a] = hi
        for s in range(n_slots):
            for a in ti.static(range(3)):
                lo = inf
                hi = -inf
                for c in range(itab[s], itab[s + 1]):
                    lo = ti.min(lo, ftab[o_klo + 3 * c + a])
                    hi = ti.max(hi, ftab[o_khi + 3 * c + a])
                ftab[3 * s + a] = lo
                ftab[o_chi + 3 * s + a] = hi

    return _mark_cells, _cell_keys, _tables


@functools.cache
def _sort_kernel():
    """The build's sort: the points ordered by key (slot * 512 + Morton code), ties by index,
    i.e. ``torch.argsort(keys, stable=True)``, as two stable counting sorts (by code, then by
    slot) that move (key, index) pairs, so each pass reads its input in order and only its
    writes scatter; plus each slot's count and first position. Serial loops: linear in the
    points and slots, and on 1M points faster than a comparison sort on two threads."""
    ensure_init()

    @ti.kernel
    def _counting_sort(
        keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
        code_tab: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cursor: ti.types.ndarray(dtype=ti.i32, ndim=1),
        tmp_keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
        tmp_index: ti.types.ndarray(dtype=ti.i32, ndim=1),
        sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
        order: ti.types.ndarray(dtype=ti.i32, ndim=1),
    ):
        n = keys.shape[0]
        n_slots = cell_count.shape[0]
        for c in range(1024):  # code_tab: counts of the 512 codes, then their cursors
            code_tab[c] = 0
        for s in range(n_slots):
            cell_count[s] = 0
        ti.loop_config(serialize=True)
        for i in range(n):
            key = keys[i]
            code_tab[ti.cast(key & 511, ti.i32)] += 1
            cell_count[ti.cast(key >> 9, ti.i32)] += 1
        ti.loop_config(serialize=True)
        for c in range(512):
            if c == 0:
                code_tab[512] = 0
            else:
                code_tab[512 + c] = code_tab[511 + c] + code_tab[c - 1]
        ti.loop_config(serialize=True)
        for s in range(n_slots):
            if s == 0:
                cell_start[0] = 0
            else:
                cell_start[s] = cell_start[s - 1] + cell_count[s - 1]
            cursor[s] = cell_start[s]
        ti.loop_config(serialize=True)
        for i in range(n):  # stable by code
            key = keys[i]
            c = 512 + ti.cast(key & 511, ti.i32)
            tmp_keys[code_tab[c]] = key
            tmp_index[code_tab[c]] = i
            code_tab[c] += 1
        ti.loop_config(serialize=True)
        for j in range(n):  # then stable by slot
            key = tmp_keys[j]
            s = ti.cast(key >> 9, ti.i32)
            sorted_keys[cursor[s]] = key
            order[cursor[s]] = tmp_index[j]
            cursor[s] += 1

    return _counting_sort


def sort_keys(
    keys: torch.Tensor, n_slots: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(order, sorted_keys, cell_count, cell_start)`` of cell keys ``[n]`` (int64,
    ``slot * 512 + code`` with ``slot < n_slots``): ``order`` (int32) equals
    ``torch.argsort(keys, stable=True)`` and ``sorted_keys = keys[order]``; ``cell_count
    [n_slots]`` (int32) the points per slot and ``cell_start`` their first position."""
    dev = keys.device
    n = keys.shape[0]
    i32 = {"dtype": torch.int32, "device": dev}
    order = torch.empty(n, **i32)
    sorted_keys = torch.empty_like(keys)
    cell_count = torch.empty(n_slots, **i32)
    cell_start = torch.empty(n_slots, **i32)
    _sort_kernel()(
        keys,
        torch.empty(1024, **i32),
        cell_count,
        cell_start,
        torch.empty(n_slots, **i32),
        torch.empty_like(keys),
        torch.empty(n, **i32),
        sorted_keys,
        order,
    )
    return order, sorted_keys, cell_count, cell_start


def table_size_for(occupied: int) -> int:
    """Hash table size for ``occupied`` cells: a power of two, about 2 slots per cell (a table
    sized by cells, not points, stays in cache)."""
    return 1 << max(4, (2 * occupied - 1).bit_length())


def dense_limit(n_points: int) -> int:
    """The most cells a dense layout may have for ``n_points`` points."""
    return max(8 * n_points, 65_536)


def choose_layout(
    points: torch.Tensor,
    cell_size: float,
    layout: str,
    batch: torch.Tensor | None = None,
    batches: int = 1,
) -> Layout:
    """The dense layout over the padded bounding box (one per batch) when it is small enough
    (or ``layout`` says so), else a hash table sized by the occupied cells."""
    n = points.shape[0]
    npdt = _NP_DTYPES[points.dtype]
    # cells of the extreme coordinates, with the kernels' arithmetic (floor of the quotient in
    # the points' dtype): floor is monotonic, so these are the extreme cells
    lo_t, hi_t = torch.aminmax(points, dim=0)  # one pass (amin and amax are two)
    lo_p = lo_t.cpu().numpy().astype(npdt)
    hi_p = hi_t.cpu().numpy().astype(npdt)
    c = npdt(cell_size)
    lo = np.floor(lo_p / c).astype(np.int64) - 1
    hi = np.floor(hi_p / c).astype(np.int64) + 1
    dims = hi - lo + 1
    cells = int(np.prod(dims.astype(object))) * batches
    if layout == "dense" or (layout == "auto" and cells <= dense_limit(n)):
        origin = tuple(int(v) for v in lo)
        return Layout(True, origin, tuple(int(v) for v in dims), cells, batches)
    wide = 1 << max(4, (2 * n - 1).bit_length())  # first hashing, to count occupied cells
    flags = torch.zeros(wide, dtype=torch.uint8, device=points.device)
    pb, batched = _batch_arg(batch, points.device)
    _build_kernels(points.dtype)[0](points, pb, batched, cell_size, wide - 1, flags)
    size = table_size_for(int(flags.sum()))
    return Layout(False, (0, 0, 0), (0, 0, 0), size, batches)


@functools.cache
def _no_batch(device: torch.device) -> torch.Tensor:
    return torch.zeros(1, dtype=torch.int32, device=device)


def _batch_arg(batch: torch.Tensor | None, device: torch.device) -> tuple[torch.Tensor, int]:
    """A kernel's batch arguments: the int32 batch ids and 1, or a placeholder and 0."""
    if batch is None:
        return _no_batch(device), 0
    return batch, 1


@dataclass(frozen=True)
class Tables:
    """A built grid's packed tables (see the module docstring) and views into them.

    ``ftab``: float, per slot (``table_size + 1`` with the sentinel) its box's low corners,
    then its high corners, then per chunk the same. ``itab``: int32, ``chunk_first``
    (``table_size + 2``), ``chunk_offsets`` (``n_chunks + 1``), ``neighbor_mask``
    (``table_size + 1``), ``order`` (``n``). ``offsets``: where each part starts.
    """

    layout: Layout
    sorted_points: torch.Tensor
    ftab: torch.Tensor
    itab: torch.Tensor
    offsets: torch.Tensor
    cell_start: torch.Tensor
    cell_count: torch.Tensor
    n_chunks: int

    def arrays(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.sorted_points, self.ftab, self.itab

    def views(self) -> dict[str, torch.Tensor]:
        """The tables by name (views of the packed buffers)."""
        s1 = self.layout.table_size + 1
        o = [int(v) for v in self.offsets.tolist()]
        f, i = self.ftab, self.itab
        return {
            "cell_lo": f[: 3 * s1].view(s1, 3),
            "cell_hi": f[o[0] : o[0] + 3 * s1].view(s1, 3),
            "chunk_lo": f[o[1] : o[1] + 3 * self.n_chunks].view(self.n_chunks, 3),
            "chunk_hi": f[o[2] : o[2] + 3 * self.n_chunks].view(self.n_chunks, 3),
            "chunk_first": i[: s1 + 1],
            "chunk_offsets": i[o[3] : o[4]],
            "neighbor_mask": i[o[4] : o[5]],
            "order": i[o[5] : o[6]],
        }


def build_tables(
    points: torch.Tensor,
    cell_size: float,
    chunk_size: int,
    stencil27: torch.Tensor,
    layout: str = "auto",
    batch: torch.Tensor | None = None,
    batches: int = 1,
) -> Tables:
    """Build the grid tables for ``points [n, 3]`` (n >= 1); ``batch [n]`` (int32, sorted,
    values below ``batches``) makes one grid of several clouds, each point seen only by the
    queries of its own batch."""
    _, keys_k, tables_k = _build_kernels(points.dtype)
    n = points.shape[0]
    dev = points.device
    lay = choose_layout(points, cell_size, layout, batch, batches)
    pb, batched = _batch_arg(batch, dev)
    keys = torch.empty(n, dtype=torch.int64, device=dev)
    keys_k(points, pb, batched, cell_size, *lay.scalars(), keys)
    s1 = lay.table_size + 1  # with the sentinel
    order, keys, cell_count, cell_start = sort_keys(keys, s1)
    chunks = (cell_count + chunk_size - 1) // chunk_size
    n_chunks = int(chunks.sum())
    o_co = s1 + 1
    o_nm = o_co + n_chunks + 1
    o_ord = o_nm + s1
    o_ps = o_ord + n  # batched: each batch's first point, then each sorted point's batch
    o_pb = o_ps + (batches + 1 if batched else 0)
    itab = torch.empty(o_pb + (n if batched else 0), dtype=torch.int32, device=dev)
    if batched:
        counts = torch.bincount(batch, minlength=batches)
        itab[o_ps] = 0
        torch.cumsum(counts, 0, dtype=torch.int32, out=itab[o_ps + 1 : o_pb])
    itab[0] = 0
    torch.cumsum(chunks, 0, dtype=torch.int32, out=itab[1 : s1 + 1])
    itab[o_nm : o_nm + s1] = 0
    o_chi = 3 * s1
    o_klo = 6 * s1
    o_khi = o_klo + 3 * n_chunks
    ftab = torch.empty(o_khi + 3 * n_chunks, dtype=points.dtype, device=dev)
    offsets = torch.tensor([o_chi, o_klo, o_khi, o_co, o_nm, o_ord, o_ps, o_pb], dtype=torch.int32)
    offsets = offsets.to(dev)
    sorted_points = torch.empty_like(points)
    tables_k(
        points,
        pb,
        batched,
        keys,
        order,
        cell_start,
        stencil27,
        offsets,
        cell_size,
        *lay.scalars(),
        chunk_size,
        sorted_points,
        ftab,
        itab,
    )
    return Tables(
        layout=lay,
        sorted_points=sorted_points,
        ftab=ftab,
        itab=itab,
        offsets=offsets,
        cell_start=cell_start,
        cell_count=cell_count,
        n_chunks=n_chunks,
    )
