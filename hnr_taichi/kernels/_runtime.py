"""The single place that initialises Taichi (private; see ``hnr_taichi.runtime``)."""

from __future__ import annotations

import logging
import os
import threading

import taichi as ti
import torch

logger = logging.getLogger(__name__)

_ARCHS = {
    "cpu": ti.cpu,
    "x64": ti.cpu,
    "cuda": ti.cuda,
    "vulkan": ti.vulkan,
    "metal": ti.metal,
}
_lock = threading.Lock()
_state: dict[str, str | None] = {"arch": None}


def _cache_dir() -> str:
    base = os.environ.get("HNR_TAICHI_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "hnr_taichi", "ticache"
    )
    os.makedirs(base, exist_ok=True)
    return base


def resolve_arch(arch: str | None) -> str:
    """Pick the backend name: the argument, then ``HNR_TAICHI_ARCH``, then cuda or cpu."""
    name = arch if arch is not None else os.environ.get("HNR_TAICHI_ARCH")
    if name is None or name == "":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if not isinstance(name, str):
        raise TypeError(f"arch: expected a str such as 'cpu' or 'cuda', got {type(name).__name__}")
    key = name.strip().lower()
    if key not in _ARCHS:
        raise ValueError(f"arch: expected one of {sorted(set(_ARCHS) - {'x64'})}, got {name!r}")
    return "cpu" if key == "x64" else key


def init(arch: str | None = None, *, debug: bool = False) -> str:
    """Initialise Taichi once; later calls with the same arch are no-ops."""
    key = resolve_arch(arch)
    with _lock:
        current = _state["arch"]
        if current is not None:
            if arch is not None and key != current:
                raise RuntimeError(
                    f"arch: Taichi is already initialised for {current!r}; "
                    f"re-initialising for {key!r} in one process is not supported"
                )
            return current
        if key == "cuda" and not torch.cuda.is_available():
            raise ValueError("arch: 'cuda' was requested but torch sees no CUDA device")
        kwargs = {}
        if key == "cpu":
            kwargs["cpu_max_num_threads"] = max(1, torch.get_num_threads())
        ti.init(
            arch=_ARCHS[key],
            offline_cache=True,
            offline_cache_file_path=_cache_dir(),
            default_fp=ti.f32,
            default_ip=ti.i32,
            fast_math=False,
            debug=debug,
            log_level=ti.WARN,
            **kwargs,
        )
        _state["arch"] = key
        logger.info("taichi initialised on %s", key)
        return key


def current_arch() -> str | None:
    return _state["arch"]


def ensure_init() -> str:
    """Initialise lazily with the default choice when an op runs before ``init``."""
    return _state["arch"] or init(None)


def expected_device_type() -> str:
    return "cuda" if ensure_init() == "cuda" else "cpu"
