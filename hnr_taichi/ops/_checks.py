"""Input validation shared by the public ops: errors name the argument and what was expected."""

from __future__ import annotations

import math

import torch

# the scalar checks live in hnr_taichi.checks; the ops call them through this module
from ..checks import finite_float as finite_float
from ..checks import nonnegative_int as nonnegative_int
from ..checks import positive_float as positive_float
from ..checks import positive_int as positive_int
from ..runtime import check_device

FLOAT_DTYPES = (torch.float32, torch.float64)


def tensor(
    name: str,
    x: object,
    *,
    ndim: int | None = None,
    last: int | None = None,
    shape_doc: str = "",
    floating: bool = True,
    finite: bool = False,
) -> torch.Tensor:
    """Check type, rank, trailing size, float dtype, device and (optionally) finiteness."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor {shape_doc}, got {type(x).__name__}")
    if ndim is not None and x.ndim != ndim:
        raise ValueError(f"{name}: expected shape {shape_doc}, got {tuple(x.shape)}")
    if last is not None and (x.ndim == 0 or x.shape[-1] != last):
        raise ValueError(f"{name}: expected shape {shape_doc}, got {tuple(x.shape)}")
    if floating and x.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name}: expected dtype float32 or float64, got {x.dtype}")
    check_device(name, x)
    if finite:
        magnitude(name, x)
    return x


def magnitude(name: str, x: torch.Tensor) -> float:
    """Largest absolute value (0 when empty); ValueError on NaN or inf. One pass."""
    if x.numel() == 0:
        return 0.0
    lo, hi = torch.aminmax(x.detach())  # NaN propagates through both; no |x| temporary
    m = max(-float(lo), float(hi))
    if not math.isfinite(m):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return m


def same_dtype(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if x.dtype != ref.dtype:
        raise TypeError(
            f"{name}: expected dtype {ref.dtype} (the dtype of {ref_name}), got {x.dtype}"
        )
