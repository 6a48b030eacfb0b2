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


# --------------------------------------------------------------------------------------------
# Path (cluster) bootstrap
# --------------------------------------------------------------------------------------------


def _metrics(eid: str, sr: float) -> M.EpisodeMetrics:
    return M.EpisodeMetrics(eid, 1.0, 0.0 if sr else 5.0, sr, sr, sr, 0.5, 0.5 * sr)


def test_path_bootstrap_of_identical_paths_has_zero_width():
    """Every path: one paraphrase succeeds, two fail. Each path's mean is 1/3, so every
    resample of paths has mean 1/3; resampling episodes does not see that."""
    results = [_metrics(str(k), float(k % 3 == 0)) for k in range(60)]
    paths = {str(k): ("house", k // 3) for k in range(60)}
    by_path = M.aggregate(results, n_bootstrap=400, paths=paths)
    assert by_path.bootstrap_unit == "path" and by_path.n_paths == 20
    assert by_path.ci["sr"] == (pytest.approx(1 / 3, abs=1e-12), pytest.approx(1 / 3, abs=1e-12))
    by_episode = M.aggregate(results, n_bootstrap=400)
    assert by_episode.bootstrap_unit == "episode" and by_episode.n_paths is None
    assert by_episode.ci["sr"][1] - by_episode.ci["sr"][0] > 0.1
    assert by_path.mean == by_episode.mean
    d = by_path.as_dict()
    assert (d["bootstrap_unit"], d["n_paths"]) == ("path", 20)


def test_path_bootstrap_matches_the_normal_approximation_over_paths():
    """80 paths x 3 paraphrases sharing their 0/1 outcome, 24 successful paths: the path
    bootstrap's 95 % interval is close to p +- 1.96 sqrt(p (1 - p) / n_paths); the episode
    bootstrap's to the same with 240 episodes, sqrt(3) narrower."""
    n_paths, p = 80, 24 / 80
    results = [_metrics(f"{k}.{j}", float(k < 24)) for k in range(n_paths) for j in range(3)]
    paths = {f"{k}.{j}": k for k in range(n_paths) for j in range(3)}
    by_path = M.aggregate(results, n_bootstrap=4000, seed=0, paths=paths)
    by_episode = M.aggregate(results, n_bootstrap=4000, seed=0)
    half = 1.959964 * math.sqrt(p * (1 - p) / n_paths)  # 0.100
    lo, hi = by_path.ci["sr"]
    assert lo == pytest.approx(p - half, abs=0.015) and hi == pytest.approx(p + half, abs=0.015)
    elo, ehi = by_episode.ci["sr"]
    assert ehi - elo == pytest.approx(2 * half / math.sqrt(3), abs=0.02)
    assert (hi - lo) / (ehi - elo) == pytest.approx(math.sqrt(3), rel=0.15)


def test_path_bootstrap_equals_a_brute_force_loop():
    """Unequal path sizes: each resample's mean is over all episodes of the drawn paths."""
    rng = np.random.default_rng(7)
    values = rng.normal(size=(11, 2))
    labels = ["c", "a", "a", "b", "c", "c", "d", "a", "b", "e", "c"]
    got = M.bootstrap_ci(values, 300, 0.9, np.random.default_rng(3), clusters=labels)
    keys = sorted(set(labels))
    draws = np.random.default_rng(3).integers(0, len(keys), size=(300, len(keys)))
    means = []
    for row in draws:
        picked = [values[i] for c in row for i, lab in enumerate(labels) if lab == keys[c]]
        means.append(np.mean(picked, axis=0))
    expect = np.quantile(np.array(means), [0.05, 0.95], axis=0).T
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-12)
    # the row order does not matter; singleton clusters are the episode bootstrap
    perm = rng.permutation(11)
    shuffled = M.bootstrap_ci(
        values[perm], 300, 0.9, np.random.default_rng(3), clusters=[labels[i] for i in perm]
    )
    np.testing.assert_allclose(shuffled, got, rtol=0, atol=1e-12)
    single = M.bootstrap_ci(values, 300, 0.9, np.random.default_rng(3), clusters=range(11))
    plain = M.bootstrap_ci(values, 300, 0.9, np.random.default_rng(3))
    np.testing.assert_allclose(single, plain, rtol=0, atol=1e-12)


def test_path_bootstrap_is_seeded_and_checks_its_inputs():
    results = [_metrics(str(k), float(k % 5 < 2)) for k in range(30)]
    paths = {str(k): k // 2 for k in range(30)}
    s = M.aggregate(results, n_bootstrap=300, seed=1, paths=paths)
    assert M.aggregate(results, n_bootstrap=300, seed=1, paths=paths).ci == s.ci
    assert M.aggregate(results, n_bootstrap=300, seed=2, paths=paths).ci != s.ci
    with pytest.raises(ValueError, match=r"paths: expected the path of every valid episode.*'29'"):
        M.aggregate(results, paths={k: v for k, v in paths.items() if k != "29"})
    with pytest.raises(ValueError, match=r"clusters: expected one label per row of values \(3\)"):
        M.bootstrap_ci(np.zeros(3), clusters=[0, 1])
    with pytest.raises(ValueError, match="bootstrap_unit"):
        M.MetricsSummary(0, 0, bootstrap_unit="house")
