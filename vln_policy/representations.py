"""Candidate representations of the lookahead policy, behind one interface.

Every representation takes the same `CandidateQuery` (the agent's pose, its current 12-view
features and the waypoint predictor's candidates) and an optional view-set encoder (the
policy's `PolicyModel.encode_views`, so all variants share the one panorama encoder and the
comparison is fair), and returns `CandidateNodes`:

- `SingleViewRepresentation` (ETPNav-style, no lookahead): a candidate is the current view
  facing it (view ``round(angle / 30 deg) mod 12``).
- `HNRLookaheadRepresentation`: a ``renderer`` (the HNR model, provided elsewhere) predicts
  the 12-view features and depth of each candidate's panorama; the candidate is that
  panorama, and the waypoint predictor on the predicted depth gives its lookahead nodes.
- `GroundTruthLookaheadRepresentation`: the same with a ``renderer`` that renders the real
  views at the candidate and CLIP-encodes them (the upper bound).

Conventions: angles are counter-clockwise (world z up), relative to the agent's heading. A
candidate's panorama is taken at the candidate's position with heading ``agent_heading +
angle`` (the direction of travel): its view ``k`` looks at that heading ``+ k * 30 deg``. The
view angles given to the encoder are relative to the node's *reference heading*: ``k * 30
deg`` for a panorama; for a single view toward a node, the view's direction minus the
direction toward the node.

A lookahead node's feature is the predicted (or real) view of its candidate's panorama that
faces it; waypoints shorter than ``exclude_radius`` from the candidate, or that land within
``exclude_radius`` of the agent, are dropped (they would merge with existing nodes). Lookahead
nodes look forward: a waypoint more than ``max_turn`` from the candidate's direction of travel,
or (``beyond_candidate``) no farther from the agent than its candidate, is dropped before the
best ``max_lookahead`` are kept (the waypoint predictor's top openings of a candidate's
panorama otherwise point back the way the agent came in most cases).
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import torch

from hnr_taichi import checks
from hnr_taichi.geometry import N_VIEWS, VIEW_STEP, wrap_angle
from vln_policy.waypoints import WaypointCandidates, WaypointPredictor

__all__ = [
    "CandidateQuery",
    "CandidateNodes",
    "RenderedPanoramas",
    "PanoramaRenderer",
    "ViewSetEncoder",
    "CandidateRepresentation",
    "SingleViewRepresentation",
    "HNRLookaheadRepresentation",
    "GroundTruthLookaheadRepresentation",
    "candidate_positions",
    "mean_view_encoder",
]

logger = logging.getLogger(__name__)


class CandidateQuery(NamedTuple):
    """What every representation gets, for one agent and its candidates.

    Attributes:
        agent_position: ``[3]`` world position (metres).
        agent_heading: ``[]`` radians, counter-clockwise from +x (a float is accepted).
        view_features: ``[12, D]`` CLIP embeddings of the current panorama's views (view ``k``
            at heading + k * 30 deg).
        candidate_angles: ``[n_candidates]`` rad relative to the heading (counter-clockwise).
        candidate_distances: ``[n_candidates]`` metres.
    """

    agent_position: torch.Tensor
    agent_heading: torch.Tensor | float
    view_features: torch.Tensor
    candidate_angles: torch.Tensor
    candidate_distances: torch.Tensor


class RenderedPanoramas(NamedTuple):
    """What a `PanoramaRenderer` returns for ``n`` poses.

    Attributes:
        view_features: ``[n, 12, D]`` view embeddings (view ``k`` at heading + k * 30 deg).
        depth: ``[n, 12, H, W]`` metres (0 = no return), for the waypoint predictor.
    """

    view_features: torch.Tensor
    depth: torch.Tensor


PanoramaRenderer = Callable[[torch.Tensor, torch.Tensor], RenderedPanoramas]
"""``renderer(positions [n, 3], headings [n]) -> RenderedPanoramas``."""

ViewSetEncoder = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``encoder(views [n, n_views, D], view_mask [n, n_views], view_angles [n, n_views])``
-> ``[n, F]``."""


class CandidateNodes(NamedTuple):
    """Candidate nodes and lookahead nodes from a `CandidateRepresentation`.

    Attributes:
        positions: ``[n_candidates, 3]`` world positions.
        headings: ``[n_candidates]`` reference heading of each candidate (direction of travel).
        features: ``[n_candidates, F]`` node features (from the encoder).
        lookahead_positions: ``[n_lookahead, 3]``.
        lookahead_features: ``[n_lookahead, F]``.
        lookahead_parent: ``[n_lookahead]`` int64 index of the candidate (row of
            ``positions``) each lookahead node belongs to.
        lookahead_scores: ``[n_lookahead]`` waypoint heatmap scores.
    """

    positions: torch.Tensor
    headings: torch.Tensor
    features: torch.Tensor
    lookahead_positions: torch.Tensor
    lookahead_features: torch.Tensor
    lookahead_parent: torch.Tensor
    lookahead_scores: torch.Tensor


def mean_view_encoder(
    views: torch.Tensor, view_mask: torch.Tensor, view_angles: torch.Tensor
) -> torch.Tensor:
    """The parameter-free encoder: masked mean of the views, ``[n, n_views, D] -> [n, D]``."""
    del view_angles
    w = view_mask.to(views.dtype)[..., None]
    return (views * w).sum(dim=1) / w.sum(dim=1).clamp(min=1.0)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Angles to ``(-pi, pi]``: the mirror image of :func:`hnr_taichi.geometry.wrap_angle`.

    Bit for bit ``pi - ((pi - angle) mod 2 pi)`` (a zero stays positive), the arithmetic the
    shipped policies were trained and evaluated with; ``[-pi, pi)`` itself would round half the
    float32 view angles one ulp differently. No caller is at the boundary (the view offsets lie
    within half a view step of 0, the turn limit compares ``abs``).
    """
    return 0.0 - wrap_angle(-angle)


def candidate_positions(query: CandidateQuery) -> tuple[torch.Tensor, torch.Tensor]:
    """World positions ``[n, 3]`` and headings ``[n]`` (direction of travel) of the candidates:
    ``p + r [cos(h + a), sin(h + a), 0]``."""
    heading = torch.as_tensor(query.agent_heading, dtype=torch.float32)
    pos = query.agent_position.float()
    heading = heading.to(pos.device)
    headings = heading + query.candidate_angles.float()
    r = query.candidate_distances.float()
    offset = torch.stack(
        [r * torch.cos(headings), r * torch.sin(headings), torch.zeros_like(r)], -1
    )
    return pos[None] + offset, headings


def _check_query(query: CandidateQuery) -> None:
    if not isinstance(query, CandidateQuery):
        raise TypeError(f"query: expected CandidateQuery, got {type(query).__name__}")
    for name in CandidateQuery._fields:
        value = getattr(query, name)
        if (
            name == "agent_heading"
            and isinstance(value, (int, float))
            and not isinstance(value, bool)
        ):
            continue
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"query.{name}: expected a torch.Tensor, got {type(value).__name__}")
    if query.agent_position.shape != (3,):
        raise ValueError(
            f"query.agent_position: expected shape [3], got {list(query.agent_position.shape)}"
        )
    if isinstance(query.agent_heading, torch.Tensor) and query.agent_heading.numel() != 1:
        raise ValueError(
            f"query.agent_heading: expected a scalar, got shape {list(query.agent_heading.shape)}"
        )
    vf = query.view_features
    if vf.ndim != 2 or vf.shape[0] != N_VIEWS:
        raise ValueError(f"query.view_features: expected shape [12, D], got {list(vf.shape)}")
    a, d = query.candidate_angles, query.candidate_distances
    if a.ndim != 1 or d.shape != a.shape:
        raise ValueError(
            "query.candidate_distances: expected the shape [n_candidates] of candidate_angles "
            f"{list(a.shape)}, got {list(d.shape)}"
        )


class CandidateRepresentation(ABC):
    """How candidate nodes (and their lookahead nodes) are represented.

    Call with a `CandidateQuery` and optionally a `ViewSetEncoder` (default:
    `mean_view_encoder`); returns `CandidateNodes`. Differentiable through the encoder.
    """

    name: ClassVar[str]  # short name used in configs and result tables
    uses_lookahead: ClassVar[bool]  # whether it predicts lookahead nodes

    def __call__(
        self, query: CandidateQuery, encoder: ViewSetEncoder | None = None
    ) -> CandidateNodes:
        """Represent the candidates of ``query`` (see the class docstring)."""
        _check_query(query)
        if encoder is not None and not callable(encoder):
            raise TypeError(f"encoder: expected a callable or None, got {type(encoder).__name__}")
        return self._represent(query, mean_view_encoder if encoder is None else encoder)

    @abstractmethod
    def _represent(self, query: CandidateQuery, encoder: ViewSetEncoder) -> CandidateNodes:
        """The variant's work, on a validated query."""

    @staticmethod
    def _empty_lookahead(
        features: torch.Tensor, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        dim = features.shape[-1]
        return (
            torch.zeros(0, 3, device=device),
            features.new_zeros(0, dim),
            torch.zeros(0, dtype=torch.int64, device=device),
            torch.zeros(0, device=device),
        )


class SingleViewRepresentation(CandidateRepresentation):
    """A candidate is the current view facing it; no lookahead (ETPNav's ghost nodes)."""

    name: ClassVar[str] = "single_view"
    uses_lookahead: ClassVar[bool] = False

    def _represent(self, query: CandidateQuery, encoder: ViewSetEncoder) -> CandidateNodes:
        positions, headings = candidate_positions(query)
        angles = query.candidate_angles.float()
        index = torch.round(torch.remainder(angles, 2 * math.pi) / VIEW_STEP).long() % N_VIEWS
        views = query.view_features[index][:, None]  # [n, 1, D]
        mask = torch.ones(views.shape[:2], dtype=torch.bool, device=views.device)
        view_angles = _wrap(index.float() * VIEW_STEP - angles)[:, None]
        features = encoder(views, mask, view_angles)
        return CandidateNodes(
            positions, headings, features, *self._empty_lookahead(features, positions.device)
        )


class _LookaheadRepresentation(CandidateRepresentation):
    """Candidate = a rendered 12-view panorama; lookahead nodes from its rendered depth."""

    uses_lookahead: ClassVar[bool] = True

    def __init__(
        self,
        renderer: PanoramaRenderer,
        waypoints: WaypointPredictor | Callable[[torch.Tensor], WaypointCandidates],
        *,
        threshold: float = 0.3,
        max_lookahead: int = 5,
        exclude_radius: float = 0.5,
        max_turn: float = math.pi,
        beyond_candidate: bool = False,
        keep_current_view: bool = False,
    ) -> None:
        """
        Args:
            renderer: ``renderer(positions [n, 3], headings [n]) -> RenderedPanoramas``.
            waypoints: a `WaypointPredictor` (run with ``threshold`` and ``max_lookahead``)
                or any ``depth [n, 12, H, W] -> WaypointCandidates`` callable.
            threshold: heatmap score threshold of lookahead waypoints.
            max_lookahead: at most this many lookahead nodes per candidate.
            exclude_radius: metres; see the module docstring.
            max_turn: radians in ``(0, pi]``: lookahead waypoints at most this far from the
                candidate's direction of travel (``pi``: any direction).
            beyond_candidate: keep only waypoints farther from the agent than their candidate.
            keep_current_view: encode the current view facing each candidate with its
                rendered panorama (a 13th view, at its angle from the candidate's heading), so
                the candidate carries what single-view's candidate carries, and more.
        """
        if not callable(renderer):
            raise TypeError(f"renderer: expected a callable, got {type(renderer).__name__}")
        if not callable(waypoints):
            raise TypeError(f"waypoints: expected a callable, got {type(waypoints).__name__}")
        max_lookahead = checks.integer(
            "max_lookahead", max_lookahead, minimum=1, wrong_type=ValueError
        )
        checks.number("exclude_radius", exclude_radius, minimum=0, wrong_type=ValueError)
        checks.number(
            "max_turn",
            max_turn,
            above=0,
            maximum=math.pi + 1e-12,
            what="radians in (0, pi]",
            wrong_type=ValueError,
        )
        checks.flag("beyond_candidate", beyond_candidate)
        checks.flag("keep_current_view", keep_current_view)
        self.keep_current_view = keep_current_view
        self.max_turn = float(max_turn)
        self.beyond_candidate = beyond_candidate
        self._forward_only = self.max_turn < math.pi or beyond_candidate
        self.renderer = renderer
        self.waypoints = waypoints
        self.threshold = float(threshold)
        self.max_lookahead = max_lookahead
        self.exclude_radius = float(exclude_radius)

    def _predict_waypoints(self, depth: torch.Tensor) -> WaypointCandidates:
        if isinstance(self.waypoints, WaypointPredictor):
            k = self.max_lookahead if not self._forward_only else max(self.max_lookahead, 5)
            return self.waypoints.predict(depth, max_candidates=k, threshold=self.threshold)
        return self.waypoints(depth)

    def _represent(self, query: CandidateQuery, encoder: ViewSetEncoder) -> CandidateNodes:
        positions, headings = candidate_positions(query)
        n = positions.shape[0]
        device = positions.device
        dim = query.view_features.shape[1]
        if n == 0:
            features = encoder(
                query.view_features.new_zeros(0, N_VIEWS, dim),
                torch.zeros(0, N_VIEWS, dtype=torch.bool, device=device),
                torch.zeros(0, N_VIEWS, device=device),
            )
            return CandidateNodes(
                positions, headings, features, *self._empty_lookahead(features, device)
            )
        rendered = self.renderer(positions, headings)
        if not isinstance(rendered, RenderedPanoramas) or not isinstance(
            rendered.depth, torch.Tensor
        ):
            raise TypeError(
                f"renderer: expected to return RenderedPanoramas, got {type(rendered).__name__}"
            )
        views, depth = rendered.view_features, rendered.depth
        if views.shape != (n, N_VIEWS, dim):
            raise ValueError(
                f"renderer: expected view_features of shape [{n}, 12, {dim}], "
                f"got {list(views.shape)}"
            )
        if depth.ndim != 4 or depth.shape[:2] != (n, N_VIEWS):
            raise ValueError(
                f"renderer: expected depth of shape [{n}, 12, H, W], got {list(depth.shape)}"
            )
        pano_angles = (torch.arange(N_VIEWS, device=device).float() * VIEW_STEP)[None].expand(n, -1)
        pano_views = views
        if self.keep_current_view:  # + the current view facing the candidate (single-view's)
            cand_angles = query.candidate_angles.float().to(device)
            k = torch.round(torch.remainder(cand_angles, 2 * math.pi) / VIEW_STEP).long() % N_VIEWS
            current = query.view_features.to(device=device, dtype=views.dtype)[k][:, None]
            pano_views = torch.cat([views, current], dim=1)
            facing = _wrap(k.float() * VIEW_STEP - cand_angles)[:, None]
            pano_angles = torch.cat([pano_angles, facing], dim=1)
        pano_mask = torch.ones(pano_views.shape[:2], dtype=torch.bool, device=device)
        features = encoder(pano_views, pano_mask, pano_angles)

        wp = self._predict_waypoints(depth)  # best first
        keep = wp.mask.to(device)
        alpha = wp.angles.to(device).float()  # relative to the candidate's heading
        r = wp.distances.to(device).float()
        direction = headings[:, None] + alpha
        look_pos = positions[:, None, :] + torch.stack(
            [r * torch.cos(direction), r * torch.sin(direction), torch.zeros_like(r)], dim=-1
        )
        agent = query.agent_position.float().to(device)
        far_from_agent = torch.linalg.vector_norm(look_pos[..., :2] - agent[:2], dim=-1)
        keep = keep & (r >= self.exclude_radius) & (far_from_agent >= self.exclude_radius)
        if self.max_turn < math.pi:
            keep = keep & (_wrap(alpha).abs() <= self.max_turn + 1e-6)
        if self.beyond_candidate:
            cand_r = torch.linalg.vector_norm(positions[:, :2] - agent[:2], dim=-1)
            keep = keep & (far_from_agent > cand_r[:, None])
        if self._forward_only:  # the best max_lookahead of the forward ones
            keep = keep & (torch.cumsum(keep.long(), dim=1) <= self.max_lookahead)
        else:  # the best max_lookahead, then the distance filters (as before the filters)
            rank = torch.arange(keep.shape[1], device=device)[None]
            keep = keep & (rank < self.max_lookahead)
        parent_grid = torch.arange(n, device=device)[:, None].expand_as(keep)
        parent = parent_grid[keep]
        a = alpha[keep]
        view_index = torch.round(torch.remainder(a, 2 * math.pi) / VIEW_STEP).long() % N_VIEWS
        look_views = views[parent, view_index][:, None]  # [n_lookahead, 1, D]
        look_angles = _wrap(view_index.float() * VIEW_STEP - a)[:, None]
        look_mask = torch.ones(look_views.shape[:2], dtype=torch.bool, device=device)
        look_features = encoder(look_views, look_mask, look_angles)
        logger.debug("%s: %d candidates, %d lookahead nodes", self.name, n, int(parent.numel()))
        return CandidateNodes(
            positions,
            headings,
            features,
            look_pos[keep],
            look_features,
            parent,
            wp.scores.to(device)[keep],
        )


class HNRLookaheadRepresentation(_LookaheadRepresentation):
    """Candidates as HNR-predicted panoramas; lookahead nodes from the predicted depth.

    ``renderer`` is the HNR model's panorama prediction (features and depth at a pose).
    """

    name: ClassVar[str] = "hnr_lookahead"


class GroundTruthLookaheadRepresentation(_LookaheadRepresentation):
    """Candidates as real panoramas rendered at the candidate and CLIP-encoded (upper bound).

    ``renderer`` renders the world's RGB-D at the pose and encodes the views with CLIP.
    """

    name: ClassVar[str] = "gt_lookahead"
