"""Taichi runtime selection: the public face of the only module that calls ``ti.init``.

``init(arch=None)`` picks the backend from the argument, then the environment variable
``HNR_TAICHI_ARCH`` (cpu, cuda, vulkan, metal), then cuda when torch sees a CUDA device, else
cpu. Ops called before ``init`` initialise lazily with that default. Taichi's offline cache is
on (``HNR_TAICHI_CACHE`` or ``~/.cache/hnr_taichi/ticache``), so a second process does not
recompile the kernels.
"""

from __future__ import annotations

import torch


def init(arch: str | None = None, *, debug: bool = False) -> str:
    """Initialise Taichi once and return the chosen arch name ('cpu', 'cuda', ...).

    Args:
        arch: backend name, or None for ``HNR_TAICHI_ARCH`` / cuda-if-available / cpu.
        debug: Taichi debug mode (bounds checks on every ndarray access; slow).
    """
    from .kernels import _runtime

    return _runtime.init(arch, debug=debug)


def current_arch() -> str | None:
    """The initialised arch, or None before the first ``init`` / op call."""
    from .kernels import _runtime

    return _runtime.current_arch()


def device_type() -> str:
    """The torch device type ('cpu' or 'cuda') that the ops accept, initialising if needed."""
    from .kernels import _runtime

    return _runtime.expected_device_type()


def check_device(name: str, tensor: torch.Tensor) -> None:
    """Raise ValueError when ``tensor`` is not on the device the chosen arch computes on."""
    expected = device_type()
    if tensor.device.type != expected:
        raise ValueError(
            f"{name}: expected a tensor on {expected!r} (Taichi runs on {current_arch()!r}), "
            f"got one on {str(tensor.device)!r}"
        )
