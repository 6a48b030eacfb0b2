"""An exact, cheaper evaluation of ``Linear(concat_k(g_k (+) q_k))`` (the MLPs' input layer).

With ``q_k = LN(W1 p_k + b1)`` (``p_k`` the 6-d relative geometry) and the input Linear split
per neighbour, ``W = [W_1 .. W_K]``::

    W (concat_k x_k) = sum_k W_k x_k,   x_k = g_k + q_k  (valid)  or  m (missing)

LayerNorm of an affine map of ``p`` is affine in ``p`` up to one scalar: with
``A = [W1 | b1]`` centred over its D rows (``A_c``) and ``p~ = [p, 1]``::

    q_k = gamma * (A_c p~) / sqrt(p~^T (A_c^T A_c / D) p~ + eps) + beta

so ``W_k q_k = (W_k diag(gamma) A_c) p~ / std_k + W_k beta``: a ``[width, 7]`` product per
neighbour instead of a ``D``-wide embedding, LayerNorm and ``D x width`` product. The feature
part ``W_k g`` is tabulated once per cloud point and summed with ``embedding_bag`` (weights:
the valid flags); the missing embedding and ``W_k beta`` enter through the small product. The result
equals the explicit path up to float rounding (a test pins it) and is differentiable w.r.t.
every parameter and the cloud features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .embedding import NeighborEncoder

__all__ = ["FusedTables", "fused_input_layer", "fused_tables"]


class FusedTables:
    """Per-call tables of :func:`fused_input_layer` (they depend on the parameters).

    Attributes:
        table: ``[n_points * K, width]``; row ``i * K + k`` is ``W_k g_i``.
        extra: ``[K * c, width]``: per neighbour slot, the rows that multiply its per-sample
            coefficients: ``W_k diag(gamma) A_c`` (7 rows, times ``p~ / std``) and ``W_k beta``
            (times valid) when q_k is used, then ``W_k m`` (times missing).
        quad: ``[7, 7]`` ``A_c^T A_c / D`` (None without q_k).
        eps: the LayerNorm's epsilon.
    """

    def __init__(self, table, extra, quad, eps, n_points, k):
        self.table = table
        self.extra = extra
        self.quad = quad
        self.eps = eps
        self.n_points = n_points
        self.k = k


def fused_tables(
    encoder: NeighborEncoder, linear: nn.Linear, features: torch.Tensor, k: int
) -> FusedTables:
    """Tables for ``linear`` (``K * D -> width``) after ``encoder`` on ``features [n, D]``."""
    n, d = features.shape
    width = linear.out_features
    w = linear.weight.view(width, k, d)  # W_k = w[:, k, :]
    w_dkw = w.permute(2, 1, 0).reshape(d, k * width)  # [D, K * width]
    table = (features @ w_dkw).view(n * k, width)
    rows = []  # per slot k: [c, width]
    quad = None
    eps = 0.0
    if encoder.use_pos_embedding:
        lin, norm = encoder.linear, encoder.norm
        a = torch.cat([lin.weight, lin.bias[:, None]], dim=1)  # [D, 7]
        a_c = a - a.mean(dim=0, keepdim=True)
        quad = a_c.T @ a_c / d  # [7, 7]
        gamma = norm.weight if norm.weight is not None else torch.ones_like(lin.bias)
        rows.append(torch.einsum("wkd,dj->kjw", w * gamma, a_c))  # [K, 7, width]
        if norm.bias is not None:
            rows.append(torch.einsum("wkd,d->kw", w, norm.bias)[:, None])  # [K, 1, width]
        else:
            rows.append(w.new_zeros(k, 1, width))
        eps = float(norm.eps)
    rows.append(torch.einsum("wkd,d->kw", w, encoder.missing)[:, None])  # [K, 1, width]
    extra = torch.cat([r.to(rows[-1].dtype) for r in rows], dim=1)
    return FusedTables(table, extra.reshape(-1, width), quad, eps, n, k)


def fused_input_layer(
    tables: FusedTables,
    linear: nn.Linear,
    idx: torch.Tensor,
    relative: torch.Tensor,
) -> torch.Tensor:
    """``linear(concat_k encoder(g_k, p_k))`` for ``idx [n, K]`` (-1 missing) and
    ``relative [n, K, 6]`` -> ``[n, width]``."""
    n, k = idx.shape
    valid = idx >= 0
    vf = valid.to(relative.dtype)
    if tables.n_points > 0:
        rows = idx.clamp(min=0) * k + torch.arange(k, device=idx.device)
        weights = vf.to(tables.table.dtype)
        out = F.embedding_bag(rows, tables.table, mode="sum", per_sample_weights=weights)
    else:
        out = tables.extra.new_zeros(n, tables.extra.shape[1])
    cols = []
    if tables.quad is not None:
        p = torch.cat([relative, relative.new_ones(n, k, 1)], dim=-1)  # [n, K, 7]
        quad = tables.quad.to(p.dtype)
        var = torch.einsum("nkj,ji,nki->nk", p, quad, p)
        inv = torch.rsqrt(var.clamp(min=0) + tables.eps) * vf
        cols += [p * inv[..., None], vf[..., None]]
    cols.append((1.0 - vf)[..., None])
    u = torch.cat(cols, dim=-1).reshape(n, tables.extra.shape[0])  # [n, K * c]
    out = out + u @ tables.extra.to(u.dtype)
    return out + linear.bias.to(out.dtype)
