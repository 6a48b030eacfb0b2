"""Configuration of the HNR model: one frozen dataclass, with the paper's and a small preset."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .. import checks

__all__ = ["HNRConfig", "PRECISIONS"]

PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class HNRConfig:
    """Sizes and settings of :class:`hnr_taichi.model.HNR` (PAPER.md, steps 2-4 and 6).

    ``HNRConfig.paper()`` has the authors' sizes; ``HNRConfig.small()`` keeps the structure
    with smaller widths and depths for CPU training. The CLIP feature dimension
    (``feature_dim``) is the size of the cloud's features and of every predicted feature.
    """

    feature_dim: int = (
        512  # D: CLIP grid feature size (cloud features in, region/view features out)
    )
    grid_size: int = 7  # H = W: regions per side of a future view (one ray per region)
    hfov_deg: float = 90.0  # horizontal field of view of the rendered views, degrees
    k_neighbors: int = 4  # K: nearest cloud features per ray sample
    knn_radius: float = 1.0  # R: neighbour search radius, metres
    sample_radius: float = 1.0  # R_hat: a sample is kept only with a feature this close, metres
    n_samples: int = 256  # N: uniform samples per ray before sparse culling
    near: float = 0.0  # start of the sampled ray segment, metres from the camera
    far: float = 10.0  # end of the sampled ray segment, metres from the camera
    max_samples_per_ray: int | None = None  # keep at most this many samples per ray (authors: 8)
    # keep the this many densest samples of each ray, ranked by the authors' density proxy
    # 1 / (sum of the K neighbour distances), before MLP_feature and MLP_rgbd (None = all)
    densest_per_ray: int | None = None
    mlp_width: int = 512  # width of MLP_feature after its 2048 -> width input layer
    mlp_layers: int = 8  # hidden ReLU layers of MLP_feature
    view_dim: int = 512  # d_model of the view and panorama encoders (projected from/to D)
    view_layers: int = 4  # transformer layers of the view encoder
    view_heads: int = 8  # attention heads of the view and panorama encoders
    view_ffn: int = 2048  # feed-forward width of the view and panorama encoders
    dropout: float = 0.1  # dropout inside the transformers
    n_pano_views: int = 12  # views per predicted panorama (30 deg apart)
    pano_layers: int = 2  # transformer layers of the panorama encoder
    rgb_neighbors: int = 16  # nearest RGB points per sample for MLP_rgbd
    rgb_radius: float = 0.2  # search radius for the RGB points, metres
    rgbd_width: int = 256  # width of MLP_rgbd
    rgbd_layers: int = 4  # hidden ReLU layers of MLP_rgbd
    depth_resolution: int = 64  # side of the depth map rendered for the waypoint predictor
    alpha: float = 1.0  # weight of L_rgbd (colour MSE + depth L1)
    beta: float = 0.01  # weight of L_region (sum over supervised regions of 1 - cos)
    gamma: float = 0.01  # weight of L_view (1 - cos)
    depth_weight: float = 1.0  # weight of the depth L1 inside L_rgbd (0 = authors' code)
    use_pos_embedding: bool = True  # add the relative-position embedding q_k (ablation: False)
    mlp_chunk: int = 65536  # ray samples per MLP_feature call (bounds peak memory)
    precision: str = "fp32"  # "fp32" or "bf16" (torch.autocast for the MLPs and transformers)

    def __post_init__(self) -> None:
        for name in (
            "feature_dim",
            "grid_size",
            "n_samples",
            "mlp_width",
            "mlp_layers",
            "view_dim",
            "view_layers",
            "view_heads",
            "view_ffn",
            "n_pano_views",
            "pano_layers",
            "rgbd_width",
            "rgbd_layers",
            "depth_resolution",
            "mlp_chunk",
        ):
            checks.integer(name, getattr(self, name), minimum=1)
        for name in ("k_neighbors", "rgb_neighbors"):
            checks.integer(name, getattr(self, name), minimum=1, maximum=64)
        for name in ("max_samples_per_ray", "densest_per_ray"):
            if getattr(self, name) is not None:
                checks.integer(name, getattr(self, name), minimum=1)
        checks.number("hfov_deg", self.hfov_deg, above=0, below=180)
        for name in ("knn_radius", "sample_radius", "rgb_radius", "far"):
            checks.number(name, getattr(self, name), above=0)
        checks.number("near", self.near, minimum=0)
        if not self.near < self.far:
            raise ValueError(f"far: expected far > near, got near={self.near}, far={self.far}")
        for name in ("alpha", "beta", "gamma", "depth_weight"):
            checks.number(name, getattr(self, name), minimum=0)
        checks.number("dropout", self.dropout, minimum=0, below=1)
        checks.divisor("view_heads", self.view_heads, "view_dim", self.view_dim)
        checks.flag("use_pos_embedding", self.use_pos_embedding)
        checks.one_of("precision", self.precision, PRECISIONS)

    @property
    def cell_size(self) -> float:
        """Hash-grid cell size for the feature cloud: the larger of R and R_hat."""
        return max(self.knn_radius, self.sample_radius)

    @property
    def n_regions(self) -> int:
        """Regions (rays) per view, ``grid_size ** 2``."""
        return self.grid_size * self.grid_size

    @classmethod
    def paper(cls, **overrides: Any) -> HNRConfig:
        """The authors' sizes (PAPER.md): D 512, K 4 in 1 m, N 256 on [0, 10] m,
        MLP_feature 2048 -> 512 + LN -> 8 x 512 ReLU -> 513, view encoder 4 x (512, 8 heads,
        FFN 2048), panorama encoder 2 layers, MLP_rgbd with 16 RGB points in 0.2 m."""
        return dataclasses.replace(cls(), **overrides)

    @classmethod
    def small(cls, **overrides: Any) -> HNRConfig:
        """Same structure, smaller widths and depths, for CPU training (D stays 512)."""
        base = cls(
            n_samples=128,
            mlp_width=128,
            mlp_layers=3,
            view_dim=128,
            view_layers=2,
            view_heads=4,
            view_ffn=256,
            pano_layers=1,
            rgbd_width=64,
            rgbd_layers=2,
        )
        return dataclasses.replace(base, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields (for checkpoints and run folders)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HNRConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys are an error naming them."""
        if not isinstance(data, dict):
            raise TypeError(f"data: expected a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"data: unknown HNRConfig fields {unknown}")
        return cls(**data)
