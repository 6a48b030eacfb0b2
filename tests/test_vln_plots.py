"""Navigation pictures: the episode map (legend, labels, instruction), decision panels from
the agent's traces, vln-eval's interval plot, and the decision progress bar."""

from __future__ import annotations

import io
import itertools

import numpy as np
import pytest
import torch
from helpers import ENV, tiny_clip, tiny_episodes, tiny_policy, tiny_world
from PIL import Image

from hnr_taichi.plots import save_figure
from vln_policy.agent import AgentConfig, DecisionTrace, LookaheadAgent, NavigationModels
from vln_policy.cli.progress import DecisionProgress, end_reason
from vln_policy.env import VLNEnv
from vln_policy.panels import DecisionPanels
from vln_policy.plots import episode_map_figure, navigation_results_figure


@pytest.fixture(scope="module")
def world():
    return tiny_world()


@pytest.fixture(scope="module")
def clip():
    return tiny_clip()


@pytest.fixture(scope="module")
def episode(world):
    return tiny_episodes(world, 1, seed=3)[0]


def _models(clip, hnr=None) -> NavigationModels:
    return NavigationModels(clip, tiny_policy(clip), None, hnr)


def _agent(models, variant, **kw) -> LookaheadAgent:
    cfg = AgentConfig(variant=variant, waypoint_source="occupancy", gt_resolution=56, **kw)
    return LookaheadAgent(models, cfg)


def _label_boxes(ax):
    from matplotlib.text import Text

    ax.figure.canvas.draw()
    r = ax.figure.canvas.get_renderer()
    return [Text.get_window_extent(t, r) for t in ax.texts if t.get_gid() == "label"]


def _disjoint(boxes) -> bool:
    return all(
        min(a.x1, b.x1) - max(a.x0, b.x0) <= 0.5 or min(a.y1, b.y1) - max(a.y0, b.y0) <= 0.5
        for a, b in itertools.combinations(boxes, 2)
    )


def test_episode_map_has_legend_labels_and_instruction(world, clip, episode, tmp_path):
    agent = _agent(_models(clip), "gt_lookahead", max_decisions=2)
    result = agent.run([VLNEnv(world, episode, ENV)])[0]
    fig = episode_map_figure(world, episode, result, 3.0, "gt_lookahead", 2)
    names = [t.get_text() for t in fig.legends[0].get_texts()]
    for entry in (
        "start",
        "goal",
        "success radius (3 m; SR counts geodesic distance)",
        "reference path",
        "decision points (numbered)",
    ):
        assert entry in names
    assert "candidates" in names  # gt lookahead: candidates and their lookahead nodes
    has_lookahead = any(len(s.lookahead) for s in result.steps)
    assert ("lookahead nodes" if has_lookahead else "lookahead nodes (none)") in names
    assert any(n.startswith("agent path (") for n in names)
    texts = " ".join(t.get_text() for t in fig.texts)
    assert "Instruction: walk past the table" in texts and "2 decisions of 2" in texts
    ax = fig.axes[0]
    boxes = _label_boxes(ax)
    # rooms, furniture and one number per decision, none overlapping another
    assert len(boxes) == len(world.spec.rooms) + len(world.spec.objects) + len(result.steps)
    assert _disjoint(boxes)
    with Image.open(save_figure(fig, tmp_path / "map.png")) as img:
        assert img.format == "PNG" and img.size[0] > 900


def test_traces_do_not_change_the_episode(world, clip, episode):
    models = _models(clip)
    plain = _agent(models, "gt_lookahead", max_decisions=3).run([VLNEnv(world, episode, ENV)])
    traces: list[DecisionTrace] = []
    traced = _agent(models, "gt_lookahead", max_decisions=3).run(
        [VLNEnv(world, episode, ENV)], on_decision=traces.append
    )
    np.testing.assert_array_equal(plain[0].trajectory, traced[0].trajectory)
    assert len(traces) == len(traced[0].steps)
    for k, tr in enumerate(traces):
        assert tr.decision == k and tr.max_decisions == 3
        assert tr.observation.rgb.shape == (12, 56, 56, 3)
        assert tr.scores.shape == (1 + len(tr.node_positions),)
        assert tr.probabilities.sum() == pytest.approx(1.0)
        assert len(tr.candidate_nodes) == len(tr.candidates.positions)
        assert tr.action == int(np.argmax(tr.scores))  # eval: the best-scored column
    assert traces[0].scores[0] == -np.inf  # no STOP at the first decision


def test_decision_panels_show_real_views_per_candidate(world, clip, episode, tmp_path):
    models = _models(clip)
    panels = DecisionPanels(tmp_path / "panels", models, "gt_lookahead", view_resolution=16)
    result = _agent(models, "gt_lookahead", max_decisions=2).run(
        [VLNEnv(world, episode, ENV)], on_decision=panels
    )[0]
    assert len(panels.written) == len(result.steps) > 0
    assert panels.written[0].name == "decision_01.png"
    assert panels.written[0].parent.name == f"episode_{episode.episode_id}"
    for p in panels.written:
        with Image.open(p) as img:
            assert img.format == "PNG" and np.asarray(img.convert("RGB")).std() > 10
    with pytest.raises(ValueError, match="variant"):
        DecisionPanels(tmp_path, models, "nerf")


def test_decision_panel_of_hnr_has_predicted_views_and_cosines(world, clip, episode):
    from hnr_taichi.model import HNR, HNRConfig

    torch.manual_seed(0)
    hnr = HNR(HNRConfig.small(n_samples=8, mlp_layers=1, view_layers=1)).eval()
    models = _models(clip, hnr)
    panels = DecisionPanels("unused", models, "hnr_lookahead", 16, predicted_resolution=8)
    seen: list = []

    def gather(trace):
        seen.append((trace, panels.candidate_views(trace)))

    _agent(models, "hnr_lookahead", max_decisions=1, lookahead_depth_resolution=4).run(
        [VLNEnv(world, episode, ENV)], on_decision=gather
    )
    ((trace, views),) = seen
    assert len(views) == len(trace.candidates.positions) > 0
    for v in views:
        assert v.real.shape == (12, 16, 16, 3) and v.predicted.shape == (12, 8, 8, 3)
        assert v.cosine.shape == (12,) and np.all(np.abs(v.cosine) <= 1.0 + 1e-5)
    assert sum(v.chosen for v in views) == (1 if trace.action > 0 else 0)
    from vln_policy.plots import decision_figure

    fig = decision_figure(trace, views, 3.0, "hnr_lookahead")
    rows = [ax.get_ylabel() for ax in fig.axes]
    assert rows.count("real") == rows.count("HNR") == len(views)
    cos_texts = [
        t.get_text() for ax in fig.axes for t in ax.texts if t.get_text().startswith("cos")
    ]
    assert len(cos_texts) == 12 * len(views)


def _row(name, sr, lo, hi):
    return {
        "name": name,
        "summary": {
            "n_valid": 10,
            "n_paths": 5,
            "bootstrap_unit": "path",
            "mean": {"sr": sr, "spl": sr / 2, "ndtw": 0.4},
            "ci": {"sr": [lo, hi], "spl": [lo / 2, hi / 2], "ndtw": [0.3, 0.5]},
        },
    }


def test_results_plot_has_intervals_per_configuration(tmp_path):
    rows = [_row("single-view", 0.2, 0.1, 0.3), _row("HNR lookahead", 0.3, 0.15, 0.4)]
    paired = [
        {
            "name": "HNR lookahead",
            "baseline": "single-view",
            "mean": {"sr": 0.1, "spl": 0.05, "ndtw": 0.0},
            "ci": {"sr": [-0.05, 0.2], "spl": [-0.1, 0.1], "ndtw": [-0.02, 0.02]},
        }
    ]
    fig = navigation_results_figure(rows, paired)
    axes = fig.axes
    assert [ax.get_title() for ax in axes[:3]] == [
        "SR, 95 % interval",
        "SPL, 95 % interval",
        "nDTW, 95 % interval",
    ]
    sr = axes[0]
    assert [t.get_text().split("\n")[0] for t in sr.get_yticklabels()] == [
        "single-view",
        "HNR lookahead",
    ]
    caps = [c for c in sr.containers]
    assert len(caps) == 2  # one error bar per configuration
    lo_hi = sorted(
        tuple(np.round(seg[:, 0], 6)) for c in caps for seg in c.lines[2][0].get_segments()
    )
    assert lo_hi == [(10.0, 30.0), (15.0, 40.0)]  # the intervals, in %
    assert "paired difference in SR" in axes[3].get_title()
    with Image.open(save_figure(fig, tmp_path / "r.png")) as img:
        assert img.format == "PNG"
    with pytest.raises(ValueError, match="rows"):
        navigation_results_figure([])


class _Step:
    def __init__(self, action):
        self.action = action


def test_progress_bar_counts_decisions_against_the_budget():
    out = io.StringIO()
    bar = DecisionProgress(15, file=out)
    assert bar.bar.total == 15
    for d in range(1, 7):
        bar.update(d, 1, actions=10 * d)
    assert "6/15" in out.getvalue() and "60 actions" in out.getvalue()
    steps = [_Step("move")] * 5 + [_Step("stop")]
    bar.close(len(steps), end_reason(steps, 15))
    final = out.getvalue().split("\r")[-1]
    assert "6/6" in final and "100%" in final
    assert "the policy stopped, budget 15" in final
    assert end_reason([_Step("move")] * 15, 15) == "decision budget spent"
    assert end_reason([_Step("move")] * 4, 15).startswith("the episode ended")
    quiet = DecisionProgress(15, enabled=False)
    quiet.update(1)
    quiet.close(1)
    with pytest.raises(ValueError, match="budget"):
        DecisionProgress(0)
