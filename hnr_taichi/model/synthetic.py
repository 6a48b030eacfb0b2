"""Seeded synthetic feature clouds and future-view poses shaped like HNR's (tests, benchmark)."""

from __future__ import annotations

import math

import torch

from .. import geometry
from ..feature_cloud import FeatureCloud
from ..workloads import indoor_cloud

__all__ = ["candidate_poses", "random_feature_cloud"]


def random_feature_cloud(
    n_points: int,
    dim: int = 512,
    *,
    size: tuple[float, float, float] = (10.0, 10.0, 3.0),
    n_boxes: int = 12,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> FeatureCloud:
    """A cloud of ``n_points`` random unit features on the surfaces of a house-like box.

    Positions from :func:`hnr_taichi.workloads.indoor_cloud`; yaws uniform in [0, 2 pi);
    sizes in [0.05, 0.35] m (what ``(1 / 7) tan(45 deg) d`` gives for depths up to 2.5 m).
    """
    g = torch.Generator().manual_seed(seed)
    positions = indoor_cloud(n_points, size=size, n_boxes=n_boxes, seed=seed, dtype=dtype)
    features = torch.randn(n_points, dim, generator=g, dtype=dtype)
    features = features / features.norm(dim=1, keepdim=True).clamp(min=1e-12)
    yaw = torch.rand(n_points, generator=g, dtype=dtype) * (2.0 * math.pi)
    size_ = 0.05 + 0.3 * torch.rand(n_points, generator=g, dtype=dtype)
    return FeatureCloud(features, positions, yaw, size_)


def candidate_poses(
    positions: torch.Tensor | list,
    headings: torch.Tensor | list | None = None,
    n_views: int = geometry.N_VIEWS,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """``[n_cand * n_views, 4, 4]`` panorama poses at floor points ``positions [n_cand, 3]``."""
    p = torch.as_tensor(positions, dtype=torch.float64)
    h = torch.zeros(p.shape[0], dtype=torch.float64) if headings is None else headings
    poses = geometry.panorama_poses(p, torch.as_tensor(h, dtype=torch.float64), n_views=n_views)
    return poses.reshape(-1, 4, 4).to(dtype)
