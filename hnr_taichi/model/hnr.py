"""The HNR module: render CLIP-aligned features, colour and depth of unseen future views."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from .. import checks, geometry
from ..checkpoint import load_checkpoint, save_checkpoint
from ..feature_cloud import FeatureCloud, RGBPointCloud
from ..ops import HashGrid, RaySamples
from .config import PRECISIONS, HNRConfig
from .embedding import NeighborEncoder
from .losses import hnr_losses
from .networks import RGBDMLP, FeatureMLP, PanoramaEncoder, ViewEncoder
from .render import (
    PreparedCloud,
    PreparedRGBCloud,
    prepare_cloud,
    prepare_rgb_cloud,
    render_feature_rays,
    render_rgbd_rays,
    sample_feature_rays,
)
from .timing import StageTimer, stage

__all__ = ["HNR", "MODEL_NAME", "PanoramaRender", "RGBDRender", "RenderedViews"]

logger = logging.getLogger(__name__)

MODEL_NAME = "hnr"


class RenderedViews(NamedTuple):
    """Output of :meth:`HNR.render`.

    Fields:
        regions: ``[n_views, H, W, D]`` encoded region features (view-encoder outputs,
            the ``R_hat`` that L_region supervises).
        views: ``[n_views, D]`` view features (the view token's output, ``V_hat``).
        depth: ``[n_views, H, W]`` rendered z-depth of each region ray (0 where empty).
        rendered: ``[n_views, H, W, D]`` composited region features before the view encoder.
        opacity: ``[n_views, H, W]`` accumulated opacity of each region ray.
        n_samples: ray samples that went through MLP_feature in total (an int): the kept
            samples, fewer with early ray termination.
    """

    regions: torch.Tensor
    views: torch.Tensor
    depth: torch.Tensor
    rendered: torch.Tensor
    opacity: torch.Tensor
    n_samples: int


class PanoramaRender(NamedTuple):
    """Output of :meth:`HNR.render_panoramas` for ``n_cand`` candidate locations.

    Fields: ``views [n_cand, 12, D]`` (view features), ``encoded [n_cand, 12, D]``
    (panorama-encoder outputs ``V_tilde``), ``candidate [n_cand, D]`` (their mean: the
    candidate node embedding), ``regions [n_cand, 12, H, W, D]``, ``depth [n_cand, 12, h, w]``
    (the feature branch's region depth, ``h, w = H, W``, or the RGB-D branch's
    ``depth_resolution`` image when asked for).
    """

    views: torch.Tensor
    encoded: torch.Tensor
    candidate: torch.Tensor
    regions: torch.Tensor
    depth: torch.Tensor


class RGBDRender(NamedTuple):
    """Output of :meth:`HNR.render_rgbd`: ``rgb [n_views, r, r, 3]`` in [0, 1],
    ``depth [n_views, r, r]`` z-depth in metres (0 = no return), ``opacity [n_views, r, r]``."""

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor


def _as_poses(poses: Any, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if isinstance(poses, torch.Tensor):
        m = poses.detach()
    else:
        try:
            m = torch.as_tensor(poses)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(
                f"poses: expected a [n_views, 4, 4] tensor, got {type(poses).__name__}"
            ) from exc
    if m.dim() != 3 or m.shape[1:] != (4, 4) or m.shape[0] == 0:
        raise ValueError(
            f"poses: expected shape [n_views, 4, 4], n_views >= 1, got {tuple(m.shape)}"
        )
    m = m.to(device=device, dtype=dtype)
    if not bool(torch.isfinite(m).all()):
        raise ValueError("poses: expected finite matrices, got NaN or inf")
    return m


class HNR(nn.Module):
    """Hierarchical neural radiance representation (PAPER.md, steps 2-4 and 6).

    Submodules: ``neighbor_encoder`` (q_k), ``feature_mlp`` (MLP_feature), ``view_encoder``,
    ``panorama_encoder``, and the RGB-D branch ``rgbd_encoder`` + ``rgbd_mlp`` (MLP_rgbd).
    Floating inputs are cast to the dtype of the parameters (float32 by default; ``.double()``
    for float64). With ``precision == "bf16"`` the MLPs and transformers run under
    ``torch.autocast(bfloat16)`` (compositing stays in the parameters' dtype).

    Example:
        >>> model = HNR(HNRConfig.small())
        >>> regions, views, depth = model.render_views(cloud, poses)  # poses [n_views, 4, 4]
    """

    def __init__(self, cfg: HNRConfig | None = None):
        super().__init__()
        if cfg is None:
            cfg = HNRConfig.paper()
        if not isinstance(cfg, HNRConfig):
            raise TypeError(f"cfg: expected an HNRConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        d = cfg.feature_dim
        self.neighbor_encoder = NeighborEncoder(d, cfg.use_pos_embedding)
        self.feature_mlp = FeatureMLP(d, cfg.k_neighbors, cfg.mlp_width, cfg.mlp_layers)
        self.view_encoder = ViewEncoder(cfg)
        self.panorama_encoder = PanoramaEncoder(cfg)
        self.rgbd_encoder = NeighborEncoder(d, cfg.use_pos_embedding)
        self.rgbd_mlp = RGBDMLP(
            d, cfg.k_neighbors, cfg.rgb_neighbors, cfg.rgbd_width, cfg.rgbd_layers
        )
        self._precision = "fp32"
        self.set_precision(cfg.precision)

    # ------------------------------------------------------------------ settings
    @property
    def precision(self) -> str:
        """``"fp32"`` or ``"bf16"`` (autocast for the MLPs and transformers)."""
        return self._precision

    def set_precision(self, precision: str) -> HNR:
        """Switch between ``"fp32"`` and ``"bf16"``; returns self."""
        checks.one_of("precision", precision, PRECISIONS)
        if precision == "bf16":
            from ..clip import bf16_supported

            if not bf16_supported(self._device):
                logger.warning(
                    "precision 'bf16': %s has no bfloat16 matrix instructions; autocast "
                    "still works but is likely slower than fp32",
                    self._device,
                )
        self._precision = precision
        return self

    @property
    def _device(self) -> torch.device:
        return self.feature_mlp.output.weight.device

    @property
    def _dtype(self) -> torch.dtype:
        return self.feature_mlp.output.weight.dtype

    def _bf16(self) -> bool:
        return self._precision == "bf16"

    def _autocast(self):
        if not self._bf16():
            return contextlib.nullcontext()
        return torch.autocast(self._device.type, dtype=torch.bfloat16)

    def with_k_neighbors(self, k: int) -> HNR:
        """A copy of this model that uses only the ``k <= K`` nearest features at inference
        (``K = cfg.k_neighbors``, the number it was trained with); ``self`` when ``k == K``.

        The slots ``k + 1 .. K`` of the trained model are treated as missing neighbours: their
        contribution to the first layer (the learned "missing" embedding through their weight
        columns) is folded into the bias, so the copy computes exactly what the trained model
        computes when only ``k`` features lie within the radius. ``k > K`` needs a model
        trained with that K.

        Raises:
            ValueError: ``k`` is not in ``[1, K]``.
        """
        big = self.cfg.k_neighbors
        if not 1 <= k <= big:
            raise ValueError(f"k: expected 1 <= k <= {big} (the model's K), got {k}")
        if k == big:
            return self
        cfg = dataclasses.replace(self.cfg, k_neighbors=k)
        small = HNR(cfg).to(self._dtype)
        state = {key: value.clone() for key, value in self.state_dict().items()}
        d = self.cfg.feature_dim
        for layer, encoder in (
            ("feature_mlp.input", "neighbor_encoder"),
            ("rgbd_mlp.feature_input", "rgbd_encoder"),
        ):
            w = state[f"{layer}.weight"]  # [width, K * D]
            missing = state[f"{encoder}.missing"]  # [D]
            drop = w[:, k * d :].reshape(w.shape[0], big - k, d)
            state[f"{layer}.bias"] = state[f"{layer}.bias"] + (drop @ missing).sum(1)
            state[f"{layer}.weight"] = w[:, : k * d].contiguous()
        small.load_state_dict(state)
        small.set_precision(self.precision)
        return small.eval()

    def prepare(self, cloud: FeatureCloud, grid: HashGrid | None = None) -> PreparedCloud:
        """The cloud cast to the model's dtype / device with its grid (reusable across calls)."""
        return prepare_cloud(cloud, self.cfg, self._dtype, self._device, grid)

    # ------------------------------------------------------------------ rendering
    def _view_rays(
        self, m: torch.Tensor, timer: StageTimer | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One ray per region of each view ``m [n_views, 4, 4]``: ``origins [n_rays, 3]``,
        unit ``directions [n_rays, 3]`` and ``cos [n_views, H, W]`` (distance -> z-depth)."""
        g = self.cfg.grid_size
        with stage(timer, "rays"):
            origins, dirs = geometry.camera_rays(m, g, g, self.cfg.hfov_deg, normalize=True)
            cos = (dirs * m[:, None, None, :3, 2]).sum(-1)
            return origins.reshape(-1, 3).contiguous(), dirs.reshape(-1, 3).contiguous(), cos

    def sample(
        self,
        cloud: FeatureCloud | PreparedCloud,
        poses: Any,
        grid: HashGrid | None = None,
        *,
        max_samples_per_ray: int | None = None,
    ) -> RaySamples:
        """The kept ray samples of :meth:`render` for the same arguments (its sampling stage).

        Their ``positions [n_samples, 3]`` are the queries of the renderer's neighbour search,
        ``radius_knn(grid, positions, cfg.k_neighbors, cfg.knn_radius)``; rays are ordered by
        view, then region row-major (``n_rays = n_views * H * W``). Not differentiable.
        """
        cfg = self.cfg
        pc = prepare_cloud(cloud, cfg, self._dtype, self._device, grid)
        origins, dirs, _ = self._view_rays(_as_poses(poses, self._dtype, self._device))
        cap = cfg.max_samples_per_ray if max_samples_per_ray is None else max_samples_per_ray
        return sample_feature_rays(pc, origins, dirs, cfg, max_per_ray=cap)

    def render(
        self,
        cloud: FeatureCloud | PreparedCloud,
        poses: Any,
        grid: HashGrid | None = None,
        *,
        max_samples_per_ray: int | None = None,
        fused: bool = True,
        early_termination: float | None = None,
        termination_round: int = 16,
        timer: StageTimer | None = None,
    ) -> RenderedViews:
        """Render ``H x W`` region features and the view features of future views.

        All rays of all views go through one call of each op (sampling, neighbours,
        compositing); the MLP runs over the kept samples in chunks of ``cfg.mlp_chunk``.

        Args:
            cloud: the feature cloud (``D = cfg.feature_dim``), or :meth:`prepare`'s result.
            poses: ``[n_views, 4, 4]`` camera-to-world of the future views (OpenCV axes).
            grid: a prebuilt hash grid of the cloud (else built here).
            max_samples_per_ray: override of ``cfg.max_samples_per_ray``.
            fused: the exact fast path (default: the fused input layer, and the rays
                composite MLP_feature's last hidden layer before its latent rows) or the
                explicit path (every sample's latent composited; the reference).
            early_termination: None (default) = every kept sample through MLP_feature. A
                transmittance threshold in (0, 1), e.g. 1e-3 = early ray termination, for
                inference only: each ray's kept samples are evaluated front to back,
                ``termination_round`` per ray per round, and a ray is dropped once its
                transmittance is below the threshold. Per ray, ``rendered`` then differs from
                the exact render by at most the threshold times the largest ``|r_n|`` of the
                dropped samples, ``depth`` by the threshold times ``cfg.far`` and ``opacity`` by
                the threshold (see :func:`render_feature_rays`); ``n_samples`` counts the
                samples evaluated.
            termination_round: samples per ray per round of early termination.
            timer: optional :class:`StageTimer` for a per-stage breakdown.

        Returns:
            :class:`RenderedViews`. Differentiable w.r.t. the parameters (without
            ``early_termination``). An empty cloud or a ray with no feature within ``R_hat``
            renders zeros (never NaN).

        Raises:
            ValueError: ``early_termination`` outside (0, 1), ``termination_round`` < 1, or
                ``early_termination`` with grad mode on and parameters that require grad
                (call it under ``torch.no_grad()``).
        """
        cfg = self.cfg
        pc = prepare_cloud(cloud, cfg, self._dtype, self._device, grid)
        m = _as_poses(poses, self._dtype, self._device)
        n_views, g = m.shape[0], cfg.grid_size
        origins, dirs, cos = self._view_rays(m, timer)
        cap = cfg.max_samples_per_ray if max_samples_per_ray is None else max_samples_per_ray
        rays = render_feature_rays(
            pc,
            origins,
            dirs,
            self.neighbor_encoder,
            self.feature_mlp,
            cfg,
            bf16=self._bf16(),
            max_per_ray=cap,
            fused=fused,
            early_termination=early_termination,
            termination_round=termination_round,
            timer=timer,
        )
        rendered = rays.values.reshape(n_views, cfg.n_regions, cfg.feature_dim)
        with stage(timer, "view_encoder"), self._autocast():
            regions, views = self.view_encoder(rendered)
        regions = regions.to(self._dtype).reshape(n_views, g, g, cfg.feature_dim)
        return RenderedViews(
            regions=regions,
            views=views.to(self._dtype),
            depth=rays.depth.reshape(n_views, g, g) * cos,
            rendered=rendered.reshape(n_views, g, g, cfg.feature_dim),
            opacity=rays.opacity.reshape(n_views, g, g),
            n_samples=rays.n_samples,
        )

    def render_views(
        self, cloud: FeatureCloud | PreparedCloud, poses: Any, grid: HashGrid | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(regions [n_views, H, W, D], views [n_views, D], depth [n_views, H, W])``;
        see :meth:`render`."""
        out = self.render(cloud, poses, grid)
        return out.regions, out.views, out.depth

    forward = render_views

    def encode_panorama(self, views: torch.Tensor) -> torch.Tensor:
        """Panorama encoder: ``views [batch, 12, D]`` -> ``V_tilde [batch, 12, D]``."""
        with self._autocast():
            out = self.panorama_encoder(views.to(self._dtype))
        return out.to(self._dtype)

    def render_panoramas(
        self,
        cloud: FeatureCloud | PreparedCloud,
        positions: Any,
        headings: Any,
        grid: HashGrid | None = None,
        *,
        depth_resolution: int | None = None,
        rgb_cloud: RGBPointCloud | PreparedRGBCloud | None = None,
        timer: StageTimer | None = None,
    ) -> PanoramaRender:
        """Predict the 12-view panoramas at ``n_cand`` candidate locations in one batch.

        Args:
            positions: ``[n_cand, 3]`` floor points (cameras sit ``CAMERA_HEIGHT`` above).
            headings: ``[n_cand]`` heading of view 0 of each panorama (radians).
            depth_resolution: None (default): ``depth`` is the feature branch's ``H x W``
                region depth (density of MLP_feature, which no loss supervises). An int: the
                12 views' depth images of this side from the RGB-D branch (:meth:`render_rgbd`,
                MLP_rgbd, trained with the depth L1), all candidates in one call: the paper's
                depth for the waypoint predictor in navigation.
            rgb_cloud: the observed RGB points for the RGB-D branch (as in pre-training;
                None renders from the features alone, which pre-training never did).
            timer: optional :class:`StageTimer`: the feature branch's stages, ``pano_encoder``
                and the RGB-D branch's stages (prefixed ``rgbd/``).
        """
        cfg = self.cfg
        p = torch.as_tensor(positions, dtype=torch.float64)
        if p.dim() != 2 or p.shape[1] != 3:
            raise ValueError(f"positions: expected shape [n_cand, 3], got {tuple(p.shape)}")
        h = torch.as_tensor(headings, dtype=torch.float64).reshape(-1)
        if h.shape[0] != p.shape[0]:
            raise ValueError(f"headings: expected shape [{p.shape[0]}], got {tuple(h.shape)}")
        r = depth_resolution
        if r is not None:
            r = checks.integer(
                "depth_resolution", r, minimum=1, what="None or an int >= 1", wrong_type=ValueError
            )
        poses = geometry.panorama_poses(p, h, n_views=cfg.n_pano_views)  # [n_cand, 12, 4, 4]
        n_cand, n_v = poses.shape[:2]
        with stage(timer, "prepare"):
            pc = prepare_cloud(cloud, cfg, self._dtype, self._device, grid)
        out = self.render(pc, poses.reshape(-1, 4, 4), timer=timer)
        views = out.views.reshape(n_cand, n_v, -1)
        with stage(timer, "pano_encoder"):
            encoded = self.encode_panorama(views)
        g = cfg.grid_size
        if depth_resolution is None:
            depth = out.depth.reshape(n_cand, n_v, g, g)
        else:
            rgbd = self.render_rgbd(
                pc,
                rgb_cloud,
                poses.reshape(-1, 4, 4),
                resolution=depth_resolution,
                timer=None if timer is None else timer.prefixed("rgbd/"),
            )
            depth = rgbd.depth.reshape(n_cand, n_v, depth_resolution, depth_resolution)
        return PanoramaRender(
            views=views,
            encoded=encoded,
            candidate=encoded.mean(1),
            regions=out.regions.reshape(n_cand, n_v, g, g, -1),
            depth=depth,
        )

    def render_rgbd(
        self,
        cloud: FeatureCloud | PreparedCloud,
        rgb_cloud: RGBPointCloud | PreparedRGBCloud | None,
        poses: Any,
        resolution: int | None = None,
        grid: HashGrid | None = None,
        *,
        fused: bool = True,
        timer: StageTimer | None = None,
    ) -> RGBDRender:
        """Render colour and z-depth images through MLP_rgbd.

        Args:
            cloud: the feature cloud (its grid decides which samples are kept).
            rgb_cloud: RGB points lifted from RGB-D (None: features only, e.g. navigation).
            poses: ``[n_views, 4, 4]`` camera-to-world.
            resolution: image side (default ``cfg.depth_resolution``, 64 for waypoints).

        Returns:
            :class:`RGBDRender`. Differentiable w.r.t. the RGB-D branch's parameters.
        """
        cfg = self.cfg
        r = cfg.depth_resolution if resolution is None else resolution
        r = checks.integer("resolution", r, minimum=1, wrong_type=ValueError)
        pc = prepare_cloud(cloud, cfg, self._dtype, self._device, grid)
        rgb = prepare_rgb_cloud(rgb_cloud, cfg, self._dtype, self._device)
        m = _as_poses(poses, self._dtype, self._device)
        n_views = m.shape[0]
        origins, dirs = geometry.camera_rays(m, r, r, cfg.hfov_deg, normalize=True)
        cos = (dirs * m[:, None, None, :3, 2]).sum(-1)
        rays = render_rgbd_rays(
            pc,
            rgb,
            origins.reshape(-1, 3).contiguous(),
            dirs.reshape(-1, 3).contiguous(),
            self.rgbd_encoder,
            self.rgbd_mlp,
            cfg,
            bf16=self._bf16(),
            max_per_ray=cfg.max_samples_per_ray,
            fused=fused,
            timer=timer,
        )
        return RGBDRender(
            rgb=rays.values.reshape(n_views, r, r, 3),
            depth=rays.depth.reshape(n_views, r, r) * cos,
            opacity=rays.opacity.reshape(n_views, r, r),
        )

    # ------------------------------------------------------------------ losses
    def losses(self, **terms: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """:func:`hnr_taichi.model.hnr_losses` with this model's config (weights)."""
        return hnr_losses(self.cfg, **terms)

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str | os.PathLike, extra: Any = None, **state: Any) -> Path:
        """Write an ``"hnr"`` checkpoint (config + ``state_dict`` + any extra ``state``)."""
        return save_checkpoint(
            path, MODEL_NAME, self.cfg, {"model": self.state_dict(), **state}, extra=extra
        )

    @classmethod
    def load(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> HNR:
        """Rebuild a model from :meth:`save`'s file (refuses another model's checkpoint)."""
        ckpt = load_checkpoint(path, expected_model=MODEL_NAME, map_location=map_location)
        try:
            cfg = HNRConfig.from_dict(dict(ckpt.config))
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"checkpoint file {str(path)!r} has an invalid HNRConfig: {exc}"
            ) from exc
        model = cls(cfg)
        try:
            model.load_state_dict(ckpt.state["model"])
        except (KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(
                f"checkpoint file {str(path)!r}: its weights do not fit its HNRConfig ({exc})"
            ) from exc
        return model
