"""Slow, exact, pure-torch twins of the public ops. Tests compare the kernels against these.

Each function takes the same arguments as its op (the neighbour ops take the raw point cloud
instead of a grid) and returns the same named tuple. Distances are computed the same way as in
the kernels (``dx*dx + dy*dy + dz*dz`` in the input dtype, compared with ``radius**2``), so
results are identical, ties included. Compositing is written with cumulative sums and is
differentiable by torch autograd; evaluate it in float64 when used as ground truth.
"""

from __future__ import annotations

import math

import torch

from .ops.compositing import Composite
from .ops.neighbors import Neighbors
from .ops.sampling import RaySamples, sample_times


def cell_groups(points: torch.Tensor, cell_size: float) -> dict[tuple[int, int, int], list[int]]:
    """Map each occupied integer cell to the sorted indices of its points.

    The twin of build_hash_grid's bucketing.
    """
    cells = torch.floor(points / cell_size).to(torch.int64).tolist()
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, c in enumerate(cells):
        groups.setdefault(tuple(c), []).append(i)
    return groups


def _sq_dist(queries: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    dx = points[None, :, 0] - queries[:, None, 0]
    dy = points[None, :, 1] - queries[:, None, 1]
    dz = points[None, :, 2] - queries[:, None, 2]
    return dx * dx + dy * dy + dz * dz


def radius_knn(
    points: torch.Tensor, queries: torch.Tensor, k: int, radius: float, chunk: int | None = None
) -> Neighbors:
    """Brute-force twin of :func:`hnr_taichi.radius_knn` over ``points [n_points, 3]``.

    Queries are processed ``chunk`` at a time (default: about 2**24 pairs per chunk).
    """
    n_q = queries.shape[0]
    idx = torch.full((n_q, k), -1, dtype=torch.int64)
    dist = torch.full((n_q, k), math.inf, dtype=queries.dtype)
    counts = torch.zeros((n_q,), dtype=torch.int64)
    if points.shape[0] == 0 or n_q == 0:
        return Neighbors(idx, dist, counts)
    r2 = torch.tensor(radius * radius, dtype=queries.dtype)
    chunk = chunk or max(1, (1 << 24) // points.shape[0])
    for s in range(0, n_q, chunk):
        d2 = _sq_dist(queries[s : s + chunk], points)
        d2 = torch.where(d2 <= r2, d2, torch.full_like(d2, math.inf))
        sd, si = torch.sort(d2, dim=1, stable=True)
        kk = min(k, points.shape[0])
        sd, si = sd[:, :kk], si[:, :kk]
        valid = torch.isfinite(sd)
        idx[s : s + chunk, :kk] = torch.where(valid, si, torch.full_like(si, -1))
        dist[s : s + chunk, :kk] = torch.where(valid, sd.sqrt(), sd)
        counts[s : s + chunk] = valid.sum(1)
    return Neighbors(idx, dist, counts)


def sample_rays(
    points: torch.Tensor,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near: float,
    far: float,
    n_samples: int,
    radius: float,
    max_per_ray: int | None = None,
) -> RaySamples:
    """Brute-force twin of :func:`hnr_taichi.sample_rays` over ``points [n_points, 3]``."""
    n_rays = origins.shape[0]
    d = directions / directions.norm(dim=1, keepdim=True)
    t = sample_times(near, far, n_samples, dtype=origins.dtype, device=origins.device)
    positions = origins[:, None, :] + t[None, :, None] * d[:, None, :]
    flat = positions.reshape(-1, 3)
    r2 = torch.tensor(radius * radius, dtype=origins.dtype)
    keep = torch.zeros(flat.shape[0], dtype=torch.bool)
    if points.shape[0] > 0:
        step = max(1, (1 << 24) // points.shape[0])
        for s in range(0, flat.shape[0], step):
            keep[s : s + step] = (_sq_dist(flat[s : s + step], points) <= r2).any(1)
    keep = keep.reshape(n_rays, n_samples)
    if max_per_ray is not None:
        keep &= torch.cumsum(keep, dim=1) <= max_per_ray
    ray_indices, sample_idx = keep.nonzero(as_tuple=True)
    return RaySamples(
        ray_indices=ray_indices,
        t=t[sample_idx],
        delta=torch.full_like(t[sample_idx], (far - near) / n_samples),
        positions=positions[ray_indices, sample_idx],
        n_rays=n_rays,
    )


def composite(
    sigmas: torch.Tensor,
    values: torch.Tensor,
    deltas: torch.Tensor,
    ray_indices: torch.Tensor | None = None,
    n_rays: int | None = None,
    t: torch.Tensor | None = None,
) -> Composite:
    """Cumulative-sum twin of :func:`hnr_taichi.composite` (packed or dense), autograd-able."""
    if ray_indices is None:
        n_r, n_s = sigmas.shape
        dl = deltas.expand(n_r, n_s)
        sd = sigmas * dl
        excl = torch.cumsum(sd, dim=1) - sd
        trans = torch.exp(-excl)
        w = trans * (1.0 - torch.exp(-sd))
        vals = (w[..., None] * values).sum(1)
        depth = (w * t.expand(n_r, n_s)).sum(1) if t is not None else None
        return Composite(vals, w, trans, w.sum(1), depth)
    ri = ray_indices.to(torch.int64)
    sd = sigmas * deltas
    incl = torch.cumsum(sd, 0)
    counts = torch.bincount(ri, minlength=n_rays)
    starts = torch.cumsum(counts, 0) - counts
    # running sum before each ray's first sample, subtracted to restart per ray
    before = torch.cat([incl.new_zeros(1), incl])[starts]
    excl = incl - sd - before[ri]
    trans = torch.exp(-excl)
    w = trans * (1.0 - torch.exp(-sd))
    vals = torch.zeros((n_rays, values.shape[1]), dtype=values.dtype).index_add(
        0, ri, w[:, None] * values
    )
    opacity = torch.zeros((n_rays,), dtype=w.dtype).index_add(0, ri, w)
    depth = None
    if t is not None:
        depth = torch.zeros((n_rays,), dtype=w.dtype).index_add(0, ri, w * t)
    return Composite(vals, w, trans, opacity, depth)


def radius_knn_batched(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    radius: float,
    points_lengths: torch.Tensor | None = None,
    queries_lengths: torch.Tensor | None = None,
) -> Neighbors:
    """Twin of :func:`hnr_taichi.radius_knn_batched`: :func:`radius_knn` per cloud of
    ``points [batch, max_points, 3]`` for ``queries [batch, max_queries, 3]``, padding rows
    -1 / inf / 0."""
    n_b, n_q = queries.shape[0], queries.shape[1]
    idx = torch.full((n_b, n_q, k), -1, dtype=torch.int64)
    dist = torch.full((n_b, n_q, k), math.inf, dtype=queries.dtype)
    counts = torch.zeros((n_b, n_q), dtype=torch.int64)
    for b in range(n_b):
        n_p = points.shape[1] if points_lengths is None else int(points_lengths[b])
        m = n_q if queries_lengths is None else int(queries_lengths[b])
        nb = radius_knn(points[b, :n_p], queries[b, :m], k, radius)
        idx[b, :m], dist[b, :m], counts[b, :m] = nb.idx, nb.dist, nb.counts
    return Neighbors(idx, dist, counts)


def gather_relative(
    points: torch.Tensor,
    values: torch.Tensor,
    idx: torch.Tensor,
    queries: torch.Tensor,
    headings: torch.Tensor,
    scale: float = 1.0,
) -> torch.Tensor:
    """Twin of :func:`hnr_taichi.ops.gather.gather_relative`: ``[n_queries, k, c + 4]``,
    differentiable w.r.t. points, values, queries and headings."""
    n, k = idx.shape
    c = values.shape[1]
    if points.shape[0] == 0:
        return points.new_zeros((n, k, c + 4))
    valid = (idx >= 0).to(points.dtype)[..., None]
    j = idx.clamp(min=0)
    d = points[j] - queries[:, None, :]  # [n, k, 3]
    co = torch.cos(headings)[:, None]
    si = torch.sin(headings)[:, None]
    x = (d[..., 0] * co + d[..., 1] * si) * scale
    y = (d[..., 1] * co - d[..., 0] * si) * scale
    z = d[..., 2] * scale
    geometry = torch.stack([x, y, z, torch.ones_like(x)], dim=-1)
    return torch.cat([values[j], geometry], dim=-1) * valid
