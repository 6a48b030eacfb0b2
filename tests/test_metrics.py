"""Tests for vln_policy.metrics on hand-built trajectories."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vln_policy import metrics as M


def euclid(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)))


def line(x0: float, x1: float, n: int) -> np.ndarray:
    xs = np.linspace(x0, x1, n)
    return np.stack([xs, np.zeros(n), np.zeros(n)], axis=1)


def brute_dtw(p: np.ndarray, r: np.ndarray) -> float:
    """Plain recursive DTW (the textbook definition), for small inputs only."""

    @functools.cache
    def d(i: int, j: int) -> float:
        c = euclid(p[i], r[j])
        if i == 0 and j == 0:
            return c
        options = []
        if i > 0:
            options.append(d(i - 1, j))
        if j > 0:
            options.append(d(i, j - 1))
        if i > 0 and j > 0:
            options.append(d(i - 1, j - 1))
        return c + min(options)

    return d(len(p) - 1, len(r) - 1)


def test_optimal_path_gives_spl_and_ndtw_one():
    ref = line(0.0, 10.0, 41)
    m = M.episode_metrics("7", ref, reference=ref, goal=ref[-1], geodesic=euclid)
    assert isinstance(m, M.EpisodeMetrics)
    assert m.episode_id == "7"
    assert m.tl == pytest.approx(10.0)
    assert m.ne == pytest.approx(0.0)
    assert (m.sr, m.osr) == (1.0, 1.0)
    assert m.spl == pytest.approx(1.0)
    assert m.ndtw == pytest.approx(1.0)
    assert m.sdtw == pytest.approx(1.0)


def test_never_within_success_radius():
    goal = np.array([10.0, 0.0, 0.0])
    path = line(0.0, 6.5, 14)  # closest point is 3.5 m away
    m = M.episode_metrics("a", path, reference=line(0, 10, 5), goal=goal, geodesic=euclid)
    assert (m.sr, m.osr, m.spl, m.sdtw) == (0.0, 0.0, 0.0, 0.0)
    assert m.ne == pytest.approx(3.5)
    assert 0.0 < m.ndtw < 1.0


def test_passing_near_goal_then_leaving_is_oracle_success_only():
    goal = np.array([5.0, 0.0, 0.0])
    path = np.concatenate([line(0.0, 5.0, 6), line(4.0, -2.0, 7)])  # reaches goal, walks away
    m = M.episode_metrics("b", path, reference=line(0, 5, 6), goal=goal, geodesic=euclid)
    assert m.osr == 1.0
    assert m.sr == 0.0
    assert m.ne == pytest.approx(7.0)
    assert m.tl == pytest.approx(5.0 + 1.0 + 6.0)


def test_not_stopped_is_not_success_even_on_goal():
    ref = line(0.0, 4.0, 5)
    m = M.episode_metrics("c", ref, reference=ref, goal=ref[-1], geodesic=euclid, stopped=False)
    assert m.sr == 0.0 and m.spl == 0.0 and m.sdtw == 0.0
    assert m.osr == 1.0


def test_success_radius_is_inclusive_at_three_metres():
    assert M.success(3.0) == 1.0
    assert M.success(3.0 + 1e-9) == 0.0
    assert M.oracle_success(np.array([5.0, 3.0, 4.0])) == 1.0


def test_spl_formula_and_detour():
    # goal 4 m away, agent walks 8 m and stops on it: SPL = 4 / 8
    path = np.array([[0, 0, 0], [0, 2, 0], [4, 2, 0], [4, 0, 0]], dtype=float)
    m = M.episode_metrics("d", path, reference=path, goal=[4, 0, 0], geodesic=euclid)
    assert m.tl == pytest.approx(8.0)
    assert m.spl == pytest.approx(0.5)
    assert M.spl(1.0, 0.0, 0.0) == 1.0
    assert M.spl(0.0, 5.0, 2.0) == 0.0


def test_ndtw_formula():
    ref = line(0.0, 4.0, 5)
    path = ref + np.array([0.0, 1.0, 0.0])  # every point 1 m off, matched one to one
    assert M.dtw(path, ref) == pytest.approx(5.0)
    assert M.ndtw(path, ref) == pytest.approx(math.exp(-5.0 / (5 * 3.0)))


def test_dtw_known_small_case():
    p = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    r = np.array([[0, 0, 0], [2, 0, 0]], dtype=float)
    assert M.dtw(p, r) == pytest.approx(1.0)
    assert M.dtw(r, p) == pytest.approx(1.0)


points = st.lists(
    st.tuples(*[st.floats(-5, 5, allow_nan=False, width=32)] * 3), min_size=1, max_size=7
)


@settings(max_examples=60, deadline=None)
@given(points, points)
def test_dtw_matches_brute_force(p, r):
    p, r = np.array(p, float), np.array(r, float)
    assert M.dtw(p, r) == pytest.approx(brute_dtw(p, r), rel=1e-9, abs=1e-9)


def test_unreachable_goal_is_failure_and_excluded():
    def geo(a, b):
        return math.inf if b[0] > 50 else euclid(a, b)

    ref = line(0, 4, 5)
    ok = M.episode_metrics("ok", ref, reference=ref, goal=ref[-1], geodesic=geo)
    bad = M.episode_metrics("bad", ref, reference=ref, goal=[100.0, 0, 0], geodesic=geo)
    assert isinstance(bad, M.EpisodeFailure)
    assert "unreachable" in bad.reason
    summary = M.aggregate([ok, bad])
    assert summary.n_episodes == 2 and summary.n_valid == 1
    assert [f.episode_id for f in summary.excluded] == ["bad"]
    assert all(math.isfinite(v) for v in summary.mean.values())
    assert summary.mean["sr"] == 1.0


def test_stop_point_unreachable_is_failure():
    def geo(a, b):
        return math.inf if a[1] > 5 else euclid(a, b)

    path = np.array([[0, 0, 0], [0, 10, 0]], dtype=float)
    res = M.episode_metrics("x", path, reference=path, goal=[1, 0, 0], geodesic=geo)
    assert isinstance(res, M.EpisodeFailure) and "stop point" in res.reason


def test_aggregate_means_and_bootstrap_ci():
    rng = np.random.default_rng(3)
    results = []
    for k in range(40):
        ref = line(0.0, 6.0, 7)
        end = rng.uniform(0.0, 10.0)
        path = line(0.0, end, 9)
        results.append(M.episode_metrics(str(k), path, ref, ref[-1], euclid))
    s = M.aggregate(results, n_bootstrap=500, seed=1)
    sr = np.mean([r.sr for r in results])
    assert s.mean["sr"] == pytest.approx(sr)
    for k in M.METRIC_NAMES:
        lo, hi = s.ci[k]
        assert lo <= s.mean[k] <= hi
    assert s.ci["sr"][1] - s.ci["sr"][0] > 0.0
    # seeded: identical intervals on a rerun, different with another seed
    assert M.aggregate(results, n_bootstrap=500, seed=1).ci == s.ci
    assert M.aggregate(results, n_bootstrap=500, seed=2).ci != s.ci
    d = s.as_dict()
    assert d["n_valid"] == 40 and len(d["ci"]) == len(M.METRIC_NAMES)


def test_aggregate_all_excluded_and_bad_inputs():
    s = M.aggregate([M.EpisodeFailure("1", "simulator crashed")])
    assert s.n_valid == 0 and s.mean == {} and s.ci == {}
    with pytest.raises(TypeError, match="results\\[0\\]"):
        M.aggregate([{"sr": 1.0}])  # type: ignore[list-item]
    f = M.EpisodeFailure("1", "x")
    with pytest.raises(ValueError, match="duplicate"):
        M.aggregate([f, f])


def test_input_validation_names_argument():
    with pytest.raises(ValueError, match="path: expected shape"):
        M.trajectory_length(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="goal"):
        M.navigation_error(np.zeros((2, 3)), [0.0, 1.0], euclid)
    with pytest.raises(ValueError, match="sr"):
        M.EpisodeMetrics("1", 1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5)
    with pytest.raises(ValueError, match="geodesic"):
        M.navigation_error(np.zeros((2, 3)), [1.0, 0, 0], lambda a, b: float("nan"))


def test_precomputed_goal_distances_are_used():
    path = line(0.0, 4.0, 5)

    def geo_fail(a, b):
        if not np.allclose(a, path[0]):
            raise AssertionError("geodesic called for a point with a precomputed distance")
        return euclid(a, b)

    given_d = np.array([4.0, 3.5, 2.5, 1.5, 0.5])  # pretend detours (geodesic > Euclidean)
    m = M.episode_metrics("g", path, path, path[-1], geo_fail, goal_distances=given_d)
    assert m.ne == 0.5 and m.sr == 1.0
    with pytest.raises(ValueError, match="goal_distances"):
        M.episode_metrics("g", path, path, path[-1], euclid, goal_distances=given_d[:3])
