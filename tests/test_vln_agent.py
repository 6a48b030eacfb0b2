"""The navigation loop: an episode end to end, the teacher, lookahead variants, determinism.

Tiny settings (tests/helpers.py): a random tiny CLIP (64 px input, 2 x 2 grid, D = 512), the
3-room shipped house, 56 px panoramas, occupancy-grid waypoints, 2-3 decisions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import ENV, tiny_clip, tiny_episodes, tiny_policy, tiny_world

from hnr_taichi.clip import ClipEncoder
from hnr_taichi.world import World
from vln_policy import metrics as vm
from vln_policy.agent import AgentConfig, LookaheadAgent, NavigationModels
from vln_policy.env import VLNEnv
from vln_policy.episodes.r2r import Episode
from vln_policy.graph import NodeKind
from vln_policy.teacher import teacher_targets
from vln_policy.waypoints import WaypointPredictor, WaypointPredictorConfig, free_distances


@pytest.fixture(scope="module")
def world() -> World:
    return tiny_world()


@pytest.fixture(scope="module")
def clip() -> ClipEncoder:
    return tiny_clip()


def _agent(clip, variant="single_view", hnr=None, **kw) -> LookaheadAgent:
    models = NavigationModels(clip, tiny_policy(clip), None, hnr)
    cfg = AgentConfig(variant=variant, waypoint_source="occupancy", gt_resolution=56, **kw)
    return LookaheadAgent(models, cfg)


@pytest.fixture(scope="module")
def episode(world) -> Episode:
    return tiny_episodes(world, 1)[0]


@pytest.fixture(scope="module")
def single_view_result(world, clip, episode):
    return _agent(clip, max_decisions=3).run([VLNEnv(world, episode, ENV)])[0]


def test_episode_runs_end_to_end(single_view_result):
    res = single_view_result
    assert isinstance(res.metrics, vm.EpisodeMetrics)
    assert 1 <= len(res.steps) <= 3
    assert res.steps[0].candidates.shape[1] == 3 and len(res.steps[0].candidates) >= 1
    assert res.trajectory.shape[1] == 3
    assert res.metrics.tl == pytest.approx(
        float(np.linalg.norm(np.diff(res.trajectory, axis=0), axis=1).sum()), abs=1e-6
    )
    assert res.seconds_per_step > 0


def test_rollout_is_deterministic(world, clip, episode, single_view_result):
    again = _agent(clip, max_decisions=3).run([VLNEnv(world, episode, ENV)])[0]
    np.testing.assert_allclose(again.trajectory, single_view_result.trajectory)
    assert again.metrics == single_view_result.metrics


def test_teacher_picks_nearest_candidate():
    kinds = torch.tensor(
        [
            [NodeKind.VISITED, NodeKind.CANDIDATE, NodeKind.CANDIDATE, NodeKind.LOOKAHEAD],
            [NodeKind.VISITED, NodeKind.CANDIDATE, NodeKind.CANDIDATE, NodeKind.CANDIDATE],
        ]
    )
    mask = torch.ones(2, 4, dtype=torch.bool)
    # the lookahead node (0.5 m) and the visited node (0 m) are closer but not candidates
    dist = torch.tensor([[0.0, 4.0, 2.5, 0.5], [9.0, 3.0, math.inf, 1.0]])
    action, stop = teacher_targets(dist, kinds, mask, torch.tensor([5.0, 1.2]), 1.5)
    assert action.tolist() == [3, 0]  # column 3 = node 2; row 1 stops (within 1.5 m)
    assert stop.tolist() == [False, True]
    action, _ = teacher_targets(dist, kinds, mask, torch.tensor([5.0, 5.0]), 1.5)
    assert action.tolist() == [3, 4]


def test_teacher_follows_geodesic_in_the_loop(world, clip):
    """With teacher_probability 1 the agent moves to the candidate nearest the goal."""
    ep = tiny_episodes(world, 1, seed=3)[0]
    agent = _agent(clip, max_decisions=1)
    env = VLNEnv(world, ep, ENV)
    results, loss, n = agent.run([env], train=True, teacher_probability=1.0)
    step = results[0].steps[0]
    goal_d = [world.geodesic_distance(c, ep.goal_position) for c in step.candidates]
    assert step.action == "move"
    assert np.linalg.norm(step.target - step.candidates[int(np.argmin(goal_d))]) < 0.51
    assert n == 1 and torch.isfinite(loss) and loss.requires_grad


def test_gt_lookahead_adds_lookahead_nodes(world, clip, episode):
    res = _agent(clip, "gt_lookahead", max_decisions=1).run([VLNEnv(world, episode, ENV)])[0]
    assert isinstance(res.metrics, vm.EpisodeMetrics)
    assert sum(len(s.lookahead) for s in res.steps) > 0


@pytest.mark.slow
def test_hnr_lookahead_runs(world, clip):
    from hnr_taichi.model import HNR, HNRConfig

    torch.manual_seed(0)
    hnr = HNR(HNRConfig.small(n_samples=16, mlp_layers=1, view_layers=1)).eval()
    ep = tiny_episodes(world, 1)[0]
    agent = _agent(clip, "hnr_lookahead", hnr=hnr, max_decisions=2)
    res = agent.run([VLNEnv(world, ep, ENV)])[0]
    assert isinstance(res.metrics, vm.EpisodeMetrics)
    assert res.cloud is not None and len(res.cloud) > 0


class _RecordingPredictor(WaypointPredictor):
    """A random tiny predictor that records the depth maps it is given."""

    def __init__(self) -> None:
        torch.manual_seed(0)
        super().__init__(WaypointPredictorConfig(hidden_size=16, n_layers=1, n_heads=2))
        self.seen: list[tuple[int, ...]] = []

    def predict(self, depth, **kw):
        self.seen.append(tuple(depth.shape))
        return super().predict(depth, **kw)


class _FarPredictor(_RecordingPredictor):
    """As `_RecordingPredictor`, but every waypoint it finds is moved 2 m out (a random
    predictor's peaks may all lie within the 0.5 m that lookahead nodes must keep away)."""

    def predict(self, depth, **kw):
        found = super().predict(depth, **kw)
        return found._replace(distances=torch.full_like(found.distances, 2.0))


def test_hnr_lookahead_waypoints_on_rgbd_depth(world, clip, episode):
    """With the predictor, the HNR variant's lookahead waypoints come from the RGB-D branch's
    depth of the predicted views (``lookahead_depth_resolution``), upsampled to
    ``waypoint_depth_size``, rendered with the RGB points of the observed views."""
    from hnr_taichi.model import HNR, HNRConfig

    torch.manual_seed(0)
    hnr = HNR(HNRConfig.small(n_samples=16, mlp_layers=1, view_layers=1)).eval()
    wp = _FarPredictor()
    calls = []
    real = hnr.render_panoramas

    def spy(*a, **kw):
        calls.append(kw)
        return real(*a, **kw)

    hnr.render_panoramas = spy
    models = NavigationModels(clip, tiny_policy(clip), wp, hnr)
    cfg = AgentConfig(
        variant="hnr_lookahead",
        waypoint_source="predictor",
        waypoint_threshold=0.0,  # the random predictor's heatmap is ~0.01 everywhere
        lookahead_threshold=0.0,
        max_decisions=1,
        lookahead_depth_resolution=5,
        waypoint_depth_size=32,
    )
    res = LookaheadAgent(models, cfg).run([VLNEnv(world, episode, ENV)])[0]
    assert isinstance(res.metrics, vm.EpisodeMetrics)
    assert wp.seen[0] == (1, 12, 56, 56)  # the observed panorama
    n_cand = len(res.steps[0].candidates)
    assert n_cand >= 1 and wp.seen[1] == (n_cand, 12, 32, 32)  # the predicted panoramas
    assert calls[0]["depth_resolution"] == 5
    rgb = calls[0]["rgb_cloud"]
    assert rgb is not None and 0 < len(rgb) <= 12 * 28 * 28
    assert len(res.steps[0].lookahead) > 0


def test_agent_waypoint_depth_size_error_says_why():
    with pytest.raises(ValueError, match="waypoint_depth_size.*16 x 16"):
        AgentConfig(waypoint_depth_size=16)
    with pytest.raises(ValueError, match="lookahead_depth_resolution"):
        AgentConfig(lookahead_depth_resolution=0)


def test_free_distances_open_and_blocked(world):
    rng = np.random.default_rng(0)
    p = world.sample_navigable_point(rng, 4)
    free = free_distances(world, p, np.zeros(4))
    assert free.shape == (4, 120)
    assert (free >= 0).all() and (free <= 3.25 + 1e-6).all()
    # a probe point at the reported free distance is navigable
    for i in range(4):
        a = 7 * i
        r = free[i, a]
        if r > 0:
            q = p[i, :2] + (r - 1e-3) * np.array(
                [np.cos(a * 2 * np.pi / 120), np.sin(a * 2 * np.pi / 120)]
            )
            assert world.is_navigable(q[None])[0]


def test_agent_config_errors_name_the_argument():
    with pytest.raises(ValueError, match="variant"):
        AgentConfig(variant="nerf")
    with pytest.raises(ValueError, match="max_decisions"):
        AgentConfig(max_decisions=0)


def test_lookahead_depth_evaluation_rows(world, clip):
    from hnr_taichi.model import HNR, HNRConfig
    from vln_policy.lookahead_depth import evaluate_lookahead_depth

    torch.manual_seed(0)
    hnr = HNR(HNRConfig.small(n_samples=16, mlp_layers=1, view_layers=1)).eval()
    eps = tiny_episodes(world, 2, seed=5)
    wp = _RecordingPredictor()
    out = evaluate_lookahead_depth(
        eps,
        lambda ep: world,
        clip,
        hnr,
        wp,
        observed=1,
        resolutions=[4],
        upsample=32,
        view_resolution=56,
    )
    assert out["n_panoramas"] == 2
    assert set(out["rows"]) == {
        "real",
        "real_16",
        "real_16_up",
        "feature_7x7",
        "feature_7x7_nearest16",
        "rgbd_4",
    }
    for row in out["rows"].values():
        assert row["recall"] is None or 0.0 <= row["recall"] <= 1.0
        assert row["n_total"] == out["rows"]["real"]["n_total"]  # the same targets
    assert out["rows"]["rgbd_4"]["depth_l1_m"] >= 0 and out["rows"]["real"]["depth_l1_m"] is None
    assert {(1, 12, 56, 56), (1, 12, 32, 32), (1, 12, 16, 16)} == set(wp.seen)
    with pytest.raises(ValueError, match="observed"):
        evaluate_lookahead_depth(eps, lambda ep: world, clip, hnr, wp, observed=0)
    # the depth error split by coverage: its pixel-pooled parts bracket their mix
    row = out["rows"]["rgbd_4"]
    obs, unobs, frac = (
        row["depth_l1_observed_m"],
        row["depth_l1_unobserved_m"],
        row["observed_pixel_fraction"],
    )
    assert 0.0 < frac < 1.0 and obs >= 0 and unobs >= 0
    assert "depth_l1_observed_m" not in out["rows"]["real"]
    # 12 does not divide the 56 px views: the split takes the error's own reference depth
    kw = dict(observed=1, resolutions=[4, 12], upsample=32, view_resolution=56)
    for radius, expect in ((1e3, 1.0), (1e-4, 0.0)):  # every pixel near a feature / none
        run = evaluate_lookahead_depth(
            eps, lambda ep: world, clip, hnr, wp, coverage_radius=radius, **kw
        )
        r = run["rows"]["rgbd_4"]
        assert r["observed_pixel_fraction"] == pytest.approx(expect, abs=0.02)
        assert run["rows"]["rgbd_12"]["observed_pixel_fraction"] == pytest.approx(expect, abs=0.02)
        assert r["depth_l1_m"] == row["depth_l1_m"]  # the split does not change the error
    assert run["coverage_radius_m"] == 1e-4
    with pytest.raises(ValueError, match="coverage_radius"):
        evaluate_lookahead_depth(eps, lambda ep: world, clip, hnr, wp, coverage_radius=0.0)


def test_rule_comparison_predicts_the_candidate_only_run(world, clip, episode):
    """Every evaluated decision with lookahead nodes records whether the path-branch max and
    the candidate-only rule disagree; the first decision (the same map in both runs) takes
    the same action in the two runs exactly when the record says they agree."""
    runs = [
        _agent(clip, "gt_lookahead", max_decisions=2, branch_max=b).run(
            [VLNEnv(world, episode, ENV)]
        )[0]
        for b in (True, False)
    ]
    first = [r.steps[0] for r in runs]
    for st in first:
        assert st.rules_differ is not None and st.branches >= 1
        assert 0 <= st.lookahead_leads <= st.branches
        assert st.lookahead_leads == sum(m > 0 for m in st.lookahead_margins)
    assert first[0].rules_differ == first[1].rules_differ
    assert first[0].lookahead_leads == first[1].lookahead_leads
    same = first[0].action == first[1].action and (
        first[0].target is None or np.allclose(first[0].target, first[1].target)
    )
    assert same == (not first[0].rules_differ)


def test_single_view_records_no_rule_comparison(single_view_result):
    assert all(
        s.rules_differ is None and s.lookahead_leads is None for s in single_view_result.steps
    )


@pytest.mark.parametrize("branch_max", [True, False])
def test_rule_comparison_counts_a_leading_lookahead_node(clip, branch_max):
    """Candidates 1 and 2, lookahead node 3 under candidate 1 scoring above both: the
    path-branch max moves to candidate 1, the candidate-only rule to candidate 2."""
    from types import SimpleNamespace

    from vln_policy.agent import StepRecord
    from vln_policy.model import PolicyOutput, path_branch_scores

    agent = _agent(clip, "gt_lookahead", branch_max=branch_max, no_stop_decisions=0)
    kinds = torch.tensor([[int(NodeKind.VISITED), 1, 1, int(NodeKind.LOOKAHEAD)]])
    mask = torch.ones_like(kinds, dtype=torch.bool)
    node = torch.tensor([[-math.inf, 0.0, 1.0, 3.0]])
    branch = path_branch_scores(node, kinds, torch.tensor([[-1, -1, -1, 1]]), mask)
    stop = torch.tensor([[-5.0]])
    out = PolicyOutput(torch.cat([stop, node], 1), torch.cat([stop, branch], 1), None)
    batch = SimpleNamespace(kinds=kinds, mask=mask, parent=torch.tensor([[-1, -1, -1, 1]]))
    _, act = agent._action_scores(out, batch, 0)
    rec = StepRecord(np.zeros(3), np.zeros((2, 3)), np.zeros((1, 3)), "", None, 0.0)
    agent._compare_rules(out, batch, 0, act, [rec])
    assert (rec.branches, rec.lookahead_leads, rec.rules_differ) == (2, 1, True)
    assert rec.lookahead_margins == [3.0]  # candidate 2 has no lookahead node: no margin
    assert int(act.argmax()) == (2 if branch_max else 3)  # node 1 or node 2 (index + 1)
