"""Public ops: torch tensors in, torch tensors out; no Taichi types cross this boundary."""

from .compositing import Composite, composite
from .neighbors import HashGrid, Neighbors, any_within, build_hash_grid, radius_knn
from .sampling import RaySamples, sample_rays, sample_times

__all__ = [
    "Composite",
    "HashGrid",
    "Neighbors",
    "RaySamples",
    "any_within",
    "build_hash_grid",
    "composite",
    "radius_knn",
    "sample_rays",
    "sample_times",
]
