"""Optional per-stage wall-clock timing of the renderer (for the model benchmark)."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Iterator

import torch

__all__ = ["StageTimer"]


class StageTimer:
    """Accumulates seconds per named stage: ``with timer("knn"): ...``.

    Synchronises CUDA around each stage when ``cuda`` is True, so GPU time is attributed to the
    stage that queued it. Pass ``None`` instead of a timer to skip timing at no cost.
    """

    def __init__(self, cuda: bool = False):
        self.seconds: dict[str, float] = defaultdict(float)
        self.cuda = cuda
        self.prefix = ""

    def prefixed(self, prefix: str) -> StageTimer:
        """A timer that adds to the same totals under ``prefix + stage`` (a sub-renderer's
        stages beside the caller's: ``timer.prefixed("rgbd/")``)."""
        child = StageTimer(self.cuda)
        child.seconds = self.seconds
        child.prefix = self.prefix + prefix
        return child

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        if self.cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.cuda:
                torch.cuda.synchronize()
            self.seconds[self.prefix + stage] += time.perf_counter() - t0


@contextlib.contextmanager
def stage(timer: StageTimer | None, name: str) -> Iterator[None]:
    """``timer(name)`` when a timer is given, else nothing."""
    if timer is None:
        yield
    else:
        with timer(name):
            yield
