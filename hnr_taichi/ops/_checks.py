"""Input validation shared by the public ops: errors name the argument and what was expected."""

from __future__ import annotations

import math
import numbers

import torch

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


def positive_float(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a positive finite number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return v


def finite_float(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a finite number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return v


def positive_int(name: str, value: object, *, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an int >= 1, got {type(value).__name__}")
    v = int(value)
    if v < 1:
        raise ValueError(f"{name}: expected an int >= 1, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name}: expected an int <= {maximum}, got {v}")
    return v


def nonnegative_int(name: str, value: object, *, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an int >= 0, got {type(value).__name__}")
    v = int(value)
    if v < 0:
        raise ValueError(f"{name}: expected an int >= 0, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name}: expected an int <= {maximum}, got {v}")
    return v
