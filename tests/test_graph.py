"""Tests for vln_policy.graph (topological map)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vln_policy.graph import NodeKind, TopologicalMap, TopoMapConfig


def floyd_warshall(w: np.ndarray) -> np.ndarray:
    """All-pairs shortest paths on a dense weight matrix (inf = no edge)."""
    d = w.copy()
    np.fill_diagonal(d, 0.0)
    for k in range(d.shape[0]):
        d = np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :])
    return d


def random_map(rng: np.random.Generator, n: int, p_edge: float) -> TopologicalMap:
    tmap = TopologicalMap(TopoMapConfig(merge_radius=0.0))
    for pos in rng.uniform(-10, 10, size=(n, 3)):
        tmap.add_node(pos, NodeKind(int(rng.integers(0, 3))))
    for a in range(n):
        for b in range(a + 1, n):
            if rng.random() < p_edge:
                tmap.add_edge(a, b)
    return tmap


def path_length(tmap: TopologicalMap, path: list[int]) -> float:
    return sum(tmap.edge_length(a, b) for a, b in zip(path[:-1], path[1:], strict=True))


def test_merge_within_radius_and_kind_priority():
    tmap = TopologicalMap()
    v = tmap.arrive([0.0, 0.0, 0.0])
    (c,) = tmap.add_candidates([[2.0, 0.0, 0.0]])
    la = tmap.add_lookahead(c, [[4.0, 0.0, 0.0], [2.3, 0.0, 0.0]])
    assert la[1] == c  # a lookahead node 0.3 m from the candidate merges into it
    assert tmap.kind(c) is NodeKind.CANDIDATE  # candidate wins over lookahead
    np.testing.assert_allclose(tmap.position(c), [2.0, 0.0, 0.0])
    assert tmap.n_nodes == 3
    # a second observation of the candidate from another place averages its position
    (c2,) = tmap.add_candidates([[2.4, 0.0, 0.0]], parent=v)
    assert c2 == c
    np.testing.assert_allclose(tmap.position(c), [2.2, 0.0, 0.0])
    # just outside the radius: a new node
    far = tmap.add_node([0.0, 0.51, 0.0], NodeKind.CANDIDATE)
    assert far == 3 and tmap.n_nodes == 4
    # merging into a visited node never downgrades or moves it
    again = tmap.add_node([0.2, 0.0, 0.0], NodeKind.CANDIDATE, connect_to=far)
    assert again == v and tmap.kind(v) is NodeKind.VISITED
    np.testing.assert_allclose(tmap.position(v), [0.0, 0.0, 0.0])
    assert tmap.has_edge(v, far)


def test_candidate_becomes_visited_on_arrival_keeping_edges():
    tmap = TopologicalMap()
    a = tmap.arrive([0.0, 0.0, 0.0], feature=np.ones(4))
    c1, c2 = tmap.add_candidates([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]], features=[np.zeros(4)] * 2)
    (la,) = tmap.add_lookahead(c1, [[4.0, 0.0, 0.0]])
    b = tmap.arrive([2.1, 0.1, 0.0], feature=np.full(4, 2.0), target=c1)
    assert b == c1 and tmap.current == c1
    assert tmap.kind(c1) is NodeKind.VISITED
    np.testing.assert_allclose(tmap.position(c1), [2.1, 0.1, 0.0])  # the agent's real position
    np.testing.assert_allclose(tmap.feature(c1), np.full(4, 2.0))
    assert tmap.neighbours(c1) == sorted([a, la])
    assert tmap.lookahead_of(c1) == [la]
    assert tmap.nodes_of_kind(NodeKind.CANDIDATE).tolist() == [c2]
    assert tmap.nodes_of_kind(NodeKind.VISITED).tolist() == [a, c1]
    # arriving far from every node creates a new visited node joined to the previous one
    d = tmap.arrive([2.1, 3.0, 0.0])
    assert d == 4 and tmap.has_edge(c1, d)
    feats, mask = tmap.feature_matrix()
    assert feats.shape == (5, 4) and mask.tolist() == [True, True, True, False, False]


def test_features_average_for_repeated_candidates_and_shape_checked():
    tmap = TopologicalMap()
    tmap.arrive([0.0, 0.0, 0.0])
    (c,) = tmap.add_candidates([[1.0, 0.0, 0.0]], features=[np.array([1.0, 0.0])])
    tmap.add_candidates([[1.0, 0.2, 0.0]], features=[np.array([0.0, 1.0])])
    np.testing.assert_allclose(tmap.feature(c), [0.5, 0.5])
    assert tmap.node(c).n_observations == 2
    with pytest.raises(ValueError, match=r"feature: expected shape \[2\]"):
        tmap.add_node([5.0, 5.0, 0.0], NodeKind.CANDIDATE, feature=np.zeros(3))


@pytest.mark.parametrize("seed", range(5))
def test_distances_match_floyd_warshall(seed):
    rng = np.random.default_rng(seed)
    tmap = random_map(rng, n=12, p_edge=0.25)
    d = tmap.distance_matrix()
    w = np.full((12, 12), np.inf)
    p = tmap.positions
    for a, b in tmap.edges:
        w[a, b] = w[b, a] = np.linalg.norm(p[a] - p[b])
    np.testing.assert_allclose(d, floyd_warshall(w), rtol=1e-12)
    np.testing.assert_allclose(d, d.T)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 9))
def test_shortest_paths_are_valid_and_optimal(seed, n):
    rng = np.random.default_rng(seed)
    tmap = random_map(rng, n=n, p_edge=0.35)
    d = tmap.distance_matrix()
    for s in range(n):
        for t in range(n):
            path = tmap.shortest_path(s, t)
            if math.isinf(d[s, t]):
                assert path is None
                continue
            assert path[0] == s and path[-1] == t
            assert all(tmap.has_edge(a, b) for a, b in zip(path[:-1], path[1:], strict=True))
            assert path_length(tmap, path) == pytest.approx(d[s, t], rel=1e-9, abs=1e-12)


def test_unreachable_nodes_give_inf_and_no_path():
    tmap = TopologicalMap()
    a = tmap.arrive([0.0, 0.0, 0.0])
    b = tmap.arrive([1.0, 0.0, 0.0])
    island = tmap.add_node([10.0, 0.0, 0.0], NodeKind.CANDIDATE)
    d = tmap.distance_matrix()
    assert d[a, b] == pytest.approx(1.0)
    assert math.isinf(d[a, island]) and math.isinf(d[island, b])
    assert d[island, island] == 0.0
    assert tmap.shortest_path(a, island) is None
    assert tmap.path_from_current(a) == [b, a]
    assert tmap.path_from_current(b) == [b]


def test_path_from_current_prefers_shorter_route_and_cache_invalidates():
    tmap = TopologicalMap()
    a = tmap.arrive([0.0, 0.0, 0.0])
    b = tmap.arrive([2.0, 0.0, 0.0])
    c = tmap.arrive([2.0, 2.0, 0.0])
    far = tmap.add_node([0.0, 2.0, 0.0], NodeKind.CANDIDATE, connect_to=a)
    assert tmap.path_from_current(far) == [c, b, a, far]
    assert tmap.distances_from(c)[far] == pytest.approx(6.0)
    tmap.add_edge(c, far)  # a shortcut: the cached distances must be recomputed
    assert tmap.path_from_current(far) == [c, far]
    assert tmap.distances_from(c)[far] == pytest.approx(2.0)


def test_remove_lookahead_renumbers():
    tmap = TopologicalMap()
    a = tmap.arrive([0.0, 0.0, 0.0])
    (c,) = tmap.add_candidates([[2.0, 0.0, 0.0]])
    assert tmap.add_lookahead(c, [[4.0, 0.0, 0.0], [2.0, 2.0, 0.0]]) == [2, 3]
    c3 = tmap.add_node([0.0, -2.0, 0.0], NodeKind.CANDIDATE, connect_to=a)
    mapping = tmap.clear_lookahead()
    assert mapping.tolist() == [0, 1, -1, -1, 2]
    assert tmap.n_nodes == 3 and tmap.nodes_of_kind(NodeKind.LOOKAHEAD).size == 0
    assert tmap.edges == [(0, 1), (0, 2)]
    assert tmap.current == a and int(mapping[c3]) == 2
    assert tmap.distance_matrix().shape == (3, 3)
    with pytest.raises(ValueError, match="current node"):
        tmap.remove_nodes([a])


def test_bad_arguments_raise_with_names():
    with pytest.raises(ValueError, match="merge_radius"):
        TopoMapConfig(merge_radius=-1.0)
    tmap = TopologicalMap()
    with pytest.raises(ValueError, match="parent"):
        tmap.add_candidates([[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="position"):
        tmap.add_node([1.0, 0.0], NodeKind.VISITED)
    tmap.arrive([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"source: expected a node id in \[0, 1\), got 5"):
        tmap.shortest_path(5, 0)
    with pytest.raises(ValueError, match="features: expected 2"):
        tmap.add_candidates([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], features=[np.zeros(2)])
    with pytest.raises(ValueError, match="different nodes"):
        tmap.add_edge(0, 0)
    assert TopologicalMap().distance_matrix().shape == (0, 0)
    assert TopologicalMap().nearest([0.0, 0.0, 0.0]) == (-1, math.inf)
