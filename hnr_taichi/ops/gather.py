"""Gather neighbours with their geometry relative to the query, in the query's heading frame."""

from __future__ import annotations

import torch

from . import _checks

MAX_CHANNELS = 32  # gathered values per point (the kernel unrolls them)


def gather_relative(
    points: torch.Tensor,
    values: torch.Tensor,
    idx: torch.Tensor,
    queries: torch.Tensor,
    headings: torch.Tensor,
    scale: float = 1.0,
) -> torch.Tensor:
    """Per query and neighbour: its values, its position relative to the query in the query's
    heading frame, and a valid flag, as MLP_rgbd reads its RGB points.

    With ``(dx, dy, dz) = points[j] - queries[i]`` for ``j = idx[i, m]`` and the heading
    ``h = headings[i]``, entry ``[i, m]`` is ``values[j]``, then ``scale * (dx cos h + dy sin
    h)``, ``scale * (dy cos h - dx sin h)``, ``scale * dz`` and 1; all zeros where ``j`` is -1.

    Args:
        points: ``[n_points, 3]``.
        values: ``[n_points, c]`` (c <= 32), same dtype as points.
        idx: ``[n_queries, k]`` int64 in [-1, n_points), e.g. ``radius_knn(...).idx``.
        queries: ``[n_queries, 3]``; headings: ``[n_queries]`` radians; same dtype as points.
        scale: a finite number multiplying the relative positions (e.g. 1 / search radius).

    Returns:
        ``[n_queries, k, c + 4]``. One Taichi pass instead of two gathers and a dozen
        elementwise torch ops; with grad mode on and an input that requires grad, the torch
        twin (:func:`hnr_taichi.reference.gather_relative`) runs instead, so it is
        differentiable w.r.t. points, values, queries and headings.

    Example:
        >>> nb = radius_knn(grid, samples, k=16, radius=0.2)
        >>> x = gather_relative(rgb_positions, rgb_colours, nb.idx, samples, headings, 5.0)
    """
    from ..kernels.gather import gather_relative as kernel

    pts = _checks.tensor("points", points, ndim=2, last=3, shape_doc="[n_points, 3]", finite=True)
    val = _checks.tensor("values", values, ndim=2, shape_doc="[n_points, c]", finite=True)
    if val.shape[0] != pts.shape[0] or val.shape[1] > MAX_CHANNELS:
        raise ValueError(
            f"values: expected shape [n_points, c] = [{pts.shape[0]}, c <= {MAX_CHANNELS}], "
            f"got {tuple(val.shape)}"
        )
    ix = _checks.tensor("idx", idx, ndim=2, shape_doc="[n_queries, k]", floating=False)
    if ix.dtype != torch.int64:
        raise TypeError(f"idx: expected dtype int64, got {ix.dtype}")
    q = _checks.tensor("queries", queries, ndim=2, last=3, shape_doc="[n_queries, 3]", finite=True)
    if q.shape[0] != ix.shape[0]:
        raise ValueError(
            f"queries: expected shape [n_queries, 3] = [{ix.shape[0]}, 3] (idx's rows), "
            f"got {tuple(q.shape)}"
        )
    h = _checks.tensor("headings", headings, ndim=1, shape_doc="[n_queries]", finite=True)
    if h.shape[0] != ix.shape[0]:
        raise ValueError(
            f"headings: expected shape [n_queries] = [{ix.shape[0]}], got {tuple(h.shape)}"
        )
    for name, x in (("values", val), ("queries", q), ("headings", h)):
        _checks.same_dtype(name, x, "points", pts)
    s = _checks.finite_float("scale", scale)
    if ix.numel():
        lo, hi = torch.aminmax(ix)
        if int(lo) < -1 or int(hi) >= pts.shape[0]:
            raise ValueError(
                f"idx: expected indices in [-1, {pts.shape[0]}) (-1 = missing), got "
                f"{int(lo)} .. {int(hi)}"
            )
    if torch.is_grad_enabled() and any(x.requires_grad for x in (pts, val, q, h)):
        from ..reference import gather_relative as twin

        return twin(pts, val, ix, q, h, s)
    if pts.shape[0] == 0:  # every neighbour is missing
        return pts.new_zeros((*ix.shape, val.shape[1] + 4))
    return kernel(
        ix.contiguous(),
        pts.detach().contiguous(),
        val.detach().contiguous(),
        q.detach().contiguous(),
        h.detach().contiguous(),
        s,
    )
