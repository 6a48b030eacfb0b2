"""Rotation-invariant relative encoding of a ray sample's neighbours (PAPER.md, step 2)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["NeighborEncoder", "gather_neighbors", "relative_encoding", "ray_headings"]


def ray_headings(directions: torch.Tensor) -> torch.Tensor:
    """Heading Theta (yaw, radians CCW from +x) of rays ``directions [n_rays, 3]`` -> ``[n_rays]``.

    A vertical ray (no horizontal component) gets heading 0.
    """
    return torch.atan2(directions[..., 1], directions[..., 0])


def relative_encoding(
    sample_positions: torch.Tensor,
    sample_headings: torch.Tensor,
    neighbor_positions: torch.Tensor,
    neighbor_yaw: torch.Tensor | None = None,
    neighbor_size: torch.Tensor | None = None,
) -> torch.Tensor:
    """Neighbour geometry in the frame of the sample's ray heading.

    With ``(dx, dy, dz) = P_k - P_n`` and the ray heading ``Theta_n``::

        x = dx cos Theta_n + dy sin Theta_n
        y = dy cos Theta_n - dx sin Theta_n
        z = dz

    followed (when yaw and size are given) by ``sin(theta_k - Theta_n)``,
    ``cos(theta_k - Theta_n)`` and ``s_k``. Rotating the scene and the rays together about
    the z axis leaves the result unchanged (the authors' code got this wrong).

    Args:
        sample_positions: ``[n_samples, 3]`` ray-sample positions P_n.
        sample_headings: ``[n_samples]`` heading Theta_n of each sample's ray.
        neighbor_positions: ``[n_samples, k, 3]`` neighbour positions P_k.
        neighbor_yaw: ``[n_samples, k]`` neighbour orientations theta_k, or None.
        neighbor_size: ``[n_samples, k]`` neighbour sizes s_k, or None.

    Returns:
        ``[n_samples, k, 6]`` (``[n_samples, k, 3]`` without yaw and size). Differentiable.
    """
    d = neighbor_positions - sample_positions[:, None, :]
    c = torch.cos(sample_headings)[:, None]
    s = torch.sin(sample_headings)[:, None]
    x = d[..., 0] * c + d[..., 1] * s
    y = d[..., 1] * c - d[..., 0] * s
    parts = [x, y, d[..., 2]]
    if neighbor_yaw is not None:
        rel = neighbor_yaw - sample_headings[:, None]
        parts += [torch.sin(rel), torch.cos(rel)]
    if neighbor_size is not None:
        parts.append(neighbor_size)
    return torch.stack(parts, dim=-1)


def gather_neighbors(values: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gather ``values [n_points, ...]`` at ``idx [n_queries, k]`` (-1 = missing).

    Returns ``gathered [n_queries, k, ...]`` (zeros where missing) and ``valid [n_queries, k]``.
    Safe for an empty cloud (everything missing).
    """
    valid = idx >= 0
    if values.shape[0] == 0:
        shape = (*idx.shape, *values.shape[1:])
        return values.new_zeros(shape), valid
    out = values[idx.clamp(min=0)]
    mask = valid.reshape(*valid.shape, *([1] * (values.dim() - 1)))
    return out * mask.to(out.dtype), valid


class NeighborEncoder(nn.Module):
    """``g_k (+) q_k`` per neighbour: its feature plus ``q_k = LN(W1 [P_rel, theta_rel, s_k])``.

    A missing neighbour (index -1) becomes a learned "missing" embedding instead (no feature,
    no geometry), so empty slots never produce NaN and the MLP can tell them apart.

    Args:
        feature_dim: D, the size of the cloud's features and of ``q_k``.
        use_pos_embedding: False drops ``q_k`` (the paper's "without positional embeddings").
    """

    def __init__(self, feature_dim: int, use_pos_embedding: bool = True):
        super().__init__()
        self.feature_dim = feature_dim
        self.use_pos_embedding = use_pos_embedding
        self.linear = nn.Linear(6, feature_dim)
        self.norm = nn.LayerNorm(feature_dim)
        self.missing = nn.Parameter(torch.zeros(feature_dim))
        nn.init.normal_(self.missing, std=0.02)

    def forward(
        self, features: torch.Tensor, relative: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """``features [n, k, D]``, ``relative [n, k, 6]``, ``valid [n, k]`` -> ``[n, k, D]``."""
        x = features
        if self.use_pos_embedding:
            x = x + self.norm(self.linear(relative))
        missing = self.missing.to(x.dtype).expand_as(x)
        return torch.where(valid[..., None], x, missing)
