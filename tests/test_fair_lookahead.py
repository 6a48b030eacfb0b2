"""The lookahead mechanics made fair: forward lookahead nodes, STOP against the candidates only,
a teacher that does not walk out of the success radius, and old checkpoints kept as they were.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import DEG, FakeRenderer, candidate_query, tiny_clip, tiny_policy
from hypothesis import given
from hypothesis import strategies as st

from vln_policy.agent import AgentConfig
from vln_policy.graph import NodeKind
from vln_policy.model import path_branch_scores, stop_then_branch_log_probs
from vln_policy.representations import GroundTruthLookaheadRepresentation
from vln_policy.teacher import teacher_targets
from vln_policy.waypoints import WaypointCandidates

C, L, V = int(NodeKind.CANDIDATE), int(NodeKind.LOOKAHEAD), int(NodeKind.VISITED)


def _waypoints(angles_deg, dists):
    """The same waypoints (best first) for every panorama."""

    def predict(depth: torch.Tensor) -> WaypointCandidates:
        n, k = depth.shape[0], len(angles_deg)
        angles = torch.tensor(angles_deg, dtype=torch.float32) * DEG
        d = torch.tensor(dists, dtype=torch.float32)
        scores = torch.linspace(0.9, 0.5, k)
        mask = torch.ones(k, dtype=torch.bool)
        bins = torch.zeros(k, dtype=torch.int64)
        return WaypointCandidates(
            *(t[None].expand(n, -1).clone() for t in (angles, d, scores, mask, bins, bins))
        )

    return predict


# ----------------------------------------------------------------------------- forward nodes


def test_lookahead_nodes_look_forward_and_beyond_their_candidate():
    # relative to the candidate's travel direction: back (180), ahead, right-back (120),
    # left (80) at 1 m, ahead-left (30)
    wp = _waypoints([180.0, 0.0, 120.0, 80.0, 30.0], [2.0, 1.5, 2.0, 1.0, 2.0])
    q = candidate_query(angles_deg=(0.0,), dists=(2.0,))
    fair = GroundTruthLookaheadRepresentation(
        FakeRenderer(), wp, max_lookahead=2, max_turn=math.pi / 2, beyond_candidate=True
    )(q)
    # back and right-back are more than 90 deg off; the two best forward ones are kept
    alpha = [0.0, 80.0]
    heading = 90 * DEG  # the candidate's travel direction (the agent faces +y)
    expected = torch.tensor(
        [
            [1 + r * math.cos(heading + a * DEG), 4 + r * math.sin(heading + a * DEG), 0.5]
            for a, r in zip(alpha, (1.5, 1.0), strict=True)
        ]
    )
    torch.testing.assert_close(fair.lookahead_positions, expected, atol=1e-5, rtol=0)
    agent = q.agent_position[:2]
    cand_r = float(torch.linalg.vector_norm(fair.positions[0, :2] - agent))
    far = torch.linalg.vector_norm(fair.lookahead_positions[:, :2] - agent, dim=1)
    assert (far > cand_r).all()
    # with room for three, the 30 deg one comes third
    three = GroundTruthLookaheadRepresentation(
        FakeRenderer(), wp, max_lookahead=3, max_turn=math.pi / 2, beyond_candidate=True
    )(q)
    assert len(three.lookahead_positions) == 3


def test_nodes_nearer_the_agent_than_their_candidate_are_dropped():
    # 170 deg turn allowed, but the waypoint 1.9 m back toward the agent is nearer than 2 m
    wp = _waypoints([175.0, 0.0], [1.0, 1.0])
    q = candidate_query(angles_deg=(0.0,), dists=(2.0,))
    kw = {"max_lookahead": 2, "max_turn": math.radians(179), "exclude_radius": 0.5}
    on = GroundTruthLookaheadRepresentation(FakeRenderer(), wp, beyond_candidate=True, **kw)(q)
    off = GroundTruthLookaheadRepresentation(FakeRenderer(), wp, beyond_candidate=False, **kw)(q)
    assert len(on.lookahead_positions) == 1 and len(off.lookahead_positions) == 2


def test_legacy_lookahead_is_the_top_k_then_the_distance_filters():
    wp = _waypoints([180.0, 0.0, 120.0], [2.0, 1.5, 2.0])
    q = candidate_query(angles_deg=(0.0,), dists=(2.0,))
    legacy = GroundTruthLookaheadRepresentation(FakeRenderer(), wp, max_lookahead=2)(q)
    # best two are 180 (lands on the agent: dropped by exclude_radius) and 0
    assert legacy.lookahead_positions.shape == (1, 3)


@pytest.mark.parametrize("value", [0.0, -1.0, 4.0])
def test_max_turn_is_checked(value):
    with pytest.raises(ValueError, match="max_turn"):
        GroundTruthLookaheadRepresentation(FakeRenderer(), _waypoints([0.0], [1.0]), max_turn=value)


# ----------------------------------------------------------------------------- STOP


def _branch(logits, kinds, parent):
    mask = torch.ones_like(kinds, dtype=torch.bool)
    node = logits[:, 1:]
    node = torch.where(kinds == V, torch.full_like(node, -math.inf), node)
    logits = torch.cat([logits[:, :1], node], 1)
    branch = path_branch_scores(node, kinds, parent, mask)
    return logits, torch.cat([logits[:, :1], branch], 1), mask


def test_without_lookahead_it_is_the_softmax_of_the_scores():
    logits = torch.tensor([[0.3, -1.0, 2.0, 0.5, 7.0]])
    kinds = torch.tensor([[C, C, C, V]])
    logits, branch, mask = _branch(logits, kinds, torch.full_like(kinds, -1))
    out = stop_then_branch_log_probs(logits, branch, kinds, mask)
    torch.testing.assert_close(out, torch.log_softmax(logits, 1))


@given(st.lists(st.floats(-5, 5), min_size=1, max_size=6), st.integers(0, 2))
def test_lookahead_nodes_do_not_change_the_stop_probability(look, parent_index):
    stop_and_cands = torch.tensor([[0.2, 1.0, -0.5, 0.3]])
    kinds_plain = torch.tensor([[C, C, C]])
    a = stop_then_branch_log_probs(
        *_branch(stop_and_cands, kinds_plain, torch.full_like(kinds_plain, -1))[:2],
        kinds_plain,
        torch.ones_like(kinds_plain, dtype=torch.bool),
    )
    logits = torch.cat([stop_and_cands, torch.tensor([look])], 1)
    kinds = torch.tensor([[C, C, C] + [L] * len(look)])
    parent = torch.tensor([[-1, -1, -1] + [parent_index] * len(look)])
    logits, branch, mask = _branch(logits, kinds, parent)
    b = stop_then_branch_log_probs(logits, branch, kinds, mask)
    torch.testing.assert_close(b[:, 0], a[:, 0])  # P(STOP) is the same
    assert torch.isclose(b.exp().sum(), torch.tensor(1.0), atol=1e-5)
    assert torch.isinf(b[:, 4:]).all()  # lookahead nodes are not actions
    # the branch max still ranks the candidates: the parent's share can only grow
    assert b[0, 1 + parent_index] >= a[0, 1 + parent_index] - 1e-5


def test_a_map_without_candidates_stops():
    logits = torch.tensor([[0.0, 3.0]])
    kinds = torch.tensor([[V]])
    logits, branch, mask = _branch(logits, kinds, torch.full_like(kinds, -1))
    out = stop_then_branch_log_probs(logits, branch, kinds, mask)
    assert out[0, 0] == 0.0 and torch.isinf(out[0, 1])


def test_gradients_reach_the_lookahead_scores():
    logits = torch.tensor([[0.1, 0.0, 0.0, 2.0]], requires_grad=True)
    kinds = torch.tensor([[C, C, L]])
    parent = torch.tensor([[-1, -1, 0]])
    mask = torch.ones_like(kinds, dtype=torch.bool)
    branch = torch.cat([logits[:, :1], path_branch_scores(logits[:, 1:], kinds, parent, mask)], 1)
    out = stop_then_branch_log_probs(logits, branch, kinds, mask)
    out[0, 1].backward()
    assert logits.grad[0, 3] != 0


# ----------------------------------------------------------------------------- teacher


def test_teacher_stops_inside_the_radius_when_no_candidate_is_closer():
    kinds = torch.tensor([[C, C]])
    mask = torch.ones_like(kinds, dtype=torch.bool)
    goal = torch.tensor([[2.8, 3.5]])  # both candidates farther than the agent (2.5 m)
    agent = torch.tensor([2.5])
    action, stop = teacher_targets(goal, kinds, mask, agent, 1.5, success_distance=3.0)
    assert bool(stop[0]) and int(action[0]) == 0
    action, stop = teacher_targets(goal, kinds, mask, agent, 1.5)  # the old rule moves
    assert not bool(stop[0]) and int(action[0]) == 1
    closer = torch.tensor([[2.0, 3.5]])
    action, stop = teacher_targets(closer, kinds, mask, agent, 1.5, success_distance=3.0)
    assert not bool(stop[0]) and int(action[0]) == 1
    far = torch.tensor([4.0])  # outside the radius it keeps going
    action, stop = teacher_targets(goal + 2, kinds, mask, far, 1.5, success_distance=3.0)
    assert not bool(stop[0])


# ----------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("stop_against", "nodes", "stop_against: expected one of"),
        ("lookahead_max_turn_deg", 0, "lookahead_max_turn_deg"),
        ("lookahead_max_turn_deg", 200, "lookahead_max_turn_deg"),
        ("success_distance", -1.0, "success_distance"),
    ],
)
def test_agent_config_names_bad_fairness_settings(field, value, message):
    with pytest.raises(ValueError, match=message):
        AgentConfig(**{field: value})
    with pytest.raises(TypeError, match="lookahead_beyond_candidate"):
        AgentConfig(lookahead_beyond_candidate=1)


def test_checkpoints_before_the_fairness_settings_keep_their_behaviour(tmp_path):
    """A policy whose recorded agent settings predate the new fields runs as it was trained."""
    import dataclasses

    from vln_policy.checkpoints import LEGACY_AGENT_SETTINGS, load_setup
    from vln_policy.model import save_policy

    clip = tiny_clip()
    old = dataclasses.asdict(AgentConfig())
    for key in LEGACY_AGENT_SETTINGS:
        old.pop(key)
    path = save_policy(
        tmp_path / "old.pt", tiny_policy(clip), {"variant": "gt_lookahead", "agent": old}
    )
    setup = load_setup("gt_lookahead", path, None, None, "random", waypoint_source="occupancy")
    for key, value in LEGACY_AGENT_SETTINGS.items():
        assert getattr(setup.config, key) == value
    fresh = dataclasses.replace(AgentConfig(), variant="gt_lookahead")
    assert fresh.stop_against == "candidates" and fresh.lookahead_max_turn_deg == 90.0


def test_candidate_keeps_the_current_view_facing_it():
    """With keep_current_view the candidate's panorama is encoded together with the current
    view single-view would use for it (so ground-truth lookahead carries single-view's
    information), at single-view's angle."""
    seen = {}

    def encoder(views, mask, angles):
        seen.setdefault("calls", []).append((views.clone(), mask.clone(), angles.clone()))
        return views.mean(dim=1)

    q = candidate_query(angles_deg=(0.0, 95.0), dists=(2.0, 2.0))
    wp = _waypoints([0.0], [1.5])
    GroundTruthLookaheadRepresentation(FakeRenderer(), wp, keep_current_view=True)(q, encoder)
    views, mask, angles = seen["calls"][0]  # the candidates' panoramas
    assert views.shape[:2] == (2, 13) and mask.all()
    # the 13th view is the current view facing the candidate: 0 deg -> view 0, 95 -> view 3
    torch.testing.assert_close(views[:, 12, 0], q.view_features[[0, 3], 0])
    torch.testing.assert_close(angles[:, 12], torch.tensor([0.0, -5.0]) * DEG)
    seen.clear()
    GroundTruthLookaheadRepresentation(FakeRenderer(), wp)(q, encoder)
    assert seen["calls"][0][0].shape[:2] == (2, 12)
    with pytest.raises(TypeError, match="keep_current_view"):
        GroundTruthLookaheadRepresentation(FakeRenderer(), wp, keep_current_view=1)


def test_stop_token_distances_are_the_current_nodes():
    """stop_distances="current": STOP sits where the agent is (its GASA distances are those of
    the agent's node); "zero" (the default of older checkpoints) keeps DUET's zeros."""
    from vln_policy.graph import TopologicalMap
    from vln_policy.model import PolicyConfig, PolicyModel, collate_graphs, graph_sample_from_map

    tmap = TopologicalMap()
    tmap.arrive([0.0, 0.0, 0.0], feature=torch.zeros(16), target=None)
    tmap.add_candidates(
        [[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]], [torch.ones(16), torch.ones(16)], parent=0
    )
    tmap.arrive([2.0, 0.0, 0.0], feature=torch.zeros(16), target=None)
    batch = collate_graphs([graph_sample_from_map(tmap, np.array([2.0, 0.0, 0.0]), 0.0)])
    seen = {}
    for mode in ("zero", "current"):
        cfg = PolicyConfig(
            hidden_size=16,
            n_layers=1,
            n_heads=2,
            ffn_size=16,
            text_dim=8,
            view_dim=16,
            instruction_layers=0,
            panorama_layers=0,
            stop_distances=mode,
        )
        model = PolicyModel(cfg).eval()
        original = model.graph_encoder.forward

        def spy(x, words, word_mask, dist, full_mask, _mode=mode, _orig=original):
            seen[_mode] = dist.clone()
            return _orig(x, words, word_mask, dist, full_mask)

        model.graph_encoder.forward = spy
        model(torch.zeros(1, 3, 16), torch.ones(1, 3, dtype=torch.bool), batch)
    assert torch.all(seen["zero"][0, 0, 1:] == 0)
    cur = int(torch.argmin(batch.rel_pos[0, :, 0]))
    torch.testing.assert_close(seen["current"][0, 0, 1:], batch.distances[0, cur].float())
    torch.testing.assert_close(seen["current"][0, 1:, 0], batch.distances[0, cur].float())
    with pytest.raises(ValueError, match="stop_distances"):
        PolicyConfig(stop_distances="far")
