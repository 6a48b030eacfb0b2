"""VLN-CE navigation metrics: TL, NE, OSR, SR, SPL, nDTW, SDTW.

Definitions follow the R2R-CE benchmark (PAPER.md), with success radius ``d_s = 3 m``.
Each measure is one small function whose docstring gives its formula; `episode_metrics` computes
all of them for one episode and `aggregate` averages many episodes with 95 % bootstrap
confidence intervals. The bootstrap resamples episodes, or whole paths when the caller says
which path each episode follows (the paraphrased instructions of one path share their
outcome, so the path is the unit of independence).

Positions are world-frame points in metres (z up). Geodesic distance is supplied by the caller
as a callable ``geodesic(a, b) -> float`` that returns ``inf`` when ``b`` cannot be reached from
``a``; the metrics never depend on the world directly.

Episodes whose goal is unreachable (infinite start-goal geodesic), whose stop point has no
finite geodesic to the goal, or that failed before producing a trajectory are reported as
`EpisodeFailure` records and excluded from every mean: nothing is ever averaged as inf or NaN.

Example::

    >>> import numpy as np
    >>> euclid = lambda a, b: float(np.linalg.norm(np.subtract(a, b)))
    >>> path = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    >>> m = episode_metrics("1", path, reference=path, goal=path[-1], geodesic=euclid)
    >>> (m.sr, m.spl, m.ndtw)
    (1.0, 1.0, 1.0)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from hnr_taichi import checks

logger = logging.getLogger(__name__)

SUCCESS_DISTANCE = 3.0
"""Success radius d_s of R2R-CE in metres (also the nDTW normaliser)."""

METRIC_NAMES = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")
"""Names of the per-episode metrics, in reporting order."""

Geodesic = Callable[[np.ndarray, np.ndarray], float]

BOOTSTRAP_UNITS = ("episode", "path")
"""What a bootstrap resamples: single episodes, or paths (all episodes of one path together)."""


# --------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------


def _as_points(name: str, points: object, min_points: int = 1) -> np.ndarray:
    """Return ``points`` as a float64 array of shape ``[n_points, 3]``, validated."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape [n_points, 3], got {tuple(arr.shape)}")
    if arr.shape[0] < min_points:
        raise ValueError(f"{name}: expected at least {min_points} point(s), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, got non-finite values")
    return arr


def _as_point(name: str, point: object) -> np.ndarray:
    """Return ``point`` as a float64 array of shape ``[3]``, validated."""
    arr = np.asarray(point, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape [3], got {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, got {arr.tolist()}")
    return arr


def _check_radius(radius: float) -> float:
    return checks.number("success_distance", radius, above=0, wrong_type=ValueError)


def _geodesic_value(geodesic: Geodesic, a: np.ndarray, b: np.ndarray) -> float:
    d = float(geodesic(a, b))
    if math.isnan(d) or d < 0:
        raise ValueError(f"geodesic: expected a distance >= 0 or inf, got {d!r} for {a} -> {b}")
    return d


# --------------------------------------------------------------------------------------------
# Single measures
# --------------------------------------------------------------------------------------------


def trajectory_length(path: np.ndarray) -> float:
    """TL: total Euclidean length of the agent's trajectory.

    ``TL = sum_{t=1}^{T-1} || p_t - p_{t-1} ||_2``

    Args:
        path: agent positions ``[n_points, 3]`` (one per step, start included).

    Returns:
        Length in metres; 0 for a single point.
    """
    p = _as_points("path", path)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def navigation_error(path: np.ndarray, goal: np.ndarray, geodesic: Geodesic) -> float:
    """NE: geodesic distance from the stop point (last position) to the goal.

    ``NE = d_geo(p_T, g)``; ``inf`` when the goal cannot be reached from the stop point.

    Args:
        path: agent positions ``[n_points, 3]``.
        goal: goal position ``[3]``.
        geodesic: ``geodesic(a, b) -> float`` in metres, ``inf`` if unreachable.
    """
    p = _as_points("path", path)
    return _geodesic_value(geodesic, p[-1], _as_point("goal", goal))


def distances_to_goal(path: np.ndarray, goal: np.ndarray, geodesic: Geodesic) -> np.ndarray:
    """Geodesic distance from every trajectory point to the goal, ``[n_points]``."""
    p = _as_points("path", path)
    g = _as_point("goal", goal)
    return np.array([_geodesic_value(geodesic, q, g) for q in p], dtype=np.float64)


def oracle_success(goal_distances: np.ndarray, success_distance: float = SUCCESS_DISTANCE) -> float:
    """OSR (per episode): 1 if the agent was ever within ``d_s`` of the goal, else 0.

    ``OS = 1[ min_t d_geo(p_t, g) <= d_s ]``

    Args:
        goal_distances: geodesic distance to the goal at every step ``[n_points]``
            (see `distances_to_goal`); ``inf`` entries count as far away.
        success_distance: ``d_s`` in metres (3 m in R2R-CE).
    """
    d = np.asarray(goal_distances, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"goal_distances: expected shape [n_points >= 1], got {d.shape}")
    return float(np.min(d) <= _check_radius(success_distance))


def success(
    stop_distance: float, stopped: bool = True, success_distance: float = SUCCESS_DISTANCE
) -> float:
    """SR (per episode): 1 if the agent called STOP within ``d_s`` of the goal, else 0.

    ``S = 1[ stopped and NE <= d_s ]``. An episode that ran out of steps without calling STOP
    is not a success, wherever it ended.

    Args:
        stop_distance: NE, the geodesic distance from the stop point to the goal.
        stopped: whether the agent called STOP.
        success_distance: ``d_s`` in metres.
    """
    return float(bool(stopped) and stop_distance <= _check_radius(success_distance))


def spl(success_value: float, shortest_length: float, path_length: float) -> float:
    """SPL (per episode): success weighted by (normalised inverse) path length.

    ``SPL = S * l / max(l, TL)`` with ``l`` the geodesic start-goal distance. When
    ``l = TL = 0`` (start on the goal, no motion) the ratio is taken as 1, so ``SPL = S``.

    Args:
        success_value: S in {0, 1}.
        shortest_length: ``l`` in metres, finite and >= 0.
        path_length: TL in metres, >= 0.
    """
    if not (math.isfinite(shortest_length) and shortest_length >= 0):
        raise ValueError(f"shortest_length: expected a finite value >= 0, got {shortest_length}")
    if not (math.isfinite(path_length) and path_length >= 0):
        raise ValueError(f"path_length: expected a finite value >= 0, got {path_length}")
    denom = max(shortest_length, path_length)
    if denom == 0.0:
        return float(success_value)
    return float(success_value) * shortest_length / denom


def dtw(path: np.ndarray, reference: np.ndarray) -> float:
    """Exact dynamic time warping distance between two point sequences (Euclidean cost).

    ``D[i, j] = ||p_i - r_j|| + min(D[i-1, j], D[i, j-1], D[i-1, j-1])``,
    ``D[0, 0] = ||p_0 - r_0||``, ``DTW = D[n-1, m-1]``. Both sequences are matched from
    their first to their last points.

    The recurrence is evaluated one anti-diagonal ``i + j = k`` at a time, each diagonal
    vectorised with numpy (``O(n m)`` work, ``O(n + m)`` Python iterations).

    Args:
        path: ``[n, 3]`` query sequence (agent trajectory).
        reference: ``[m, 3]`` reference sequence.

    Returns:
        The DTW distance in metres (>= 0).
    """
    p = _as_points("path", path)
    r = _as_points("reference", reference)
    n, m = p.shape[0], r.shape[0]
    cost = np.linalg.norm(p[:, None, :] - r[None, :, :], axis=-1)  # [n, m]
    # acc[i + 1, j + 1] = D[i, j]; row / column 0 are the +inf boundary, acc[0, 0] = 0.
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for k in range(n + m - 1):
        i = np.arange(max(0, k - m + 1), min(n, k + 1))
        j = k - i
        best = np.minimum(np.minimum(acc[i, j + 1], acc[i + 1, j]), acc[i, j])
        acc[i + 1, j + 1] = cost[i, j] + best
    return float(acc[n, m])


def ndtw(
    path: np.ndarray, reference: np.ndarray, success_distance: float = SUCCESS_DISTANCE
) -> float:
    """nDTW: normalised dynamic time warping, in (0, 1].

    ``nDTW = exp( -DTW(P, R) / (|R| * d_s) )`` with ``|R|`` the number of reference points and
    ``d_s = 3 m``. It is 1 exactly when every point of the path coincides with its match.

    Args:
        path: agent positions ``[n_points, 3]``.
        reference: reference path ``[n_reference, 3]``.
        success_distance: ``d_s`` in metres.
    """
    r = _as_points("reference", reference)
    return float(math.exp(-dtw(path, r) / (r.shape[0] * _check_radius(success_distance))))


def sdtw(success_value: float, ndtw_value: float) -> float:
    """SDTW: success weighted by nDTW, ``SDTW = S * nDTW``."""
    return float(success_value) * float(ndtw_value)


# --------------------------------------------------------------------------------------------
# One episode
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeMetrics:
    """All metrics of one evaluated episode (fractions in [0, 1], lengths in metres)."""

    episode_id: str  # episode identifier as in the episode file
    tl: float  # trajectory length (m)
    ne: float  # navigation error: geodesic stop-goal distance (m)
    osr: float  # oracle success in {0, 1}
    sr: float  # success in {0, 1}
    spl: float  # success weighted by path length in [0, 1]
    ndtw: float  # normalised DTW in (0, 1]
    sdtw: float  # success-weighted nDTW in [0, 1]

    def __post_init__(self) -> None:
        checks.text("episode_id", self.episode_id, empty=True)
        for name in METRIC_NAMES:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        for name in ("tl", "ne"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("osr", "sr"):
            if getattr(self, name) not in (0.0, 1.0):
                raise ValueError(f"{name}: expected 0 or 1, got {getattr(self, name)}")
        for name in ("spl", "ndtw", "sdtw"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected a value in [0, 1], got {getattr(self, name)}")

    def as_dict(self) -> dict[str, float]:
        """Metric name -> value (episode_id left out)."""
        return {name: float(getattr(self, name)) for name in METRIC_NAMES}


@dataclass(frozen=True)
class EpisodeFailure:
    """An episode excluded from the means, and why."""

    episode_id: str  # episode identifier
    reason: str  # human-readable cause, e.g. "goal unreachable from start"

    def __post_init__(self) -> None:
        checks.text("episode_id", self.episode_id, empty=True)
        checks.text("reason", self.reason, wrong_type=ValueError)


def episode_metrics(
    episode_id: str,
    path: np.ndarray,
    reference: np.ndarray,
    goal: np.ndarray,
    geodesic: Geodesic,
    stopped: bool = True,
    shortest_length: float | None = None,
    success_distance: float = SUCCESS_DISTANCE,
    goal_distances: np.ndarray | None = None,
) -> EpisodeMetrics | EpisodeFailure:
    """Compute TL, NE, OSR, SR, SPL, nDTW and SDTW for one episode.

    Args:
        episode_id: identifier carried into the result.
        path: agent positions ``[n_points, 3]``, the start first, the stop point last.
        reference: reference path ``[n_reference, 3]`` (dense ground-truth locations or the
            episode's reference_path nodes) for nDTW / SDTW.
        goal: goal position ``[3]``.
        geodesic: ``geodesic(a, b) -> float``, ``inf`` when unreachable.
        stopped: whether the agent called STOP (False: ran out of steps; SR = 0).
        shortest_length: ``l``, the geodesic start-goal distance; computed with ``geodesic``
            from ``path[0]`` when None.
        success_distance: ``d_s`` in metres.
        goal_distances: geodesic distance to the goal at every point of ``path``
            ``[n_points]``, if the caller tracked it per step; otherwise ``geodesic`` is called
            once per point (cache per goal in ``geodesic`` when it is expensive).

    Returns:
        `EpisodeMetrics`, or `EpisodeFailure` when the goal is unreachable from the start or
        the stop point has no finite geodesic distance to the goal.
    """
    p = _as_points("path", path)
    r = _as_points("reference", reference)
    g = _as_point("goal", goal)
    radius = _check_radius(success_distance)
    episode_id = str(episode_id)

    l_geo = _geodesic_value(geodesic, p[0], g) if shortest_length is None else shortest_length
    if math.isnan(l_geo) or l_geo < 0:
        raise ValueError(f"shortest_length: expected >= 0 or inf, got {l_geo!r}")
    if math.isinf(l_geo):
        return EpisodeFailure(episode_id, "goal unreachable from start (infinite geodesic)")

    if goal_distances is None:
        d_goal = distances_to_goal(p, g, geodesic)
    else:
        d_goal = np.asarray(goal_distances, dtype=np.float64)
        if d_goal.shape != (p.shape[0],) or np.any(np.isnan(d_goal)) or np.any(d_goal < 0):
            raise ValueError(
                f"goal_distances: expected {p.shape[0]} distances >= 0 (inf allowed), "
                f"got shape {d_goal.shape}"
            )
    ne = float(d_goal[-1])
    if math.isinf(ne):
        return EpisodeFailure(episode_id, "goal unreachable from stop point (infinite geodesic)")

    tl = trajectory_length(p)
    sr = success(ne, stopped, radius)
    nd = ndtw(p, r, radius)
    return EpisodeMetrics(
        episode_id=episode_id,
        tl=tl,
        ne=ne,
        osr=oracle_success(d_goal, radius),
        sr=sr,
        spl=spl(sr, l_geo, tl),
        ndtw=nd,
        sdtw=sdtw(sr, nd),
    )


# --------------------------------------------------------------------------------------------
# Many episodes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricsSummary:
    """Means over the valid episodes with bootstrap confidence intervals.

    ``mean`` and ``ci`` are empty when no episode is valid (nothing is reported as NaN).
    OSR, SR, SPL, nDTW and SDTW are fractions in [0, 1] (multiply by 100 for the paper's %).
    """

    n_episodes: int  # episodes given (valid + excluded)
    n_valid: int  # episodes that entered the means
    mean: dict[str, float] = field(default_factory=dict)  # metric -> mean over valid episodes
    ci: dict[str, tuple[float, float]] = field(default_factory=dict)  # metric -> (low, high)
    excluded: tuple[EpisodeFailure, ...] = ()  # episodes left out of the means
    confidence: float = 0.95  # coverage of the percentile bootstrap intervals
    n_bootstrap: int = 1000  # bootstrap resamples
    bootstrap_unit: str = "episode"  # what the bootstrap resamples: "episode" or "path"
    n_paths: int | None = None  # distinct paths among the valid episodes (unit "path")

    def __post_init__(self) -> None:
        if self.n_valid + len(self.excluded) != self.n_episodes:
            raise ValueError(
                f"n_episodes: expected n_valid + len(excluded) = "
                f"{self.n_valid + len(self.excluded)}, got {self.n_episodes}"
            )
        checks.one_of("bootstrap_unit", self.bootstrap_unit, BOOTSTRAP_UNITS)
        if (self.bootstrap_unit == "path") != (self.n_paths is not None):
            raise ValueError(
                f"n_paths: expected a count exactly when bootstrap_unit is 'path', got "
                f"{self.n_paths!r} with bootstrap_unit {self.bootstrap_unit!r}"
            )

    def as_dict(self) -> dict[str, object]:
        """A JSON-serialisable view of the summary."""
        return {
            "n_episodes": self.n_episodes,
            "n_valid": self.n_valid,
            "mean": dict(self.mean),
            "ci": {k: [lo, hi] for k, (lo, hi) in self.ci.items()},
            "confidence": self.confidence,
            "n_bootstrap": self.n_bootstrap,
            "bootstrap_unit": self.bootstrap_unit,
            "n_paths": self.n_paths,
            "excluded": [{"episode_id": f.episode_id, "reason": f.reason} for f in self.excluded],
        }


def bootstrap_ci(
    values: np.ndarray,
    n_bootstrap: int = 1000,
    confidence: float = 0.95,
    rng: np.random.Generator | None = None,
    clusters: Sequence[Hashable] | None = None,
) -> np.ndarray:
    """Percentile bootstrap confidence intervals of the mean, column by column.

    Without ``clusters`` every resample draws ``n_episodes`` episodes with replacement. With
    ``clusters`` (one label per row, e.g. the path an episode follows) every resample draws
    ``n_clusters`` clusters with replacement and takes the mean over all episodes of the drawn
    clusters, ``sum_c S_c / sum_c n_c`` (``S_c``: the sum of cluster c's values, ``n_c``: its
    size): the cluster bootstrap, for episodes that are not independent within a cluster.
    Clusters are numbered in the sorted order of their labels (order of first appearance if
    the labels do not sort), so the intervals do not depend on the order of the rows (shards
    merged in any order give the whole run's intervals). Singleton clusters whose labels sort
    in row order draw exactly the resamples of the episode bootstrap.

    Args:
        values: ``[n_episodes, n_metrics]`` finite values (or ``[n_episodes]``).
        n_bootstrap: number of resamples.
        confidence: interval coverage in (0, 1).
        rng: numpy generator (seeded by the caller for reproducibility).
        clusters: ``[n_episodes]`` hashable labels; rows with equal labels are resampled
            together. None: every row on its own.

    Returns:
        ``[n_metrics, 2]`` (or ``[2]``) lower and upper bounds.
    """
    v = np.asarray(values, dtype=np.float64)
    squeeze = v.ndim == 1
    if squeeze:
        v = v[:, None]
    if v.ndim != 2 or v.shape[0] == 0:
        raise ValueError(f"values: expected shape [n_episodes >= 1, n_metrics], got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("values: expected finite values, got inf or NaN")
    n_bootstrap = checks.integer("n_bootstrap", n_bootstrap, minimum=1, wrong_type=ValueError)
    checks.number("confidence", confidence, above=0, below=1, what="a value in (0, 1)")
    rng = np.random.default_rng(0) if rng is None else rng
    n = v.shape[0]
    if clusters is None:
        idx = rng.integers(0, n, size=(n_bootstrap, n))
        means = v[idx].mean(axis=1)  # [n_bootstrap, n_metrics]
    else:
        labels = list(clusters)
        if len(labels) != n:
            raise ValueError(
                f"clusters: expected one label per row of values ({n}), got {len(labels)}"
            )
        try:  # clusters in sorted label order: the draws do not depend on the row order
            keys = sorted(set(labels))
        except TypeError:  # labels that do not sort: order of first appearance
            keys = list(dict.fromkeys(labels))
        order = {c: k for k, c in enumerate(keys)}  # label -> cluster index
        member = np.array([order[c] for c in labels], dtype=np.int64)
        n_clusters = len(order)
        sums = np.zeros((n_clusters, v.shape[1]), dtype=np.float64)  # [n_clusters, n_metrics]
        np.add.at(sums, member, v)
        sizes = np.bincount(member, minlength=n_clusters).astype(np.float64)  # [n_clusters]
        idx = rng.integers(0, n_clusters, size=(n_bootstrap, n_clusters))
        means = sums[idx].sum(axis=1) / sizes[idx].sum(axis=1)[:, None]
    alpha = (1.0 - confidence) / 2.0
    bounds = np.quantile(means, [alpha, 1.0 - alpha], axis=0).T  # [n_metrics, 2]
    return bounds[0] if squeeze else bounds


def aggregate(
    results: Sequence[EpisodeMetrics | EpisodeFailure],
    n_bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    paths: Mapping[str, Hashable] | None = None,
) -> MetricsSummary:
    """Average per-episode metrics, excluding failed / unreachable episodes.

    Args:
        results: one `EpisodeMetrics` or `EpisodeFailure` per episode.
        n_bootstrap: bootstrap resamples for the confidence intervals.
        confidence: interval coverage (0.95 for 95 % intervals).
        seed: seed of the numpy generator used for resampling.
        paths: episode_id -> the path it follows (any hashable key, e.g.
            ``(scene_id, trajectory_id)``), for every valid episode. Given: the bootstrap
            resamples paths, all episodes of a path together (`bootstrap_ci` with clusters).
            None: it resamples episodes.

    Returns:
        `MetricsSummary` with means and percentile-bootstrap intervals per metric; excluded
        episodes are listed in ``excluded`` and never enter a mean.
    """
    valid: list[EpisodeMetrics] = []
    excluded: list[EpisodeFailure] = []
    seen: set[str] = set()
    for k, res in enumerate(results):
        if isinstance(res, EpisodeMetrics):
            valid.append(res)
        elif isinstance(res, EpisodeFailure):
            excluded.append(res)
        else:
            raise TypeError(
                f"results[{k}]: expected EpisodeMetrics or EpisodeFailure, got {type(res).__name__}"
            )
        if res.episode_id in seen:
            raise ValueError(f"results[{k}]: duplicate episode_id {res.episode_id!r}")
        seen.add(res.episode_id)
    if paths is not None:
        missing = [m.episode_id for m in valid if m.episode_id not in paths]
        if missing:
            raise ValueError(
                f"paths: expected the path of every valid episode, missing {missing[:5]!r}"
                + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            )
    table = np.array([[getattr(m, k) for k in METRIC_NAMES] for m in valid], dtype=np.float64)
    clusters = None if paths is None else [paths[m.episode_id] for m in valid]
    return summarize_table(table, excluded, n_bootstrap, confidence, seed, clusters)


def summarize_table(
    table: np.ndarray,
    excluded: Sequence[EpisodeFailure] = (),
    n_bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    clusters: Sequence[Hashable] | None = None,
) -> MetricsSummary:
    """`aggregate`'s summary of a ``[n_valid, len(METRIC_NAMES)]`` table of per-episode
    metrics, which may be means over several runs (an SR of 2/3 when two of three training
    seeds succeed); ``clusters`` (one path key per row, or None) makes the bootstrap resample
    paths."""
    table = np.asarray(table, dtype=np.float64).reshape(-1, len(METRIC_NAMES))
    excluded = tuple(excluded)
    for f in excluded:
        logger.warning("episode %s excluded from the means: %s", f.episode_id, f.reason)
    n_total = len(table) + len(excluded)
    unit, n_paths = "episode", None
    if clusters is not None:
        clusters = list(clusters)
        if len(clusters) != len(table):
            raise ValueError(
                f"clusters: expected one path per valid episode ({len(table)}), got {len(clusters)}"
            )
        unit, n_paths = "path", len(set(clusters))
    if len(table) == 0:
        logger.warning("no valid episode among %d: metrics left empty", n_total)
        return MetricsSummary(
            n_episodes=n_total,
            n_valid=0,
            excluded=excluded,
            confidence=confidence,
            n_bootstrap=n_bootstrap,
            bootstrap_unit=unit,
            n_paths=n_paths,
        )
    rng = np.random.default_rng(seed)
    bounds = bootstrap_ci(table, n_bootstrap, confidence, rng, clusters)
    means = table.mean(axis=0)
    return MetricsSummary(
        n_episodes=n_total,
        n_valid=len(table),
        mean={k: float(means[i]) for i, k in enumerate(METRIC_NAMES)},
        ci={k: (float(bounds[i, 0]), float(bounds[i, 1])) for i, k in enumerate(METRIC_NAMES)},
        excluded=excluded,
        confidence=confidence,
        n_bootstrap=n_bootstrap,
        bootstrap_unit=unit,
        n_paths=n_paths,
    )
