"""HNR pre-training losses: L_region, L_view and L_rgbd (PAPER.md, steps 3-4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import HNRConfig

__all__ = ["hnr_losses"]


def _check_pair(name: str, pred: torch.Tensor, target: torch.Tensor) -> None:
    if not isinstance(pred, torch.Tensor) or not isinstance(target, torch.Tensor):
        raise TypeError(f"{name}: expected torch tensors for the prediction and the target")
    if pred.shape != target.shape:
        raise ValueError(
            f"{name}: expected the target's shape {tuple(pred.shape)} (the prediction's), "
            f"got {tuple(target.shape)}"
        )


def _cos_distance(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - cos`` over the last axis, in float32; a zero vector gives 1, never NaN."""
    return 1.0 - F.cosine_similarity(pred.float(), target.float(), dim=-1, eps=1e-8)


def hnr_losses(
    cfg: HNRConfig,
    *,
    pred_regions: torch.Tensor | None = None,
    target_regions: torch.Tensor | None = None,
    region_mask: torch.Tensor | None = None,
    pred_views: torch.Tensor | None = None,
    target_views: torch.Tensor | None = None,
    pred_rgb: torch.Tensor | None = None,
    target_rgb: torch.Tensor | None = None,
    pred_depth: torch.Tensor | None = None,
    target_depth: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The terms and the total ``alpha L_rgbd + beta L_region + gamma L_view``.

    Args:
        cfg: weights ``alpha``, ``beta``, ``gamma`` and ``depth_weight``.
        pred_regions, target_regions: ``[n_views, H, W, D]`` (or ``[n_views, n_regions, D]``)
            predicted (encoded) region features and CLIP embeddings of crops of the real views.
        region_mask: bool, ``pred_regions.shape[:-1]``: the supervised regions (the paper: 8
            random ones per view); None = all.
        pred_views, target_views: ``[n_views, D]`` predicted and real view embeddings.
        pred_rgb, target_rgb: ``[..., 3]`` rendered and real colours in [0, 1].
        pred_depth, target_depth: ``[...]`` rendered and real depth (metres); pixels with
            target 0 (no return) or non-finite are not supervised.

    Returns:
        A dict of scalar tensors: ``region`` (sum of ``1 - cos`` over the supervised regions of
        a view, averaged over views), ``view`` (mean ``1 - cos``), ``rgb`` (colour MSE),
        ``depth`` (masked L1), ``rgbd`` (``rgb + depth_weight * depth``) and ``total``. A term
        whose inputs are None is 0 (and adds nothing).
    """
    if not isinstance(cfg, HNRConfig):
        raise TypeError(f"cfg: expected an HNRConfig, got {type(cfg).__name__}")
    device = next(
        (
            t.device
            for t in (pred_regions, pred_views, pred_rgb, pred_depth)
            if isinstance(t, torch.Tensor)
        ),
        torch.device("cpu"),
    )
    zero = torch.zeros((), device=device)
    out = {"region": zero, "view": zero, "rgb": zero, "depth": zero}
    if (pred_regions is None) != (target_regions is None):
        raise ValueError("target_regions: expected it together with pred_regions")
    if pred_regions is not None:
        _check_pair("target_regions", pred_regions, target_regions)
        dist = _cos_distance(pred_regions, target_regions)  # [n_views, ...]
        if region_mask is not None:
            if not isinstance(region_mask, torch.Tensor) or region_mask.shape != dist.shape:
                raise ValueError(
                    f"region_mask: expected a bool tensor of shape {tuple(dist.shape)}, got "
                    f"{getattr(region_mask, 'shape', type(region_mask).__name__)}"
                )
            dist = dist * region_mask.to(dist.dtype)
        n_views = max(1, dist.shape[0])
        out["region"] = dist.sum() / n_views
    if (pred_views is None) != (target_views is None):
        raise ValueError("target_views: expected it together with pred_views")
    if pred_views is not None:
        _check_pair("target_views", pred_views, target_views)
        dist = _cos_distance(pred_views, target_views)
        out["view"] = dist.mean() if dist.numel() else zero
    if (pred_rgb is None) != (target_rgb is None):
        raise ValueError("target_rgb: expected it together with pred_rgb")
    if pred_rgb is not None:
        _check_pair("target_rgb", pred_rgb, target_rgb)
        if pred_rgb.numel():
            out["rgb"] = F.mse_loss(pred_rgb.float(), target_rgb.float())
    if (pred_depth is None) != (target_depth is None):
        raise ValueError("target_depth: expected it together with pred_depth")
    if pred_depth is not None:
        _check_pair("target_depth", pred_depth, target_depth)
        tgt = target_depth.float()
        valid = torch.isfinite(tgt) & (tgt > 0)
        if bool(valid.any()):
            diff = (pred_depth.float() - torch.where(valid, tgt, torch.zeros_like(tgt))).abs()
            out["depth"] = diff[valid].mean()
    out["rgbd"] = out["rgb"] + cfg.depth_weight * out["depth"]
    out["total"] = cfg.alpha * out["rgbd"] + cfg.beta * out["region"] + cfg.gamma * out["view"]
    return out
