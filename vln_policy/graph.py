"""Topological map of the lookahead VLN policy (ETPNav-style, with HNR lookahead nodes).

Nodes have a kind, a world-frame position ``[3]`` (metres) and an optional feature vector:

- ``VISITED``: places the agent has stood at (feature: mean of its 12 observed views);
- ``CANDIDATE``: navigable places predicted around visited nodes, not yet visited (ETPNav's
  "ghost" nodes; feature: the candidate's representation);
- ``LOOKAHEAD``: navigable places predicted around a candidate from its rendered panorama.

Adding a node within ``merge_radius`` (0.5 m) of an existing node merges it into the nearest
one: the higher kind wins (visited > candidate > lookahead) and takes the new position and
feature; two candidates (or two lookahead nodes) average their positions and features over
observations; a visited node keeps its position. Edges of both are kept. When the agent
arrives within the merge radius of a candidate, that candidate becomes visited.

Edges are undirected and weighted by the Euclidean distance between their end nodes' current
positions. Map distances and shortest paths come from ``scipy.sparse.csgraph.dijkstra``;
unreachable pairs have distance ``inf``.

Example::

    >>> tmap = TopologicalMap()
    >>> a = tmap.arrive([0.0, 0.0, 0.0])
    >>> c = tmap.add_candidates([[2.0, 0.0, 0.0]])[0]
    >>> float(tmap.distance_matrix()[a, c])
    2.0
    >>> b = tmap.arrive([2.2, 0.0, 0.0])  # within 0.5 m: the candidate becomes visited
    >>> b == c, tmap.kind(b) is NodeKind.VISITED
    (True, True)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from scipy.sparse.csgraph import csgraph_from_dense, dijkstra

from hnr_taichi import checks

logger = logging.getLogger(__name__)


class NodeKind(IntEnum):
    """Node kinds, ordered by merge priority (a higher value wins a merge)."""

    LOOKAHEAD = 0
    CANDIDATE = 1
    VISITED = 2


@dataclass(frozen=True)
class TopoMapConfig:
    """Configuration of a `TopologicalMap`."""

    merge_radius: float = 0.5  # a new node within this distance (m) of a node merges into it

    def __post_init__(self) -> None:
        checks.number(
            "merge_radius",
            self.merge_radius,
            minimum=0,
            what="a finite number >= 0 (metres)",
            wrong_type=ValueError,
        )


@dataclass(frozen=True)
class MapNode:
    """A read-only snapshot of one node."""

    node_id: int  # index in the map (changes only when nodes are removed)
    kind: NodeKind  # visited / candidate / lookahead
    position: tuple[float, float, float]  # world position [x, y, z] in metres
    feature: Any  # feature vector [dim] (numpy or torch), or None
    n_observations: int  # how many additions were merged into this node at its current kind


def _as_position(name: str, value: object) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite coordinates [x, y, z], got {value!r}")
    return arr


def _as_positions(name: str, value: object) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 3)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"{name}: expected finite positions of shape [n_nodes, 3], got {tuple(arr.shape)}"
        )
    return arr


class TopologicalMap:
    """Graph of visited, candidate and lookahead nodes with map distances and shortest paths.

    Node ids are consecutive integers ``0 .. n_nodes - 1`` in order of creation; only
    `remove_nodes` renumbers them (and returns the mapping).
    """

    def __init__(self, config: TopoMapConfig | None = None) -> None:
        self.config = TopoMapConfig() if config is None else config
        if not isinstance(self.config, TopoMapConfig):
            raise TypeError(f"config: expected TopoMapConfig, got {type(config).__name__}")
        self._positions = np.zeros((0, 3), dtype=np.float64)
        self._kinds: list[NodeKind] = []
        self._features: list[Any] = []
        self._n_obs: list[int] = []
        self._adj: list[set[int]] = []
        self._feature_shape: tuple[int, ...] | None = None
        self._current: int | None = None
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    # ---------------------------------------------------------------- inspection

    def __len__(self) -> int:
        return len(self._kinds)

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return len(self._kinds)

    @property
    def current(self) -> int | None:
        """The node the agent stands at (None before the first `arrive`)."""
        return self._current

    @property
    def positions(self) -> np.ndarray:
        """Node positions ``[n_nodes, 3]`` (a copy)."""
        return self._positions.copy()

    @property
    def kinds(self) -> np.ndarray:
        """Node kinds ``[n_nodes]`` as ints (`NodeKind` values)."""
        return np.array([int(k) for k in self._kinds], dtype=np.int64)

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Undirected edges as sorted pairs ``(a, b)`` with ``a < b``."""
        return sorted((a, b) for a, nbrs in enumerate(self._adj) for b in nbrs if a < b)

    def _check_node(self, node: int, name: str = "node") -> int:
        n = self.n_nodes
        return checks.integer(name, node, minimum=0, maximum=n - 1, what=f"a node id in [0, {n})")

    def kind(self, node: int) -> NodeKind:
        """The kind of ``node``."""
        return self._kinds[self._check_node(node)]

    def position(self, node: int) -> np.ndarray:
        """The position ``[3]`` of ``node`` (a copy)."""
        return self._positions[self._check_node(node)].copy()

    def feature(self, node: int) -> Any:
        """The feature vector ``[dim]`` of ``node``, or None."""
        return self._features[self._check_node(node)]

    def features(self) -> list[Any]:
        """Feature of every node (None where missing), in node order."""
        return list(self._features)

    def feature_matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """Features ``[n_nodes, dim]`` float32 (zeros where missing) and their mask ``[n_nodes]``.

        Torch features are detached and moved to the CPU; use `features` to keep autograd.
        """
        dim = int(np.prod(self._feature_shape)) if self._feature_shape is not None else 0
        out = np.zeros((self.n_nodes, dim), dtype=np.float32)
        mask = np.zeros(self.n_nodes, dtype=bool)
        for k, f in enumerate(self._features):
            if f is not None:
                if hasattr(f, "detach"):
                    f = f.detach().cpu().numpy()
                out[k] = np.asarray(f, dtype=np.float32)
                mask[k] = True
        return out, mask

    def node(self, node: int) -> MapNode:
        """A snapshot of ``node``."""
        k = self._check_node(node)
        x, y, z = (float(v) for v in self._positions[k])
        return MapNode(k, self._kinds[k], (x, y, z), self._features[k], self._n_obs[k])

    def nodes_of_kind(self, kind: NodeKind) -> np.ndarray:
        """Ids ``[n]`` of the nodes of ``kind``, ascending."""
        kind = NodeKind(kind)
        return np.array([k for k, v in enumerate(self._kinds) if v == kind], dtype=np.int64)

    def neighbours(self, node: int, kind: NodeKind | None = None) -> list[int]:
        """Sorted ids of the nodes joined to ``node`` by an edge (optionally of one kind)."""
        nbrs = sorted(self._adj[self._check_node(node)])
        if kind is None:
            return nbrs
        kind = NodeKind(kind)
        return [b for b in nbrs if self._kinds[b] == kind]

    def lookahead_of(self, candidate: int) -> list[int]:
        """Lookahead nodes attached to ``candidate`` (its branch in the path-branch score)."""
        return self.neighbours(candidate, NodeKind.LOOKAHEAD)

    def has_edge(self, a: int, b: int) -> bool:
        """Whether an edge joins ``a`` and ``b``."""
        return self._check_node(b, "b") in self._adj[self._check_node(a, "a")]

    def edge_length(self, a: int, b: int) -> float:
        """Euclidean length of the edge ``a - b``; ValueError if there is none."""
        if not self.has_edge(a, b):
            raise ValueError(f"(a, b): expected an existing edge, got ({a}, {b})")
        return float(np.linalg.norm(self._positions[a] - self._positions[b]))

    def nearest(self, position: object) -> tuple[int, float]:
        """The node nearest to ``position`` ``[3]`` and its distance; ``(-1, inf)`` if empty."""
        p = _as_position("position", position)
        if self.n_nodes == 0:
            return -1, math.inf
        d = np.linalg.norm(self._positions - p, axis=1)
        k = int(np.argmin(d))
        return k, float(d[k])

    # ---------------------------------------------------------------- mutation

    def _check_feature(self, feature: Any) -> Any:
        if feature is None:
            return None
        shape = tuple(getattr(feature, "shape", np.shape(feature)))
        if len(shape) != 1:
            raise ValueError(f"feature: expected a vector of shape [dim], got shape {shape}")
        if self._feature_shape is None:
            self._feature_shape = shape
        elif shape != self._feature_shape:
            raise ValueError(
                f"feature: expected shape {list(self._feature_shape)} like the other nodes, "
                f"got {list(shape)}"
            )
        return feature if hasattr(feature, "shape") else np.asarray(feature, dtype=np.float32)

    def _merge_target(self, position: np.ndarray, prefer: int | None) -> int | None:
        if self.n_nodes == 0:
            return None
        d = np.linalg.norm(self._positions - position, axis=1)
        if prefer is not None and d[prefer] <= self.config.merge_radius:
            return prefer
        k = int(np.argmin(d))
        return k if d[k] <= self.config.merge_radius else None

    def add_node(
        self,
        position: object,
        kind: NodeKind,
        feature: Any = None,
        connect_to: int | Iterable[int] | None = None,
        prefer: int | None = None,
    ) -> int:
        """Add a node, or merge it into the nearest node within the merge radius.

        Merge rules (``t`` the existing node): a higher ``kind`` upgrades ``t`` and replaces
        its position and feature (by None if ``feature`` is None); the same kind averages
        position and feature over observations (a visited node keeps its position and takes
        the newest feature); a lower kind changes nothing. Requested edges are added to the
        resulting node either way
        (self-loops are dropped).

        Args:
            position: world position ``[3]`` in metres.
            kind: `NodeKind` of the new node.
            feature: optional feature vector ``[dim]`` (numpy array or torch tensor); all
                nodes must share one ``dim``.
            connect_to: node id(s) to join to the new (or merged) node by an edge.
            prefer: a node to merge into, if it lies within the merge radius, instead of the
                nearest one.

        Returns:
            The id of the new or merged node.
        """
        p = _as_position("position", position)
        kind = NodeKind(kind)
        feature = self._check_feature(feature)
        targets: list[int] = []
        if connect_to is not None:
            items = [connect_to] if isinstance(connect_to, (int, np.integer)) else connect_to
            targets = [self._check_node(t, "connect_to") for t in items]
        if prefer is not None:
            prefer = self._check_node(prefer, "prefer")

        t = self._merge_target(p, prefer)
        if t is None:
            t = self.n_nodes
            self._positions = np.concatenate([self._positions, p[None]], axis=0)
            self._kinds.append(kind)
            self._features.append(feature)
            self._n_obs.append(1)
            self._adj.append(set())
        elif kind > self._kinds[t]:
            logger.debug("node %d: %s -> %s", t, self._kinds[t].name, kind.name)
            self._kinds[t] = kind
            self._positions[t] = p
            self._features[t] = feature  # the old kind's feature is another representation
            self._n_obs[t] = 1
        elif kind == self._kinds[t]:
            n = self._n_obs[t]
            if kind != NodeKind.VISITED:
                self._positions[t] = (self._positions[t] * n + p) / (n + 1)
                old = self._features[t]
                if feature is not None:
                    self._features[t] = feature if old is None else (old * n + feature) / (n + 1)
            elif feature is not None:
                self._features[t] = feature
            self._n_obs[t] = n + 1
        for s in targets:
            if s != t:
                self._adj[t].add(s)
                self._adj[s].add(t)
        self._cache = None
        return t

    def add_edge(self, a: int, b: int) -> None:
        """Join ``a`` and ``b`` by an undirected edge (length: their Euclidean distance)."""
        a, b = self._check_node(a, "a"), self._check_node(b, "b")
        if a == b:
            raise ValueError(f"(a, b): expected two different nodes, got ({a}, {b})")
        self._adj[a].add(b)
        self._adj[b].add(a)
        self._cache = None

    def arrive(self, position: object, feature: Any = None, target: int | None = None) -> int:
        """The agent now stands at ``position``: add or merge a visited node and make it current.

        The node is joined to the previous current node. A candidate or lookahead node within
        the merge radius becomes visited (``target``, the node the agent was heading for, is
        preferred when within the radius); its edges are kept.

        Args:
            position: agent position ``[3]``.
            feature: the visited node's feature ``[dim]`` (e.g. mean of its 12 views).
            target: optional id of the node the agent navigated to.

        Returns:
            The current node's id.
        """
        node = self.add_node(
            position, NodeKind.VISITED, feature, connect_to=self._current, prefer=target
        )
        if target is not None and node != target:
            logger.debug("arrived at node %d, not at target %d", node, target)
        self._current = node
        return node

    def add_candidates(
        self,
        positions: object,
        features: Sequence[Any] | None = None,
        parent: int | None = None,
    ) -> list[int]:
        """Add candidate nodes observed from ``parent`` (default: the current node).

        Args:
            positions: ``[n_candidates, 3]`` world positions.
            features: optional sequence of ``n_candidates`` feature vectors ``[dim]``.
            parent: the visited node they are seen from; each candidate gets an edge to it.

        Returns:
            The ids of the (new or merged) nodes, one per row of ``positions``.
        """
        return self._add_many(positions, features, parent, NodeKind.CANDIDATE)

    def add_lookahead(
        self, candidate: int, positions: object, features: Sequence[Any] | None = None
    ) -> list[int]:
        """Add lookahead nodes predicted around ``candidate``, each joined to it by an edge."""
        return self._add_many(positions, features, candidate, NodeKind.LOOKAHEAD)

    def _add_many(
        self, positions: object, features: Sequence[Any] | None, parent: int | None, kind: NodeKind
    ) -> list[int]:
        pos = _as_positions("positions", positions)
        if features is not None and len(features) != pos.shape[0]:
            raise ValueError(
                f"features: expected {pos.shape[0]} feature vectors (one per position), "
                f"got {len(features)}"
            )
        if parent is None:
            parent = self._current
        if parent is None:
            raise ValueError("parent: expected a node id (no current node yet), got None")
        parent = self._check_node(parent, "parent")
        return [
            self.add_node(p, kind, None if features is None else features[k], connect_to=parent)
            for k, p in enumerate(pos)
        ]

    def remove_nodes(self, nodes: Iterable[int]) -> np.ndarray:
        """Remove nodes and their edges; the remaining nodes are renumbered in order.

        Args:
            nodes: ids to remove (the current node cannot be removed).

        Returns:
            ``[old_n_nodes]`` int64 map from old id to new id (-1 for removed nodes).
        """
        drop = {self._check_node(n, "nodes") for n in nodes}
        if self._current is not None and self._current in drop:
            raise ValueError(f"nodes: cannot remove the current node {self._current}")
        keep = [k for k in range(self.n_nodes) if k not in drop]
        mapping = np.full(self.n_nodes, -1, dtype=np.int64)
        mapping[keep] = np.arange(len(keep))
        self._positions = self._positions[keep]
        self._kinds = [self._kinds[k] for k in keep]
        self._features = [self._features[k] for k in keep]
        self._n_obs = [self._n_obs[k] for k in keep]
        self._adj = [{int(mapping[b]) for b in self._adj[k] if mapping[b] >= 0} for k in keep]
        if self._current is not None:
            self._current = int(mapping[self._current])
        if not any(f is not None for f in self._features):
            self._feature_shape = None
        self._cache = None
        return mapping

    def clear_lookahead(self) -> np.ndarray:
        """Remove every lookahead node (they are re-predicted each step); see `remove_nodes`."""
        return self.remove_nodes(self.nodes_of_kind(NodeKind.LOOKAHEAD).tolist())

    # ---------------------------------------------------------------- distances and paths

    def weight_matrix(self) -> np.ndarray:
        """Dense edge lengths ``[n_nodes, n_nodes]``: Euclidean length, ``inf`` for no edge."""
        n = self.n_nodes
        w = np.full((n, n), np.inf)
        pairs = np.array(self.edges, dtype=np.int64).reshape(-1, 2)
        a, b = pairs[:, 0], pairs[:, 1]
        lengths = np.linalg.norm(self._positions[a] - self._positions[b], axis=1)
        w[a, b] = lengths
        w[b, a] = lengths
        return w

    def _shortest(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            n = self.n_nodes
            if n == 0:
                self._cache = (np.zeros((0, 0)), np.zeros((0, 0), dtype=np.int64))
            else:
                graph = csgraph_from_dense(self.weight_matrix(), null_value=np.inf)
                dist, pred = dijkstra(graph, directed=False, return_predecessors=True)
                self._cache = (np.asarray(dist, dtype=np.float64), np.asarray(pred, np.int64))
        return self._cache

    def distance_matrix(self) -> np.ndarray:
        """Pairwise map (shortest-path) distances ``[n_nodes, n_nodes]``; ``inf`` if unreachable.

        Computed with ``scipy.sparse.csgraph.dijkstra`` and cached until the map changes.
        """
        return self._shortest()[0].copy()

    def distances_from(self, node: int) -> np.ndarray:
        """Map distances ``[n_nodes]`` from ``node`` to every node."""
        return self._shortest()[0][self._check_node(node)].copy()

    def shortest_path(self, source: int, target: int) -> list[int] | None:
        """Node ids along a shortest path from ``source`` to ``target`` (both included).

        Returns:
            ``[source, ..., target]``, ``[source]`` when they are equal, None if unreachable.
        """
        s, t = self._check_node(source, "source"), self._check_node(target, "target")
        dist, pred = self._shortest()
        if not math.isfinite(dist[s, t]):
            return None
        path = [t]
        while path[-1] != s:
            path.append(int(pred[s, path[-1]]))
        return path[::-1]

    def path_from_current(self, target: int) -> list[int] | None:
        """Shortest path from the current node to ``target`` (see `shortest_path`)."""
        if self._current is None:
            raise ValueError("current: expected a current node (call arrive first), got None")
        return self.shortest_path(self._current, target)
