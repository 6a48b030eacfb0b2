"""matplotlib figures of hnr_taichi: label placement, the world map, hnr-eval and training
curves; valid PNGs, the expected legend entries, labels that do not overlap, no global state."""

from __future__ import annotations

import itertools
import json
import math

import matplotlib
import numpy as np
import pytest
from PIL import Image

from hnr_taichi.plots import (
    LabelRequest,
    hnr_eval_figure,
    new_figure,
    place_labels,
    plot_style,
    save_figure,
    training_log_figure,
    world_map_figure,
)
from hnr_taichi.world import World, load_house_spec

HOUSE = "house_s0_r3"


@pytest.fixture(scope="module")
def world() -> World:
    from pathlib import Path

    assets = Path(__file__).resolve().parents[1] / "assets"
    return World.from_spec(load_house_spec(assets / "houses" / f"{HOUSE}.json"), name=HOUSE)


def _label_boxes(fig) -> list:
    from matplotlib.text import Text

    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    return [
        Text.get_window_extent(t, renderer)
        for ax in fig.axes
        for t in ax.texts
        if t.get_gid() == "label"
    ]


def _assert_disjoint(boxes) -> None:
    for a, b in itertools.combinations(boxes, 2):
        w = min(a.x1, b.x1) - max(a.x0, b.x0)
        h = min(a.y1, b.y1) - max(a.y0, b.y0)
        assert w <= 0.5 or h <= 0.5, (a, b)


def _png(path) -> np.ndarray:
    with Image.open(path) as img:
        assert img.format == "PNG"
        return np.asarray(img.convert("RGB"))


def test_no_global_matplotlib_state_changes(tmp_path):
    backend = matplotlib.get_backend()
    before = dict(matplotlib.rcParams)
    with plot_style():
        fig = new_figure(2, 2)
        fig.add_subplot().plot([0, 1], [0, 1])
    save_figure(fig, tmp_path / "a.png")
    assert matplotlib.get_backend() == backend
    assert dict(matplotlib.rcParams) == before
    assert _png(tmp_path / "a.png").shape[:2] == (220, 220)
    with pytest.raises(ValueError, match="width"):
        new_figure(0, 2)


def test_crowded_labels_do_not_overlap():
    rng = np.random.default_rng(0)
    anchors = rng.uniform(4.0, 6.0, size=(14, 2))  # 14 labels within 2 x 2 m of a 10 m map
    with plot_style():
        fig = new_figure(6, 6, dpi=100)
        ax = fig.add_axes((0.05, 0.05, 0.9, 0.9))
        ax.set_xlim(0, 10)
        ax.set_ylim(0, 10)
        ax.set_aspect("equal")
        reqs = [LabelRequest(f"label {i}", tuple(a), 8.0) for i, a in enumerate(anchors)]
        anns = place_labels(ax, reqs, avoid_points=[[5.0, 5.0]])
    assert [a.get_text() for a in anns] == [r.text for r in reqs]
    boxes = _label_boxes(fig)
    assert len(boxes) == 14
    _assert_disjoint(boxes)
    # every label stays inside the axes, and labels moved off their anchor have a leader line
    axes_box = ax.get_window_extent()
    assert all(axes_box.x0 <= b.x0 and b.x1 <= axes_box.x1 for b in boxes)
    moved = [a for a in anns if a.xyann != (0, 0)]
    assert moved and all(a.arrow_patch is not None for a in moved)
    # the point to keep clear is not under any label
    p = ax.transData.transform((5.0, 5.0))
    assert not any(b.x0 < p[0] < b.x1 and b.y0 < p[1] < b.y1 for b in boxes)


def test_world_map_has_legend_path_and_non_overlapping_labels(world, tmp_path):
    start, goal = world.sample_navigable_point(np.random.default_rng(0), 2)
    path = world.shortest_path(start, goal)
    fig = world_map_figure(world, path, title="a house")
    legend = fig.legends[0]
    names = [t.get_text() for t in legend.get_texts()]
    assert {"path", "path start", "path end", "walls, furniture"} <= set(names)
    boxes = _label_boxes(fig)
    n_expected = len(world.spec.rooms) + len(world.spec.objects)
    assert len(boxes) == n_expected
    _assert_disjoint(boxes)
    texts = {t.get_text() for t in fig.axes[0].texts}
    assert {f"{r.type} {r.id}" for r in world.spec.rooms} <= texts
    img = _png(save_figure(fig, tmp_path / "map.png"))
    red = (img[..., 0] > 190) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 50  # the path is drawn


def test_hnr_eval_figure_has_every_series(tmp_path):
    bins = ["0-1", "1-2", "2-3", "3-4", "4-5", "5+"]
    series = [0.8, 0.7, 0.6, None, 0.5, 0.4]
    result = {
        "bins": bins,
        "view": {
            "hnr": series,
            "nearest_view": series,
            "mean_embedding": series,
            "count": [3] * 6,
        },
        "region": {"hnr": series, "nearest_view": series, "count": [3] * 6},
        "ablations": {"k_view": {"1": series, "4": series, "6": None}, "model_k": 4},
        "n_future_views": 18,
    }
    fig = hnr_eval_figure(result)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 3
    legend = [[t.get_text() for t in ax.get_legend().get_texts()] for ax in axes]
    assert "HNR" in legend[0] and "nearest observed view (no lookahead)" in legend[0]
    assert "mean training embedding" in legend[0] and "mean training embedding" not in legend[1]
    assert legend[2] == ["K = 1", "K = 4 (trained)"]
    assert axes[0].get_xticklabels()[0].get_text() == "0-1 m\nn=3"
    y = axes[0].get_lines()[0].get_ydata()
    assert np.isnan(y[3]) and y[0] == pytest.approx(0.8)  # a missing bin is left out
    assert _png(save_figure(fig, tmp_path / "e.png")).shape[1] > 1000


def test_hnr_eval_writes_png(tmp_path):
    from hnr_taichi.cli.eval_hnr import plot_png

    result = json.loads(
        json.dumps(
            {
                "bins": ["0-1", "5+"],
                "view": {"hnr": [0.5, 0.2], "count": [1, 1]},
                "region": {"hnr": [0.4, None], "count": [1, 1]},
                "ablations": None,
            }
        )
    )
    img = _png(plot_png(result, tmp_path / "eval.png"))
    assert img.std() > 5


def test_training_curves_split_scales_and_mark_resumes(tmp_path):
    steps = np.arange(1, 101, dtype=float)
    rng = np.random.default_rng(0)
    series = {
        "loss/total": (steps, 2.0 / steps + 0.01 * rng.random(100)),
        "optim/lr": (steps, np.full(100, 3e-4)),
        "optim/grad_norm": (steps, 5.0 + rng.random(100)),
        "throughput/views_per_s": (steps, 6.0 + rng.random(100)),
    }
    fig = training_log_figure(series, "step", "run", resumes=[50])
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert titles == ["loss", "optim: lr", "optim: grad_norm", "throughput"]
    loss_ax = fig.axes[0]
    assert loss_ax.get_yscale() == "log"
    assert any(math.isclose(line.get_xdata()[0], 50) for line in loss_ax.get_lines())
    assert [t.get_text() for t in loss_ax.get_legend().get_texts()] == ["total"]
    assert _png(save_figure(fig, tmp_path / "c.png")).std() > 5
    with pytest.raises(ValueError, match="series"):
        training_log_figure({})
