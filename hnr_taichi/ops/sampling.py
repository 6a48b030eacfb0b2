"""Sparse ray sampling: uniform samples kept only where the cloud is within a radius."""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import _checks
from .neighbors import HashGrid, _check_grid, any_within, first_within, max_coordinate

MAX_SAMPLES = 2**31 - 2  # samples are addressed by int32 offsets downstream (composite)


class RaySamples(NamedTuple):
    """Packed samples (nerfacc layout) from :func:`sample_rays`.

    Fields:
        ray_indices: ``[n_samples]`` int64, non-decreasing ray of each sample.
        t: ``[n_samples]`` distance along the (normalised) ray; increasing within a ray.
        delta: ``[n_samples]`` bin width of each sample (``(far - near) / n_samples``).
        positions: ``[n_samples, 3]`` world positions ``origin + t * direction``.
        n_rays: number of rays (rays may keep no sample).
    """

    ray_indices: torch.Tensor
    t: torch.Tensor
    delta: torch.Tensor
    positions: torch.Tensor
    n_rays: int


def sample_times(
    near: float, far: float, n_samples: int, *, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """``[n_samples]`` bin centres ``near + (i + 0.5) * (far - near) / n_samples``.

    ``0 <= near < far`` finite, ``n_samples >= 1``, ``dtype`` float32 or float64.
    """
    near, far = _check_range(near, far)
    n_samples = _checks.positive_int("n_samples", n_samples, maximum=MAX_SAMPLES)
    if dtype not in _checks.FLOAT_DTYPES:
        raise TypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype!r}")
    if far >= torch.finfo(dtype).max:
        raise ValueError(
            f"far: expected a value < {torch.finfo(dtype).max:.3g} for {dtype}, got {far!r}"
        )
    step = (far - near) / n_samples
    i = torch.arange(n_samples, dtype=dtype, device=device)
    return near + (i + 0.5) * step


def _check_rays(origins: object, directions: object, grid: HashGrid):
    o = _checks.tensor("origins", origins, ndim=2, last=3, shape_doc="[n_rays, 3]", finite=True)
    d = _checks.tensor(
        "directions", directions, ndim=2, last=3, shape_doc="[n_rays, 3]", finite=True
    )
    if d.shape[0] != o.shape[0]:
        raise ValueError(
            f"directions: expected shape [n_rays, 3] with n_rays = {o.shape[0]} (as origins), "
            f"got {tuple(d.shape)}"
        )
    _checks.same_dtype("origins", o, "the grid's points", grid.points)
    _checks.same_dtype("directions", d, "the grid's points", grid.points)
    d = d.detach()
    if d.shape[0] == 0:
        return o.detach(), d
    scale = d.abs().amax(dim=1, keepdim=True)
    if not bool((scale > 0).all()):
        raise ValueError("directions: expected non-zero vectors, got a zero-length direction")
    unit = d / d.norm(dim=1, keepdim=True)
    # the squared norm of 1e30 overflows (of 1e-30 underflows): normalise such rays after
    # dividing by their largest component (the others keep the plain, reference formula)
    extreme = (scale < 1e-15) | (scale > 1e15)
    if bool(extreme.any()):
        scaled = d / scale
        unit = torch.where(extreme, scaled / scaled.norm(dim=1, keepdim=True), unit)
    return o.detach(), unit


def _check_range(near: object, far: object) -> tuple[float, float]:
    lo = _checks.finite_float("near", near)
    hi = _checks.finite_float("far", far)
    if lo < 0.0:
        raise ValueError(f"near: expected a value >= 0, got {near!r}")
    if not lo < hi:
        raise ValueError(f"far: expected far > near, got near={near!r}, far={far!r}")
    return lo, hi


def sample_rays(
    grid: HashGrid,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near: float,
    far: float,
    n_samples: int,
    radius: float,
    max_per_ray: int | None = None,
) -> RaySamples:
    """Uniform samples along rays, kept only where some point lies within ``radius``.

    Each ray gets ``n_samples`` bin centres on ``[near, far]``; a sample is kept exactly when
    the grid holds a point within ``radius`` of it (HNR's sparse sampling: samples with no
    feature nearby would render r = 0, sigma = 0 and are never fed to the MLP).

    Args:
        grid: from :func:`build_hash_grid`.
        origins: ``[n_rays, 3]`` ray origins.
        directions: ``[n_rays, 3]`` ray directions (normalised here; t is a distance).
        near, far: sampling range, 0 <= near < far.
        n_samples: uniform samples per ray before culling.
        radius: keep radius (the paper's R_hat = 1 m).
        max_per_ray: keep at most this many (the nearest to the origin) per ray; None = all.

    Returns:
        :class:`RaySamples` packed by ray, t increasing within each ray. Not differentiable.

    Example:
        >>> s = sample_rays(grid, o, d, near=0.0, far=10.0, n_samples=256, radius=1.0)
        >>> s.positions.shape[0] == s.t.shape[0]
        True
    """
    g = _check_grid(grid)
    o, d = _check_rays(origins, directions, g)
    lo, hi = _check_range(near, far)
    n = _checks.positive_int("n_samples", n_samples, maximum=MAX_SAMPLES)
    if o.shape[0] * n > MAX_SAMPLES:
        raise ValueError(
            f"n_samples: expected n_rays * n_samples <= {MAX_SAMPLES}, got {o.shape[0]} * {n}"
        )
    r = _checks.positive_float("radius", radius)
    cap = None if max_per_ray is None else _checks.positive_int("max_per_ray", max_per_ray)
    n_rays = o.shape[0]
    # every sample lies within |origin| + far of 0 (unit directions): check before sampling, so
    # that the error names the argument and not the op's internal queries
    limit = max_coordinate(o.dtype, g.cell_size)
    reach = _checks.magnitude("origins", o)
    if reach >= limit:
        raise ValueError(
            f"origins: coordinates up to {reach:.3g} are too large for the grid's cell_size "
            f"{g.cell_size:.3g} (|coordinate| must be < {limit:.3g})"
        )
    if reach + hi >= limit:
        raise ValueError(
            f"far: samples up to |origin| + far = {reach + hi:.3g} from 0 are too far for the "
            f"grid's cell_size {g.cell_size:.3g} (must be < {limit:.3g})"
        )
    t = sample_times(lo, hi, n, dtype=o.dtype, device=o.device)
    positions = o[:, None, :] + t[None, :, None] * d[:, None, :]
    if cap is None:
        keep = any_within(g, positions.reshape(-1, 3), r).reshape(n_rays, n)
    else:  # each ray stops testing at its cap-th kept sample
        keep = first_within(g, positions, r, cap)
    ray_indices, sample_idx = keep.nonzero(as_tuple=True)
    return RaySamples(
        ray_indices=ray_indices,
        t=t[sample_idx],
        delta=torch.full_like(t[sample_idx], (hi - lo) / n),
        positions=positions[ray_indices, sample_idx],
        n_rays=n_rays,
    )
