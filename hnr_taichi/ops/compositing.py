"""Differentiable volume-rendering compositing over packed or dense samples."""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import _checks

MAX_RAYS = 2**31 - 2  # ray ranges are int32 offsets [n_rays + 1]


class Composite(NamedTuple):
    """Result of :func:`composite`. All fields are differentiable w.r.t. sigmas and values.

    Fields:
        values: ``[n_rays, c]`` accumulated values ``sum_i w_i v_i``.
        weights: ``[n_samples]`` (dense: ``[n_rays, n_samples]``),
            ``w_i = T_i (1 - exp(-sigma_i delta_i))``.
        transmittance: same shape as weights, exclusive ``T_i = exp(-sum_{j<i} sigma_j delta_j)``.
        opacity: ``[n_rays]`` ``sum_i w_i``.
        depth: ``[n_rays]`` ``sum_i w_i t_i`` when t was given, else None.
    """

    values: torch.Tensor
    weights: torch.Tensor
    transmittance: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor | None


def _check_size(sigmas: torch.Tensor) -> None:
    if sigmas.numel() > MAX_RAYS:
        raise ValueError(
            f"sigmas: expected at most {MAX_RAYS} samples (int32 offsets), got {sigmas.numel()}"
        )


def _broadcast(name: str, x: torch.Tensor, shape: tuple[int, ...], doc: str) -> torch.Tensor:
    try:
        return x.expand(shape)
    except RuntimeError:
        raise ValueError(f"{name}: expected shape {doc}, got {tuple(x.shape)}") from None


def composite(
    sigmas: torch.Tensor,
    values: torch.Tensor,
    deltas: torch.Tensor,
    ray_indices: torch.Tensor | None = None,
    n_rays: int | None = None,
    t: torch.Tensor | None = None,
) -> Composite:
    """Volume-rendering compositing (exclusive transmittance), Taichi forward and backward.

    Packed layout (nerfacc): ``sigmas [n_samples]``, ``values [n_samples, c]``,
    ``deltas [n_samples]``, ``ray_indices [n_samples]`` int (non-decreasing, < n_rays),
    ``n_rays``, optional ``t [n_samples]`` for depth. Dense layout: ``ray_indices=None``,
    ``sigmas [n_rays, n_samples]``, ``values [n_rays, n_samples, c]``, ``deltas`` and ``t``
    broadcastable to ``[n_rays, n_samples]``; weights and transmittance come back dense.

    Differentiable w.r.t. ``sigmas`` (>= 0) and ``values``; deltas and t are constants.

    Example:
        >>> out = composite(sigmas, feats, s.delta, s.ray_indices, s.n_rays, t=s.t)
        >>> out.values.shape
        torch.Size([n_rays, c])
    """
    from ..kernels.compositing import composite_packed

    if ray_indices is None:
        sig = _checks.tensor("sigmas", sigmas, ndim=2, shape_doc="[n_rays, n_samples]")
        shape = tuple(sig.shape)
        _check_size(sig)
        val = _checks.tensor("values", values, ndim=3, shape_doc="[n_rays, n_samples, c]")
        if tuple(val.shape[:2]) != shape:
            raise ValueError(
                f"values: expected shape [n_rays, n_samples, c] = [{shape[0]}, {shape[1]}, c], "
                f"got {tuple(val.shape)}"
            )
        dl = _checks.tensor("deltas", deltas, shape_doc="broadcastable to [n_rays, n_samples]")
        dl = _broadcast("deltas", dl, shape, "broadcastable to [n_rays, n_samples]")
        if n_rays is not None and n_rays != shape[0]:
            raise ValueError(f"n_rays: expected {shape[0]} (sigmas.shape[0]) or None, got {n_rays}")
        tt = None
        if t is not None:
            tt = _checks.tensor("t", t, shape_doc="broadcastable to [n_rays, n_samples]")
            tt = _broadcast("t", tt, shape, "broadcastable to [n_rays, n_samples]").reshape(-1)
        for name, x in (("values", val), ("deltas", dl), ("t", tt)):
            if x is not None:
                _checks.same_dtype(name, x, "sigmas", sig)
        n_r, n_s = shape
        out = composite_packed(
            sig.reshape(-1),
            val.reshape(n_r * n_s, val.shape[2]),
            dl.reshape(-1),
            tt,
            n_r,
            samples_per_ray=n_s,
        )
        vals, w, trans, opacity, depth = out
        return Composite(
            vals, w.reshape(shape), trans.reshape(shape), opacity, depth if t is not None else None
        )

    sig = _checks.tensor("sigmas", sigmas, ndim=1, shape_doc="[n_samples]")
    n = sig.shape[0]
    _check_size(sig)
    val = _checks.tensor("values", values, ndim=2, shape_doc="[n_samples, c]")
    if val.shape[0] != n:
        raise ValueError(
            f"values: expected shape [n_samples, c] with n_samples = {n}, got {tuple(val.shape)}"
        )
    dl = _checks.tensor("deltas", deltas, ndim=1, shape_doc="[n_samples]")
    if dl.shape[0] != n:
        raise ValueError(f"deltas: expected shape [n_samples] = [{n}], got {tuple(dl.shape)}")
    ri = _checks.tensor("ray_indices", ray_indices, ndim=1, shape_doc="[n_samples]", floating=False)
    if ri.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"ray_indices: expected dtype int32 or int64, got {ri.dtype}")
    if ri.shape[0] != n:
        raise ValueError(f"ray_indices: expected shape [n_samples] = [{n}], got {tuple(ri.shape)}")
    n_r = (
        _checks.nonnegative_int("n_rays", n_rays, maximum=MAX_RAYS) if n_rays is not None else None
    )
    if n_r is None:
        raise ValueError(
            "n_rays: expected an int >= 0 with packed samples (ray_indices given), got None"
        )
    for name, x in (("values", val), ("deltas", dl)):
        _checks.same_dtype(name, x, "sigmas", sig)
    tt = None
    if t is not None:
        tt = _checks.tensor("t", t, ndim=1, shape_doc="[n_samples]")
        if tt.shape[0] != n:
            raise ValueError(f"t: expected shape [n_samples] = [{n}], got {tuple(tt.shape)}")
        _checks.same_dtype("t", tt, "sigmas", sig)
    # the kernel finds each ray's range and checks the order and range of the indices
    vals, w, trans, opacity, depth = composite_packed(sig, val, dl, tt, n_r, ray_indices=ri)
    return Composite(vals, w, trans, opacity, depth if t is not None else None)
