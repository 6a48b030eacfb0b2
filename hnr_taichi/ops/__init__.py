"""Public ops: torch tensors in, torch tensors out; no Taichi types cross this boundary."""

from .compositing import Composite, composite
from .gather import gather_relative
from .neighbors import (
    HashGrid,
    Neighbors,
    any_within,
    build_batched_grid,
    build_hash_grid,
    radius_knn,
    radius_knn_batched,
)
from .sampling import RaySamples, sample_rays, sample_times

__all__ = [
    "Composite",
    "HashGrid",
    "Neighbors",
    "RaySamples",
    "any_within",
    "build_batched_grid",
    "build_hash_grid",
    "composite",
    "gather_relative",
    "radius_knn",
    "radius_knn_batched",
    "sample_rays",
    "sample_times",
]
