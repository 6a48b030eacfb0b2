"""The HNR model: relative positional embedding, MLP_feature, MLP_rgbd, view and panorama
encoders, batched region rendering through the project's ops, and the pre-training losses.

Example:
    >>> from hnr_taichi.model import HNR, HNRConfig
    >>> model = HNR(HNRConfig.small())
    >>> regions, views, depth = model.render_views(cloud, poses)  # poses [n_views, 4, 4]
"""

from .config import PRECISIONS, HNRConfig
from .embedding import NeighborEncoder, gather_neighbors, ray_headings, relative_encoding
from .hnr import HNR, MODEL_NAME, PanoramaRender, RenderedViews, RGBDRender
from .losses import hnr_losses
from .networks import RGBDMLP, FeatureMLP, PanoramaEncoder, ViewEncoder
from .render import (
    PreparedCloud,
    PreparedRGBCloud,
    RayRender,
    prepare_cloud,
    prepare_rgb_cloud,
    render_feature_rays,
    render_rgbd_rays,
    sample_feature_rays,
)
from .synthetic import candidate_poses, random_feature_cloud
from .timing import StageTimer

__all__ = [
    "HNR",
    "MODEL_NAME",
    "PRECISIONS",
    "FeatureMLP",
    "HNRConfig",
    "NeighborEncoder",
    "PanoramaEncoder",
    "PanoramaRender",
    "PreparedCloud",
    "PreparedRGBCloud",
    "RGBDMLP",
    "RGBDRender",
    "RayRender",
    "RenderedViews",
    "StageTimer",
    "ViewEncoder",
    "candidate_poses",
    "gather_neighbors",
    "hnr_losses",
    "prepare_cloud",
    "prepare_rgb_cloud",
    "random_feature_cloud",
    "ray_headings",
    "relative_encoding",
    "render_feature_rays",
    "render_rgbd_rays",
    "sample_feature_rays",
]
