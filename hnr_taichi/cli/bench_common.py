"""What the three benchmarks share (private): their common options, timing, agreement of
neighbour sets, the peer libraries' k-within-radius queries and text output."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import checks
from ..files import atomic_write_bytes


def comma_list(flag: str, text: str, allowed: tuple[str, ...]) -> list[str]:
    """The non-empty items of the comma list ``text``; each must be one of ``allowed``."""
    items = [t for t in str(text).split(",") if t]
    bad = [t for t in items if t not in allowed]
    if bad or not items:
        raise ValueError(f"{flag}: expected a comma list of {allowed}, got {bad or items}")
    return items


@dataclass(frozen=True)
class BenchOptions:
    """The options every benchmark takes (``hnr-bench kernels | model | decision``)."""

    threads: int = 2  # CPU threads for torch, Taichi and the peer libraries alike
    repeats: int | None = None  # timed repeats per row (None: the benchmark's own default)
    out: Path = Path("outputs/bench.json")  # JSON file the results go to (written atomically)

    def __post_init__(self) -> None:
        checks.integer("--threads", self.threads, minimum=1, wrong_type=ValueError)
        if self.repeats is not None:
            checks.integer("--repeats", self.repeats, minimum=1, wrong_type=ValueError)


@dataclass(frozen=True)
class ReportOptions(BenchOptions):
    """:class:`BenchOptions` and a markdown report (``hnr-bench kernels`` and ``model``)."""

    markdown: Path | None = None  # also write the results as markdown here (e.g. BENCHMARKS.md)


def time_call(fn: Callable[[], object], repeats: int) -> dict[str, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    q1 = ts[len(ts) // 4]
    q3 = ts[(3 * len(ts)) // 4]
    return {
        "median_ms": 1e3 * statistics.median(ts),
        "min_ms": 1e3 * ts[0],
        "iqr_ms": 1e3 * (q3 - q1),
        "first_call_ms": 1e3 * first,
        "repeats": repeats,
    }


def agree(idx_a: np.ndarray, idx_b: np.ndarray) -> float:
    return float((idx_a == idx_b).all(axis=1).mean())


def agree_as_sets(
    idx_a: np.ndarray,
    idx_b: np.ndarray,
    dist_a: np.ndarray | None = None,
    dist_b: np.ndarray | None = None,
    rtol: float = 1e-5,
) -> dict[str, float]:
    """Agreement of two ``[n_queries, k]`` neighbour index arrays (-1 = missing).

    ``sets``: fraction of queries whose index sets are identical (order ignored). With both
    distance arrays (inf = missing), ``ties_aside`` also counts as agreeing the queries whose
    sorted distances match within ``rtol`` (a different point at the same distance: a tie at
    the k-th place, or a point on the radius whose float32 and float64 distances straddle it).
    """
    a, b = np.sort(idx_a, axis=1), np.sort(idx_b, axis=1)
    same = (a == b).all(axis=1)
    out = {"sets": float(same.mean()) if len(same) else 1.0}
    if dist_a is not None and dist_b is not None:
        da, db = np.sort(dist_a, axis=1), np.sort(dist_b, axis=1)
        fin = np.isfinite(da) & np.isfinite(db)
        gap = np.abs(np.where(fin, da, 0.0) - np.where(fin, db, 0.0))
        close = np.where(fin, gap <= rtol * np.maximum(np.abs(db), 1e-12), da == db)
        tie = same | close.all(axis=1)
        out["ties_aside"] = float(tie.mean()) if len(tie) else 1.0
    return out


def ckdtree_query(
    tree, queries: np.ndarray, k: int, radius: float, workers: int
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest points within ``radius`` from a ``scipy.spatial.cKDTree``.

    Returns ``(idx [n_queries, k], dist [n_queries, k])`` padded as :func:`radius_knn` pads
    (-1 and inf), from ``tree.query(queries, k=k, distance_upper_bound=radius, workers=...)``.
    """
    d, i = tree.query(queries, k=k, distance_upper_bound=radius, workers=workers)
    d = np.asarray(d).reshape(len(queries), k)
    i = np.where(np.isfinite(d), np.asarray(i).reshape(len(queries), k), -1)
    return i, d


def sklearn_neighbors(points: np.ndarray, k: int, n_jobs: int):
    """A fitted ``sklearn.neighbors.NearestNeighbors`` (kd_tree) for :func:`sklearn_query`."""
    from sklearn.neighbors import NearestNeighbors

    return NearestNeighbors(n_neighbors=k, algorithm="kd_tree", n_jobs=n_jobs).fit(points)


def sklearn_query(nn, queries: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """K-within-R from a fitted NearestNeighbors: ``kneighbors`` then entries beyond
    ``radius`` set to -1 / inf (the same result as :func:`ckdtree_query`)."""
    dd, ii = nn.kneighbors(queries)
    inside = dd <= radius
    return np.where(inside, ii, -1), np.where(inside, dd, np.inf)


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    atomic_write_bytes(path, text.encode())
