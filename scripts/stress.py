"""Load test: the largest batch of each kernel and of the HNR renderer this machine's memory allows.

For each target the batch doubles from ``--start`` until the next batch's predicted peak
resident memory would pass ``--memory-fraction`` of the machine's RAM (or ``--max-mb``), a call
fails with MemoryError / RuntimeError (an allocation the allocator refused), a call takes longer
than ``--max-seconds``, or ``--max-batch`` is reached. The peak is sampled from
``/proc/self/statm`` every 5 ms during the call. The prediction (the last peak above the
baseline, doubled) keeps the process clear of the kernel's OOM killer, which would end it
without an exception.

Targets (batch = ...):
    radius_knn   queries, k = 16 within 1 m, against a 100k-point indoor cloud
    sample_rays  rays, 256 samples each, R = 1 m, same cloud
    composite    rays of 256 packed samples with 16 channels, forward and backward
    hnr_render   future views rendered at once by the small HNR (20k-point cloud)

Writes ``--out`` (default outputs/stress.json) atomically and prints one line per batch.

    python scripts/stress.py --memory-fraction 0.5
    python scripts/stress.py --targets composite --max-mb 2000 --out outputs/stress_small.json
"""

# No ``from __future__ import annotations``: tests/test_load.py runs this file as a module that
# sys.modules does not hold, where dataclasses and tyro cannot resolve string annotations.
import gc
import os
import platform
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

TARGETS = ("radius_knn", "sample_rays", "composite", "hnr_render")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    """Resident set size of this process (psutil if installed, else /proc/self/statm)."""
    try:
        import psutil
    except ImportError:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    return int(psutil.Process().memory_info().rss)


def total_ram_bytes() -> int:
    return os.sysconf("SC_PHYS_PAGES") * _PAGE


class PeakRSS:
    """Context manager sampling RSS every ``interval`` s in a thread; ``.peak`` in bytes."""

    def __init__(self, interval: float = 0.005) -> None:
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_bytes())
            self._stop.wait(self.interval)

    def __enter__(self) -> "PeakRSS":
        self.peak = rss_bytes()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_bytes())


def _workload(name: str, seed: int) -> Callable[[int], None]:
    """``run(batch)`` for a target; the fixed data (cloud, grid, model) is built here."""
    import hnr_taichi as ht
    from hnr_taichi.workloads import indoor_cloud

    g = torch.Generator().manual_seed(seed)
    if name in ("radius_knn", "sample_rays"):
        points = indoor_cloud(100_000, seed=seed)
        grid = ht.build_hash_grid(points, 1.0)
        lo, hi = points.min(0).values, points.max(0).values

        def queries(n: int) -> torch.Tensor:
            return lo + (hi - lo) * torch.rand(n, 3, generator=g)

        def knn(n: int) -> None:
            ht.radius_knn(grid, queries(n), 16, 1.0)

        if name == "radius_knn":
            return knn

        def rays(n: int) -> None:
            d = torch.randn(n, 3, generator=g)
            ht.sample_rays(grid, queries(n), d, 0.0, 10.0, 256, 1.0)

        return rays
    if name == "composite":

        def composite(n: int) -> None:
            s = 256
            sig = torch.rand(n * s, generator=g).requires_grad_()
            val = torch.rand(n * s, 16, generator=g).requires_grad_()
            ri = torch.arange(n).repeat_interleave(s)
            out = ht.composite(sig, val, torch.full((n * s,), 0.04), ri, n)
            (out.values.sum() + out.opacity.sum()).backward()

        return composite
    if name == "hnr_render":
        from hnr_taichi.model import HNR, HNRConfig, candidate_poses, random_feature_cloud

        torch.manual_seed(seed)
        model = HNR(HNRConfig.small(dropout=0.0)).eval()
        cloud = model.prepare(random_feature_cloud(20_000, seed=seed))

        def render(n: int) -> None:
            xy = torch.rand(n, 2, generator=g) * 8.0 + 1.0
            pos = torch.cat([xy, torch.zeros(n, 1)], 1)
            with torch.no_grad():
                model.render(cloud, candidate_poses(pos, n_views=1))

        return render
    raise ValueError(f"targets: expected names from {TARGETS}, got {name!r}")


def stress_target(
    name: str,
    *,
    start: int,
    max_batch: int,
    limit_bytes: int,
    max_seconds: float,
    seed: int = 0,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Double the batch of ``name`` until a stop condition; returns the target's report."""
    run = _workload(name, seed)
    run(min(start, 4))  # compile the kernels before measuring
    gc.collect()
    base = rss_bytes()
    rows: list[dict[str, Any]] = []
    batch, stopped = start, f"max_batch {max_batch} reached"
    while batch <= max_batch:
        if rows:
            grown = max(rows[-1]["peak_rss_bytes"] - base, 0)
            predicted = base + 2 * grown
            if predicted > limit_bytes:
                stopped = (
                    f"batch {batch} would reach about {predicted / 2**20:.0f} MiB "
                    f"(limit {limit_bytes / 2**20:.0f} MiB)"
                )
                break
        try:
            with PeakRSS() as peak:
                t0 = time.perf_counter()
                run(batch)
                seconds = time.perf_counter() - t0
        except (MemoryError, RuntimeError) as exc:
            stopped = f"batch {batch}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
            break
        gc.collect()
        row = {
            "batch": batch,
            "peak_rss_bytes": peak.peak,
            "peak_rss_mb": round(peak.peak / 2**20, 1),
            "seconds": round(seconds, 4),
        }
        rows.append(row)
        log(f"{name:12s} batch {batch:>10d}  peak {row['peak_rss_mb']:9.1f} MiB  {seconds:8.3f} s")
        if peak.peak > limit_bytes:
            stopped = f"peak {row['peak_rss_mb']} MiB passed the limit"
            break
        if seconds > max_seconds:
            stopped = f"batch {batch} took {seconds:.1f} s (> {max_seconds} s)"
            break
        batch *= 2
    best = rows[-1] if rows else None
    return {
        "op": name,
        "largest_batch": best["batch"] if best else 0,
        "peak_rss_mb": best["peak_rss_mb"] if best else None,
        "seconds": best["seconds"] if best else None,
        "baseline_rss_mb": round(base / 2**20, 1),
        "stopped_because": stopped,
        "rows": rows,
    }


Target = Literal["radius_knn", "sample_rays", "composite", "hnr_render"]


@dataclass(frozen=True)
class StressConfig:
    """The largest batch of each kernel and of the HNR renderer this machine's memory allows:
    the batch doubles until the next one's predicted peak resident memory would pass the limit,
    a call fails, a call is too slow or --max-batch is reached."""

    targets: tuple[Target, ...] = TARGETS  # what to load, in this order
    start: int = 256  # first batch
    max_batch: int = 2**30  # largest batch tried
    memory_fraction: float = 0.5  # stop before this share of the machine's RAM
    max_mb: float | None = None  # absolute resident-memory limit, MiB (None: no other limit)
    max_seconds: float = 60.0  # stop after a call slower than this
    threads: int = 0  # torch threads (0: torch's default)
    seed: int = 0  # seed of the clouds, queries and the model
    out: Path = Path("outputs/stress.json")  # the JSON report (written atomically)

    def __post_init__(self) -> None:
        bad = [t for t in self.targets if t not in TARGETS]
        if bad or not self.targets:
            raise ValueError(f"--targets: expected names from {TARGETS}, got {list(self.targets)}")
        if not 0.0 < self.memory_fraction <= 0.9:
            raise ValueError(
                f"--memory-fraction: expected a value in (0, 0.9], got {self.memory_fraction}"
            )
        if self.start < 1 or self.max_batch < self.start:
            raise ValueError(
                f"--start / --max-batch: expected 1 <= start <= max_batch, got {self.start}"
            )
        if self.max_mb is not None and not self.max_mb > 0:
            raise ValueError(f"--max-mb: expected MiB > 0, got {self.max_mb}")
        if self.threads < 0:
            raise ValueError(f"--threads: expected an int >= 0, got {self.threads}")


def run(cfg: StressConfig) -> int:
    """Load every target of ``cfg``, write the report; returns 0."""
    import hnr_taichi
    from hnr_taichi.files import atomic_write_json
    from hnr_taichi.provenance import read_versions

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    hnr_taichi.init("cpu")
    total = total_ram_bytes()
    limit = cfg.memory_fraction * total
    if cfg.max_mb is not None:
        limit = min(limit, cfg.max_mb * 2**20)
    results = []
    for name in cfg.targets:
        results.append(
            stress_target(
                name,
                start=cfg.start,
                max_batch=cfg.max_batch,
                limit_bytes=int(limit),
                max_seconds=cfg.max_seconds,
                seed=cfg.seed,
            )
        )
        last = results[-1]
        print(f"{name}: largest batch {last['largest_batch']} ({last['stopped_because']})")
    report = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "total_ram_mb": round(total / 2**20),
            "torch_threads": torch.get_num_threads(),
        },
        "limit_mb": round(limit / 2**20, 1),
        "memory_fraction": cfg.memory_fraction,
        "versions": read_versions(),
        "targets": results,
    }
    atomic_write_json(cfg.out, report, indent=1)
    print(f"wrote {cfg.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Options from :class:`StressConfig`; returns the exit status (0; 2 for a bad value)."""
    from hnr_taichi.cli import run_command

    return run_command("stress.py", StressConfig, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
