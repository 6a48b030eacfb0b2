"""Tests for vln_policy.representations (single-view, HNR and ground-truth lookahead)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import DEG, FakeRenderer, candidate_query
from helpers import FAKE_DIM as D

from vln_policy.model import PolicyConfig, PolicyModel
from vln_policy.representations import (
    CandidateNodes,
    CandidateRepresentation,
    GroundTruthLookaheadRepresentation,
    HNRLookaheadRepresentation,
    RenderedPanoramas,
    SingleViewRepresentation,
    candidate_positions,
)
from vln_policy.waypoints import WaypointCandidates, WaypointPredictor, WaypointPredictorConfig


@pytest.fixture(autouse=True)
def _one_thread():
    """These models are tiny: with more threads, synchronisation costs more than the work."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def fake_waypoints(depth: torch.Tensor) -> WaypointCandidates:
    """Per panorama: straight ahead at 1.5 m, 180 deg back at 2.0 m, left (93 deg) at 0.25 m."""
    n = depth.shape[0]
    angles = torch.tensor([0.0, 180.0, 93.0, 0.0, 0.0]) * DEG
    dists = torch.tensor([1.5, 2.0, 0.25, 0.0, 0.0])
    mask = torch.tensor([True, True, True, False, False])
    scores = torch.tensor([0.9, 0.8, 0.7, -math.inf, -math.inf])
    bins = torch.tensor([0, 60, 31, -1, -1])
    dbins = torch.tensor([5, 7, 0, -1, -1])
    return WaypointCandidates(
        *(t[None].expand(n, -1).clone() for t in (angles, dists, scores, mask, bins, dbins))
    )


def test_candidate_positions_convention():
    pos, head = candidate_positions(candidate_query())
    # heading 90 deg (+y); angle 0 -> straight along +y; 95 deg -> nearly -x
    torch.testing.assert_close(pos[0], torch.tensor([1.0, 4.0, 0.5]), atol=1e-6, rtol=0)
    expected = torch.tensor([1 + math.cos(185 * DEG), 2 + math.sin(185 * DEG), 0.5])
    torch.testing.assert_close(pos[1], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(head, torch.tensor([90.0, 185.0, 440.0]) * DEG)


def test_single_view_uses_the_view_facing_each_candidate():
    seen = {}

    def encoder(views, mask, angles):
        seen["views"], seen["angles"], seen["mask"] = views, angles, mask
        return views.mean(dim=1)

    out = SingleViewRepresentation()(candidate_query(), encoder)
    assert isinstance(out, CandidateNodes)
    assert seen["views"].shape == (3, 1, D) and seen["mask"].all()
    # 0 deg -> view 0, 95 deg -> view 3 (90 deg), 350 deg -> view 0 (wraps from 12)
    torch.testing.assert_close(out.features[:, 0], torch.tensor([0.0, 30.0, 0.0]))
    torch.testing.assert_close(seen["angles"][:, 0], torch.tensor([0.0, -5.0, 10.0]) * DEG)
    assert out.lookahead_positions.shape == (0, 3) and out.lookahead_features.shape == (0, D)
    assert out.lookahead_parent.dtype == torch.int64 and out.lookahead_parent.numel() == 0
    assert not SingleViewRepresentation.uses_lookahead


@pytest.mark.parametrize("cls", [HNRLookaheadRepresentation, GroundTruthLookaheadRepresentation])
def test_lookahead_nodes_from_rendered_depth(cls):
    renderer = FakeRenderer()
    rep = cls(renderer, fake_waypoints, exclude_radius=0.5)
    q = candidate_query(angles_deg=(0.0, 90.0), dists=(2.0, 2.0))
    out = rep(q)
    # the renderer got the candidate poses, heading = direction of travel
    ((pos, head),) = renderer.calls
    torch.testing.assert_close(
        pos, torch.tensor([[1.0, 4.0, 0.5], [-1.0, 2.0, 0.5]]), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(head, torch.tensor([90.0, 180.0]) * DEG)
    # candidate features: mean of its 12 rendered views (100 i + 0..11)
    torch.testing.assert_close(out.features[:, 0], torch.tensor([5.5, 105.5]))
    # lookahead: 1.5 m straight ahead of each candidate; the one 2 m back lands on the agent
    # and the 0.25 m one is shorter than exclude_radius: both dropped
    assert out.lookahead_parent.tolist() == [0, 1]
    torch.testing.assert_close(
        out.lookahead_positions,
        torch.tensor([[1.0, 5.5, 0.5], [-2.5, 2.0, 0.5]]),
        atol=1e-6,
        rtol=0,
    )
    torch.testing.assert_close(out.lookahead_features[:, 0], torch.tensor([0.0, 100.0]))
    torch.testing.assert_close(out.lookahead_scores, torch.tensor([0.9, 0.9]))
    assert cls.uses_lookahead
    # without exclusion all three come back per candidate
    everything = cls(renderer, fake_waypoints, exclude_radius=0.0)(q)
    assert everything.lookahead_parent.tolist() == [0, 0, 0, 1, 1, 1]
    # the 180 deg waypoint's feature is view 6 of its parent's panorama, the 93 deg one view 3
    torch.testing.assert_close(everything.lookahead_features[:3, 0], torch.tensor([0.0, 6.0, 3.0]))


def test_all_variants_share_one_signature_and_output_layout():
    torch.manual_seed(0)
    cfg = PolicyConfig(
        hidden_size=16,
        n_heads=2,
        ffn_size=32,
        n_layers=1,
        dropout=0.0,
        text_dim=8,
        view_dim=D,
        panorama_layers=1,
        instruction_layers=1,
    )
    model = PolicyModel(cfg)
    wp = WaypointPredictor(
        WaypointPredictorConfig(hidden_size=16, n_layers=1, n_heads=2, cnn_channels=(4, 8))
    ).eval()
    reps: list[CandidateRepresentation] = [
        SingleViewRepresentation(),
        HNRLookaheadRepresentation(
            FakeRenderer(), wp, threshold=0.0, max_lookahead=3, exclude_radius=0.0
        ),
        GroundTruthLookaheadRepresentation(FakeRenderer(), wp, threshold=0.0, exclude_radius=0.0),
    ]
    q = candidate_query()
    outs = [rep(q, model.encode_views) for rep in reps]
    assert len({rep.name for rep in reps}) == 3
    for rep, out in zip(reps, outs, strict=True):
        assert out.positions.shape == (3, 3) and out.features.shape == (3, 16)
        assert out.features.requires_grad  # gradients reach the policy's panorama encoder
        assert out.lookahead_features.shape[1:] == (16,)
        n_look = out.lookahead_positions.shape[0]
        assert out.lookahead_parent.shape == (n_look,) and out.lookahead_scores.shape == (n_look,)
        if rep.uses_lookahead:
            assert 1 <= n_look <= 3 * rep.max_lookahead
            assert out.lookahead_parent.max() < 3
        else:
            assert n_look == 0
    assert outs[1].lookahead_parent.bincount(minlength=3).max() <= 3  # max_lookahead per candidate
    # the same positions for every variant: only the representation differs
    torch.testing.assert_close(outs[0].positions, outs[1].positions)
    assert not torch.allclose(outs[0].features, outs[1].features)


def test_no_candidates_and_validation():
    renderer = FakeRenderer()
    rep = HNRLookaheadRepresentation(renderer, fake_waypoints)
    empty = candidate_query(angles_deg=(), dists=())
    out = rep(empty)
    assert out.positions.shape == (0, 3) and out.features.shape == (0, D) and not renderer.calls
    assert SingleViewRepresentation()(empty).features.shape == (0, D)
    bad = candidate_query()._replace(view_features=torch.zeros(6, D))
    with pytest.raises(ValueError, match="view_features"):
        SingleViewRepresentation()(bad)
    with pytest.raises(ValueError, match="candidate_distances"):
        SingleViewRepresentation()(candidate_query()._replace(candidate_distances=torch.ones(2)))
    with pytest.raises(TypeError, match="renderer"):
        HNRLookaheadRepresentation("not callable", fake_waypoints)  # type: ignore[arg-type]

    def wrong(positions, headings):
        return RenderedPanoramas(torch.zeros(positions.shape[0], 12, D + 1), torch.zeros(1))

    with pytest.raises(ValueError, match="renderer: expected view_features"):
        HNRLookaheadRepresentation(wrong, fake_waypoints)(candidate_query())
