"""Spatial-hash neighbour kernels (private).

The grid is built in torch (cell keys, a stable key sort and per-slot counts: a counting sort
whose output order is deterministic); the queries run as Taichi kernels over ndarrays.

Hash of an integer cell (ix, iy, iz): ``((ix * P1) ^ (iy * P2) ^ (iz * P3)) & (table_size - 1)``
in 64-bit two's complement arithmetic, identical in torch and in the kernels.
"""

import functools

import taichi as ti
import torch

from ._runtime import ensure_init

P1 = 73856093
P2 = 19349663
P3 = 83492791

_TI_DTYPES = {torch.float32: ti.f32, torch.float64: ti.f64}


def hash_cells(cells: torch.Tensor, table_size: int) -> torch.Tensor:
    """Hash integer cells ``[n, 3]`` (int64) into slots ``[n]`` (int64) of a power-of-two table."""
    h = (cells[:, 0] * P1) ^ (cells[:, 1] * P2) ^ (cells[:, 2] * P3)
    return h & (table_size - 1)


@ti.func
def _hash(ix: ti.i64, iy: ti.i64, iz: ti.i64, mask: ti.i64) -> ti.i64:
    return ((ix * P1) ^ (iy * P2) ^ (iz * P3)) & mask


@functools.cache
def _gap_funcs(dtype: torch.dtype):
    """The two lower-bound ti.funcs shared by the query kernels, typed by ``dtype``."""
    dt = _TI_DTYPES[dtype]

    @ti.func
    def _box_gap2(
        lo_x: dt, lo_y: dt, lo_z: dt, hi_x: dt, hi_y: dt, hi_z: dt, px: dt, py: dt, pz: dt
    ) -> dt:
        # exact lower bound on the computed distance of any point inside the box: rounding is
        # monotonic, so it never exceeds a contained point's dx*dx + dy*dy + dz*dz
        gx = ti.max(lo_x - px, px - hi_x, 0.0)
        gy = ti.max(lo_y - py, py - hi_y, 0.0)
        gz = ti.max(lo_z - pz, pz - hi_z, 0.0)
        return gx * gx + gy * gy + gz * gz

    @ti.func
    def _cell_gap2(
        sx: ti.i32, sy: ti.i32, sz: ti.i32, ox: dt, oy: dt, oz: dt, cell: dt, tol: dt
    ) -> dt:
        # squared distance from a query at offset (ox, oy, oz) in its cell to the cell at
        # stencil offset (sx, sy, sz), shrunk by tol (a conservative lower bound)
        gx = ti.cast(0.0, dt)
        gy = ti.cast(0.0, dt)
        gz = ti.cast(0.0, dt)
        if sx > 0:
            gx = ti.cast(sx, dt) * cell - ox
        elif sx < 0:
            gx = ox - ti.cast(sx + 1, dt) * cell
        if sy > 0:
            gy = ti.cast(sy, dt) * cell - oy
        elif sy < 0:
            gy = oy - ti.cast(sy + 1, dt) * cell
        if sz > 0:
            gz = ti.cast(sz, dt) * cell - oz
        elif sz < 0:
            gz = oz - ti.cast(sz + 1, dt) * cell
        gx = ti.max(gx - tol, 0.0)
        gy = ti.max(gy - tol, 0.0)
        gz = ti.max(gz - tol, 0.0)
        return gx * gx + gy * gy + gz * gz

    return _box_gap2, _cell_gap2


@functools.cache
def _knn_kernel(dtype: torch.dtype, k: int):
    """Kernel factory: exact k nearest within radius, sorted by (distance, index)."""
    ensure_init()
    dt = _TI_DTYPES[dtype]

    @ti.func
    def _better(d: dt, i: ti.i32, d2: dt, i2: ti.i32) -> ti.i32:
        return (d < d2) or (d == d2 and i < i2)

    _box_gap2, _cell_gap2 = _gap_funcs(dtype)

    @ti.kernel
    def _radius_knn_fwd(
        queries: ti.types.ndarray(dtype=dt, ndim=2),
        points: ti.types.ndarray(dtype=dt, ndim=2),
        order: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_lo: ti.types.ndarray(dtype=dt, ndim=2),
        cell_hi: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_first: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_lo: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_hi: ti.types.ndarray(dtype=dt, ndim=2),
        neighbor_mask: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        cell_size: dt,
        r2: dt,
        mask: ti.i64,
        out_idx: ti.types.ndarray(dtype=ti.i32, ndim=2),
        out_dist2: ti.types.ndarray(dtype=dt, ndim=2),
        out_count: ti.types.ndarray(dtype=ti.i64, ndim=1),
    ):
        inf = ti.cast(ti.math.inf, dt)
        for q in range(queries.shape[0]):
            px = queries[q, 0]
            py = queries[q, 1]
            pz = queries[q, 2]
            fx = ti.floor(px / cell_size)
            fy = ti.floor(py / cell_size)
            fz = ti.floor(pz / cell_size)
            cx = ti.cast(fx, ti.i64)
            cy = ti.cast(fy, ti.i64)
            cz = ti.cast(fz, ti.i64)
            # the query's offset inside its cell, for a memory-free bound on each stencil cell;
            # tol covers the rounding of point-to-cell assignment
            ox = px - fx * cell_size
            oy = py - fy * cell_size
            oz = pz - fz * cell_size
            tol = ti.cast(1e-6, dt) * (ti.abs(px) + ti.abs(py) + ti.abs(pz) + cell_size)
            # with the 27-cell stencil, only neighbours flagged as occupied are visited, by
            # iterating over the set bits of the cell's mask (lowest = nearest offset first)
            n_st = stencil.shape[0]
            use_mask = n_st == 27
            nmask = 0
            if use_mask:
                nmask = neighbor_mask[_hash(cx, cy, cz, mask)]
            bd = ti.Vector([inf] * k, dt=dt)
            bi = ti.Vector([-1] * k, dt=ti.i32)
            s = -1
            while True:
                if use_mask:
                    if nmask == 0:
                        break
                    low = nmask & (-nmask)
                    s = 31 - ti.math.clz(low)
                    nmask = nmask ^ low
                else:
                    s += 1
                    if s >= n_st:
                        break
                sx = stencil[s, 0]
                sy = stencil[s, 1]
                sz = stencil[s, 2]
                glb = _cell_gap2(sx, sy, sz, ox, oy, oz, cell_size, tol)
                c0 = 0
                c1 = 0
                slot = ti.cast(0, ti.i64)
                if glb <= r2 and glb <= bd[k - 1]:
                    slot = _hash(cx + sx, cy + sy, cz + sz, mask)
                    c0 = chunk_first[slot]
                    c1 = chunk_first[slot + 1]
                if c1 > c0:
                    lb = _box_gap2(
                        cell_lo[slot, 0],
                        cell_lo[slot, 1],
                        cell_lo[slot, 2],
                        cell_hi[slot, 0],
                        cell_hi[slot, 1],
                        cell_hi[slot, 2],
                        px,
                        py,
                        pz,
                    )
                    if lb <= r2 and lb <= bd[k - 1]:
                        for c in range(c0, c1):
                            lbc = _box_gap2(
                                chunk_lo[c, 0],
                                chunk_lo[c, 1],
                                chunk_lo[c, 2],
                                chunk_hi[c, 0],
                                chunk_hi[c, 1],
                                chunk_hi[c, 2],
                                px,
                                py,
                                pz,
                            )
                            if lbc <= r2 and lbc <= bd[k - 1]:
                                for j in range(chunk_offsets[c], chunk_offsets[c + 1]):
                                    dx = points[j, 0] - px
                                    dy = points[j, 1] - py
                                    dz = points[j, 2] - pz
                                    d = dx * dx + dy * dy + dz * dz
                                    if d <= r2:
                                        i = order[j]
                                        if _better(d, i, bd[k - 1], bi[k - 1]):
                                            # a hash collision can bring a slot twice
                                            dup = 0
                                            for m in ti.static(range(k)):
                                                if bi[m] == i:
                                                    dup = 1
                                            if dup == 0:
                                                bd[k - 1] = d
                                                bi[k - 1] = i
                                                for m in ti.static(range(k - 1, 0, -1)):
                                                    if _better(bd[m], bi[m], bd[m - 1], bi[m - 1]):
                                                        td = bd[m]
                                                        bd[m] = bd[m - 1]
                                                        bd[m - 1] = td
                                                        t_i = bi[m]
                                                        bi[m] = bi[m - 1]
                                                        bi[m - 1] = t_i
            c = 0
            for m in ti.static(range(k)):
                out_idx[q, m] = bi[m]
                out_dist2[q, m] = bd[m]
                if bi[m] >= 0:
                    c += 1
            out_count[q] = c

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

    _box_gap2, _cell_gap2 = _gap_funcs(dtype)

    @ti.func
    def _occupied(
        px: dt,
        py: dt,
        pz: dt,
        points: ti.template(),
        cell_lo: ti.template(),
        cell_hi: ti.template(),
        chunk_first: ti.template(),
        chunk_offsets: ti.template(),
        chunk_lo: ti.template(),
        chunk_hi: ti.template(),
        neighbor_mask: ti.template(),
        stencil: ti.template(),
        cell_size: dt,
        r2: dt,
        mask: ti.i64,
    ) -> ti.i32:
        fx = ti.floor(px / cell_size)
        fy = ti.floor(py / cell_size)
        fz = ti.floor(pz / cell_size)
        cx = ti.cast(fx, ti.i64)
        cy = ti.cast(fy, ti.i64)
        cz = ti.cast(fz, ti.i64)
        # the query's offset inside its cell, for a memory-free bound on each stencil cell;
        # tol covers the rounding of point-to-cell assignment
        ox = px - fx * cell_size
        oy = py - fy * cell_size
        oz = pz - fz * cell_size
        tol = ti.cast(1e-6, dt) * (ti.abs(px) + ti.abs(py) + ti.abs(pz) + cell_size)
        # with the 27-cell stencil, only neighbours flagged as occupied are visited, by
        # iterating over the set bits of the cell's mask (lowest = nearest offset first)
        n_st = stencil.shape[0]
        use_mask = n_st == 27
        nmask = 0
        if use_mask:
            nmask = neighbor_mask[_hash(cx, cy, cz, mask)]
        found = 0
        s = -1
        while True:
            if use_mask:
                if nmask == 0:
                    break
                low = nmask & (-nmask)
                s = 31 - ti.math.clz(low)
                nmask = nmask ^ low
            else:
                s += 1
                if s >= n_st:
                    break
            sx = stencil[s, 0]
            sy = stencil[s, 1]
            sz = stencil[s, 2]
            glb = _cell_gap2(sx, sy, sz, ox, oy, oz, cell_size, tol)
            c0 = 0
            c1 = 0
            slot = ti.cast(0, ti.i64)
            if glb <= r2:
                slot = _hash(cx + sx, cy + sy, cz + sz, mask)
                c0 = chunk_first[slot]
                c1 = chunk_first[slot + 1]
            if c1 > c0:
                lb = _box_gap2(
                    cell_lo[slot, 0],
                    cell_lo[slot, 1],
                    cell_lo[slot, 2],
                    cell_hi[slot, 0],
                    cell_hi[slot, 1],
                    cell_hi[slot, 2],
                    px,
                    py,
                    pz,
                )
                if lb <= r2:
                    for c in range(c0, c1):
                        lbc = _box_gap2(
                            chunk_lo[c, 0],
                            chunk_lo[c, 1],
                            chunk_lo[c, 2],
                            chunk_hi[c, 0],
                            chunk_hi[c, 1],
                            chunk_hi[c, 2],
                            px,
                            py,
                            pz,
                        )
                        if lbc <= r2:
                            for j in range(chunk_offsets[c], chunk_offsets[c + 1]):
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
        cell_lo: ti.types.ndarray(dtype=dt, ndim=2),
        cell_hi: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_first: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_lo: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_hi: ti.types.ndarray(dtype=dt, ndim=2),
        neighbor_mask: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        cell_size: dt,
        r2: dt,
        mask: ti.i64,
        out: ti.types.ndarray(dtype=ti.u8, ndim=1),
    ):
        for q in range(queries.shape[0]):
            found = _occupied(
                queries[q, 0],
                queries[q, 1],
                queries[q, 2],
                points,
                cell_lo,
                cell_hi,
                chunk_first,
                chunk_offsets,
                chunk_lo,
                chunk_hi,
                neighbor_mask,
                stencil,
                cell_size,
                r2,
                mask,
            )
            out[q] = ti.cast(found, ti.u8)

    @ti.kernel
    def _per_ray(
        samples: ti.types.ndarray(dtype=dt, ndim=3),
        points: ti.types.ndarray(dtype=dt, ndim=2),
        cell_lo: ti.types.ndarray(dtype=dt, ndim=2),
        cell_hi: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_first: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_lo: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_hi: ti.types.ndarray(dtype=dt, ndim=2),
        neighbor_mask: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        cell_size: dt,
        r2: dt,
        mask: ti.i64,
        cap: ti.i32,
        out: ti.types.ndarray(dtype=ti.u8, ndim=2),
    ):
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
                        cell_lo,
                        cell_hi,
                        chunk_first,
                        chunk_offsets,
                        chunk_lo,
                        chunk_hi,
                        neighbor_mask,
                        stencil,
                        cell_size,
                        r2,
                        mask,
                    )
                hits += found
                out[ray, i] = ti.cast(found, ti.u8)

    return _per_query, _per_ray


def knn_query(queries, points, order, *grid_arrays, cell_size, radius, table_size, k):
    """Run the k-nearest kernel; returns (idx, squared distances, counts)."""
    n = queries.shape[0]
    dev = queries.device
    out_idx = torch.empty((n, k), dtype=torch.int32, device=dev)
    out_dist2 = torch.empty((n, k), dtype=queries.dtype, device=dev)
    out_count = torch.empty((n,), dtype=torch.int64, device=dev)
    _knn_kernel(queries.dtype, k)(
        queries,
        points,
        order,
        *grid_arrays,
        cell_size,
        radius * radius,
        table_size - 1,
        out_idx,
        out_dist2,
        out_count,
    )
    return out_idx.long(), out_dist2, out_count


def any_within(queries, points, *grid_arrays, cell_size, radius, table_size):
    """``[n_queries]`` uint8 mask: 1 where some point lies within ``radius`` of the query."""
    out = torch.empty((queries.shape[0],), dtype=torch.uint8, device=queries.device)
    _occupied_kernel(queries.dtype)[0](
        queries, points, *grid_arrays, cell_size, radius * radius, table_size - 1, out
    )
    return out


def any_within_capped(samples, points, *grid_arrays, cell_size, radius, table_size, cap):
    """``[n_rays, n]`` uint8 mask of the samples ``[n_rays, n, 3]`` that have a point within
    ``radius``, keeping only the first ``cap`` such samples of each ray (the rest 0)."""
    out = torch.empty(samples.shape[:2], dtype=torch.uint8, device=samples.device)
    _occupied_kernel(samples.dtype)[1](
        samples, points, *grid_arrays, cell_size, radius * radius, table_size - 1, cap, out
    )
    return out


@functools.cache
def _build_kernels(dtype: torch.dtype):
    """Kernels that build a HashGrid: cell keys, then the per-slot and per-chunk tables."""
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

    @ti.kernel
    def _mark_cells(
        points: ti.types.ndarray(dtype=dt, ndim=2),
        cell_size: dt,
        mask: ti.i64,
        flags: ti.types.ndarray(dtype=ti.u8, ndim=1),
    ):
        for i in range(points.shape[0]):
            c = _cell_of(points, i, cell_size)
            flags[_hash(c[0], c[1], c[2], mask)] = ti.u8(1)

    @ti.kernel
    def _cell_keys(
        points: ti.types.ndarray(dtype=dt, ndim=2),
        cell_size: dt,
        mask: ti.i64,
        keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
    ):
        # key = slot * 512 + Morton code of the point's cell in an 8^3 sub-grid of its cell
        for i in range(points.shape[0]):
            c = _cell_of(points, i, cell_size)
            code = ti.cast(0, ti.i64)
            for a in ti.static(range(3)):
                f = points[i, a] / cell_size - ti.cast(c[a], dt)
                sub = ti.min(ti.max(ti.cast(f * 8.0, ti.i64), 0), 7)
                for bit in ti.static(range(3)):
                    code |= ((sub >> bit) & 1) << (3 * bit + a)
            keys[i] = _hash(c[0], c[1], c[2], mask) * 512 + code

    @ti.kernel
    def _scatter_sorted(
        points: ti.types.ndarray(dtype=dt, ndim=2),
        keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
        order: ti.types.ndarray(dtype=ti.i64, ndim=1),
        sorted_points: ti.types.ndarray(dtype=dt, ndim=2),
        sorted_slots: ti.types.ndarray(dtype=ti.i32, ndim=1),
    ):
        for j in range(order.shape[0]):
            i = ti.cast(order[j], ti.i32)
            for a in ti.static(range(3)):
                sorted_points[j, a] = points[i, a]
            sorted_slots[j] = ti.cast(keys[i] >> 9, ti.i32)

    @ti.kernel
    def _chunk_tables(
        sorted_points: ti.types.ndarray(dtype=dt, ndim=2),
        sorted_slots: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_first: ti.types.ndarray(dtype=ti.i32, ndim=1),
        stencil: ti.types.ndarray(dtype=ti.i32, ndim=2),
        cell_size: dt,
        mask: ti.i64,
        chunk_size: ti.i32,
        chunk_offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        neighbor_mask: ti.types.ndarray(dtype=ti.i32, ndim=1),
    ):
        # "or" is order-independent, so the (rare: once per cell) atomics are deterministic
        n = sorted_slots.shape[0]
        for j in range(n):
            slot = sorted_slots[j]
            pos = j - cell_start[slot]
            ch = chunk_first[slot] + pos // chunk_size
            if pos % chunk_size == 0:
                chunk_offsets[ch] = j
            c = _cell_of(sorted_points, j, cell_size)
            first = pos == 0
            if not first:
                p = _cell_of(sorted_points, j - 1, cell_size)
                first = p[0] != c[0] or p[1] != c[1] or p[2] != c[2]
            if first:
                # the cell c - offset sees an occupied neighbour at stencil offset s
                for s in range(27):
                    q = _hash(
                        c[0] - stencil[s, 0], c[1] - stencil[s, 1], c[2] - stencil[s, 2], mask
                    )
                    ti.atomic_or(neighbor_mask[q], 1 << s)
        chunk_offsets[chunk_offsets.shape[0] - 1] = n

    @ti.kernel
    def _box_tables(
        sorted_points: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_first: ti.types.ndarray(dtype=ti.i32, ndim=1),
        chunk_offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        cell_lo: ti.types.ndarray(dtype=dt, ndim=2),
        cell_hi: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_lo: ti.types.ndarray(dtype=dt, ndim=2),
        chunk_hi: ti.types.ndarray(dtype=dt, ndim=2),
    ):
        # bounding boxes by plain reductions (one thread per chunk, then per slot): no atomics
        inf = ti.cast(ti.math.inf, dt)
        for c in range(chunk_lo.shape[0]):
            for a in ti.static(range(3)):
                lo = inf
                hi = -inf
                for j in range(chunk_offsets[c], chunk_offsets[c + 1]):
                    lo = ti.min(lo, sorted_points[j, a])
                    hi = ti.max(hi, sorted_points[j, a])
                chunk_lo[c, a] = lo
                chunk_hi[c, a] = hi
        for s in range(cell_lo.shape[0]):
            for a in ti.static(range(3)):
                lo = inf
                hi = -inf
                for c in range(chunk_first[s], chunk_first[s + 1]):
                    lo = ti.min(lo, chunk_lo[c, a])
                    hi = ti.max(hi, chunk_hi[c, a])
                cell_lo[s, a] = lo
                cell_hi[s, a] = hi

    return _mark_cells, _cell_keys, _scatter_sorted, _chunk_tables, _box_tables


def table_size_for(occupied: int) -> int:
    """Hash table size for ``occupied`` cells: a power of two, about 2 slots per cell (a table
    sized by cells, not points, stays in cache)."""
    return 1 << max(4, (2 * occupied - 1).bit_length())


def build_tables(points: torch.Tensor, cell_size: float, chunk_size: int, stencil27: torch.Tensor):
    """Build the grid tables for ``points [n, 3]`` (n >= 1). Returns a dict of tensors."""
    mark, keys_k, scatter, chunks, boxes = _build_kernels(points.dtype)
    n = points.shape[0]
    dev = points.device
    wide = 1 << max(4, (2 * n - 1).bit_length())  # first hashing, to count occupied cells
    flags = torch.zeros(wide, dtype=torch.uint8, device=dev)
    mark(points, cell_size, wide - 1, flags)
    table_size = table_size_for(int(flags.sum()))
    keys = torch.empty(n, dtype=torch.int64, device=dev)
    keys_k(points, cell_size, table_size - 1, keys)
    order = torch.argsort(keys, stable=True)
    sorted_points = torch.empty_like(points)
    sorted_slots = torch.empty(n, dtype=torch.int32, device=dev)
    scatter(points, keys, order, sorted_points, sorted_slots)
    cell_count = torch.bincount(sorted_slots, minlength=table_size).to(torch.int32)
    cell_start = (torch.cumsum(cell_count, 0, dtype=torch.int32) - cell_count).contiguous()
    chunk_first = torch.zeros(table_size + 1, dtype=torch.int32, device=dev)
    chunk_first[1:] = torch.cumsum((cell_count + chunk_size - 1) // chunk_size, 0)
    n_chunks = int(chunk_first[-1])
    cell_lo = torch.empty((table_size, 3), dtype=points.dtype, device=dev)
    cell_hi = torch.empty((table_size, 3), dtype=points.dtype, device=dev)
    chunk_lo = torch.empty((n_chunks, 3), dtype=points.dtype, device=dev)
    chunk_hi = torch.empty((n_chunks, 3), dtype=points.dtype, device=dev)
    chunk_offsets = torch.empty(n_chunks + 1, dtype=torch.int32, device=dev)
    neighbor_mask = torch.zeros(table_size, dtype=torch.int32, device=dev)
    chunks(
        sorted_points,
        sorted_slots,
        cell_start,
        chunk_first,
        stencil27,
        cell_size,
        table_size - 1,
        chunk_size,
        chunk_offsets,
        neighbor_mask,
    )
    boxes(sorted_points, chunk_first, chunk_offsets, cell_lo, cell_hi, chunk_lo, chunk_hi)
    return {
        "sorted_points": sorted_points,
        "order": order.to(torch.int32),
        "cell_start": cell_start,
        "cell_count": cell_count,
        "cell_lo": cell_lo,
        "cell_hi": cell_hi,
        "chunk_first": chunk_first,
        "chunk_offsets": chunk_offsets,
        "chunk_lo": chunk_lo,
        "chunk_hi": chunk_hi,
        "neighbor_mask": neighbor_mask,
        "table_size": table_size,
    }
