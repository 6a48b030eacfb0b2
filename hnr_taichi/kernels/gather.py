"""Neighbour gather with the relative geometry in one pass (private; see ``ops.gather``)."""

import functools

import taichi as ti
import torch

from ._runtime import ensure_init

_TI_DTYPES = {torch.float32: ti.f32, torch.float64: ti.f64}


@functools.cache
def _gather_kernel(dtype: torch.dtype, c: int):
    """Kernel factory: per query and neighbour slot, ``c`` gathered values, the neighbour's
    position relative to the query rotated into the query's heading and scaled, and a valid
    flag; zeros where the neighbour is missing (index -1). One thread per query."""
    ensure_init()
    dt = _TI_DTYPES[dtype]

    @ti.kernel
    def _gather_relative(
        idx: ti.types.ndarray(dtype=ti.i64, ndim=2),
        points: ti.types.ndarray(dtype=dt, ndim=2),
        values: ti.types.ndarray(dtype=dt, ndim=2),
        queries: ti.types.ndarray(dtype=dt, ndim=2),
        headings: ti.types.ndarray(dtype=dt, ndim=1),
        scale: dt,
        out: ti.types.ndarray(dtype=dt, ndim=3),
    ):
        for i in range(idx.shape[0]):
            # the same expressions as the torch twin: d = p - q, then rotate by -heading
            co = ti.cos(headings[i])
            si = ti.sin(headings[i])
            for m in range(idx.shape[1]):
                j = idx[i, m]
                if j >= 0:
                    dx = points[j, 0] - queries[i, 0]
                    dy = points[j, 1] - queries[i, 1]
                    dz = points[j, 2] - queries[i, 2]
                    for z in ti.static(range(c)):
                        out[i, m, z] = values[j, z]
                    out[i, m, c] = (dx * co + dy * si) * scale
                    out[i, m, c + 1] = (dy * co - dx * si) * scale
                    out[i, m, c + 2] = dz * scale
                    out[i, m, c + 3] = 1.0
                else:
                    for z in ti.static(range(c + 4)):
                        out[i, m, z] = 0.0

    return _gather_relative


def gather_relative(idx, points, values, queries, headings, scale):
    """Run the kernel on contiguous inputs of one dtype; returns ``[n, k, c + 4]``."""
    n, k = idx.shape
    c = values.shape[1]
    out = torch.empty((n, k, c + 4), dtype=points.dtype, device=points.device)
    if n * k > 0:
        _gather_kernel(points.dtype, c)(idx, points, values, queries, headings, scale, out)
    return out
