"""hnr_taichi: HNR feature rendering with Taichi kernels bridged to PyTorch autograd."""

from .checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from .ops import (
    Composite,
    HashGrid,
    Neighbors,
    RaySamples,
    any_within,
    build_batched_grid,
    build_hash_grid,
    composite,
    radius_knn,
    radius_knn_batched,
    sample_rays,
)
from .runtime import init

__version__ = "0.1.0"

__all__ = [
    "Checkpoint",
    "Composite",
    "HashGrid",
    "Neighbors",
    "RaySamples",
    "__version__",
    "any_within",
    "build_batched_grid",
    "build_hash_grid",
    "composite",
    "init",
    "load_checkpoint",
    "radius_knn",
    "radius_knn_batched",
    "sample_rays",
    "save_checkpoint",
]
