"""hnr-eval: JSON keys and distance bins, baselines, K ablation, the PNG plot."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from PIL import Image

from hnr_taichi.cli.eval_hnr import BIN_NAMES, EvalConfig, adapt_k, evaluate, main
from hnr_taichi.model import HNR, HNRConfig

D = 512


def _save(path, use_pos_embedding: bool = True, seed: int = 0, clip_sha256=None) -> None:
    cfg = HNRConfig.small(n_samples=24, use_pos_embedding=use_pos_embedding)
    torch.manual_seed(seed)
    model = HNR(cfg)
    stats = {
        "mean_view_embedding": torch.randn(D),
        "mean_region_embedding": torch.randn(D),
        "n_views": 10,
    }
    extra = {"pretrain_config": {"train_seed": 1000, "n_houses": 4}, "clip": "random"}
    if clip_sha256 is not None:
        extra["clip_sha256"] = clip_sha256
    model.save(path, extra=extra, stats=stats, step=0)


TINY = dict(
    clip="random",
    n_houses=1,
    n_rooms=2,
    episodes_per_house=1,
    observe_steps=2,
    per_bin=1,
    n_regions=2,
    render_resolution=56,
    threads=1,
)


def test_eval_writes_json_and_png_with_all_bins(tmp_path):
    ckpt, nopos = tmp_path / "hnr.pt", tmp_path / "nopos.pt"
    _save(ckpt)
    _save(nopos, use_pos_embedding=False)
    out = tmp_path / "eval"
    args = ["--checkpoint", str(ckpt), "--no-pos-checkpoint", str(nopos), "--out", str(out)]
    for key, value in TINY.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    assert main(args) == 0  # the exit status of a successful run
    saved = json.loads((out / "eval.json").read_text())
    assert saved["bins"] == list(BIN_NAMES) == ["0-1", "1-2", "2-3", "3-4", "4-5", "5+"]
    for level in ("view", "region"):
        for method in ("hnr", "mean_embedding", "nearest_view", "no_pos_embedding"):
            series = saved[level][method]
            assert len(series) == 6
            assert all(v is None or -1.0 <= v <= 1.0 for v in series)
        assert len(saved[level]["count"]) == 6
    assert sum(saved["view"]["count"]) == saved["n_future_views"] > 0
    k_view = saved["ablations"]["k_view"]
    assert set(k_view) == {"1", "2", "4", "6"}
    assert k_view["6"] is None and k_view["4"] == saved["view"]["hnr"]
    assert len(k_view["1"]) == 6
    assert saved["ablations"]["no_pos_embedding"]["view"] == saved["view"]["no_pos_embedding"]
    coverage = saved["coverage"]
    assert coverage["radius_m"] == 0.5 and set(coverage["groups"]) == {"low", "mid", "high"}
    fractions = [v for v in coverage["observed_fraction"] if v is not None]
    assert fractions and all(0.0 <= v <= 1.0 for v in fractions)
    per_bin = [sum(coverage["view"][f"count {g}"][b] for g in coverage["groups"]) for b in range(6)]
    assert per_bin == saved["view"]["count"]  # every future view in exactly one group
    with Image.open(out / "eval.png") as img:  # matplotlib: view, region and K panels
        assert img.format == "PNG" and img.size[0] > 1200 and img.size[1] > 400


def test_eval_refuses_training_houses(tmp_path):
    ckpt = tmp_path / "hnr.pt"
    _save(ckpt)
    cfg = EvalConfig(checkpoint=str(ckpt), eval_seed=1002, **TINY)
    with pytest.raises(ValueError, match="eval_seed"):
        evaluate(cfg)


def test_eval_config_errors_name_the_field():
    with pytest.raises(ValueError, match="k_checkpoints"):
        EvalConfig(k_checkpoints=("six",))
    with pytest.raises(ValueError, match="per_bin"):
        EvalConfig(per_bin=0)
    with pytest.raises(ValueError, match="coverage_radius"):
        EvalConfig(coverage_radius=0.0)
    for bad in (("a.pt",), ("hnr=a.pt",), ("k2=a.pt",), ("a b=x.pt",), ("x=a.pt", "x=b.pt")):
        with pytest.raises(ValueError, match="compare"):
            EvalConfig(compare=bad)
    with pytest.raises(ValueError, match="n_bootstrap"):
        EvalConfig(n_bootstrap=10)


def test_observed_fraction_counts_the_cells_whose_surface_was_observed():
    from hnr_taichi import geometry
    from hnr_taichi.feature_cloud import FeatureCloud, lift_features
    from hnr_taichi.hnr_eval import coverage_group, observed_fraction

    poses = geometry.camera_to_world(
        torch.tensor([[0.0, 0.0, 1.2], [0.0, 0.0, 1.2]], dtype=torch.float64),
        torch.tensor([0.0, math.pi]),
    ).float()
    depth = torch.full((2, 14, 14), 3.0)
    depth[1, :, 7:] = 0.0  # the second view: half of its cells see nothing
    # a cloud at the first view's surface points: all of its cells, none of the second's
    surface = lift_features(torch.zeros(1, 7, 7, D), depth[:1, ::2, ::2], poses[:1])
    cloud = FeatureCloud(surface.features, surface.positions, surface.yaw, surface.size)
    frac = observed_fraction(cloud, depth, poses, (7, 7), 0.5)
    assert frac.tolist() == [1.0, 0.0]
    # the second view's left half moved into the cloud: every cell with a surface observed
    left = lift_features(torch.zeros(1, 7, 7, D), depth[1:, ::2, ::2], poses[1:])
    both = FeatureCloud(
        torch.cat([cloud.features, left.features]),
        torch.cat([cloud.positions, left.positions]),
        torch.cat([cloud.yaw, left.yaw]),
        torch.cat([cloud.size, left.size]),
    )
    assert observed_fraction(both, depth, poses, (7, 7), 0.5).tolist() == [1.0, 1.0]
    assert observed_fraction(FeatureCloud.empty(D), depth, poses, (7, 7), 0.5).tolist() == [0, 0]
    assert [coverage_group(f) for f in (0.0, 0.34, 0.9, 1.0)] == ["low", "mid", "high", "high"]
    with pytest.raises(ValueError, match="fraction"):
        coverage_group(1.5)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_adapt_k_equals_missing_neighbours(k):
    torch.manual_seed(1)
    model = HNR(HNRConfig.small(n_samples=24)).eval()
    with torch.no_grad():
        model.neighbor_encoder.missing.normal_()
    small = adapt_k(model, k)
    assert small.cfg.k_neighbors == k
    n, big = 5, model.cfg.k_neighbors
    feats = torch.randn(n, big, D)
    rel = torch.randn(n, big, 6)
    valid = torch.ones(n, big, dtype=torch.bool)
    valid[:, k:] = False
    with torch.no_grad():
        full = model.feature_mlp(model.neighbor_encoder(feats, rel, valid))
        part = small.feature_mlp(small.neighbor_encoder(feats[:, :k], rel[:, :k], valid[:, :k]))
    torch.testing.assert_close(part[0], full[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(part[1], full[1], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="k"):
        adapt_k(model, big + 1)
    assert dataclasses.replace(small.cfg, k_neighbors=big) == model.cfg


def test_eval_refuses_a_clip_whose_grid_is_not_the_models(tmp_path):
    from helpers import tiny_clip_config

    from hnr_taichi.clip import random_clip, save_clip

    ckpt = tmp_path / "hnr.pt"
    _save(ckpt)  # the small model predicts 7 x 7 regions per view
    loaded = random_clip(tiny_clip_config(), seed=0)  # a 2 x 2 grid of region features
    clip = save_clip(tmp_path / "clip.pt", loaded.model, loaded.config)
    cfg = EvalConfig(
        checkpoint=str(ckpt), out=str(tmp_path / "eval"), **{**TINY, "clip": str(clip)}
    )
    with pytest.raises(ValueError, match="2 x 2 grid of region features.*7 x 7 regions"):
        evaluate(cfg)


def test_compare_pairs_other_checkpoints_on_the_same_views(tmp_path):
    main_ckpt, same, other = tmp_path / "hnr.pt", tmp_path / "same.pt", tmp_path / "other.pt"
    _save(main_ckpt)
    _save(same)  # the same weights: every paired difference is exactly 0
    _save(other, seed=1)
    tiny = {**TINY, "n_houses": 2, "episodes_per_house": 2, "per_bin": 2, "k_values": (4,)}
    cfg = EvalConfig(checkpoint=str(main_ckpt), compare=(f"same={same}", f"other={other}"), **tiny)
    result = evaluate(cfg)
    views = result["per_view"]
    assert len(views) == result["n_future_views"] > 0
    assert {r["episode"] for r in views} <= set(range(4))
    assert all(set(r["view"]) == {"hnr", "same", "other", "nearest_view"} for r in views)
    assert all(abs(r["distance_m"] - (r["bin"] + 0.5)) <= 0.75 or r["bin"] == 5 for r in views)
    same_diff = result["comparisons"]["same"]
    assert same_diff["baseline"] == "hnr" and same_diff["unit"] == "episode"
    for level in ("view", "region"):
        assert all(m in (None, 0.0) for m in same_diff[level]["mean"])
    diff = result["comparisons"]["other"]
    for b in range(6):
        rows = [r for r in views if r["bin"] == b]
        if not rows:
            assert diff["view"]["mean"][b] is None
            continue
        expect = sum(r["view"]["other"] - r["view"]["hnr"] for r in rows) / len(rows)
        assert diff["view"]["mean"][b] == pytest.approx(expect, abs=1e-9)
        assert diff["view"]["n_episodes"][b] == len({r["episode"] for r in rows})
        ci = diff["view"]["ci"][b]
        if ci is not None:  # the interval holds the point estimate
            assert ci[0] <= expect + 1e-9 and expect - 1e-9 <= ci[1]
        # the table rows of both models are the same views' means
        assert result["view"]["other"][b] == pytest.approx(
            sum(r["view"]["other"] for r in rows) / len(rows), abs=1e-6
        )
    assert any(ci is not None and ci[0] < ci[1] for ci in diff["view"]["ci"])
    assert set(diff["view_by_coverage"]) == {"low", "mid", "high"}
    assert "other low" in result["coverage"]["view"]


def test_compare_refuses_a_checkpoint_of_another_clip(tmp_path):
    main_ckpt, other = tmp_path / "hnr.pt", tmp_path / "other.pt"
    _save(main_ckpt, clip_sha256="aa" * 32)
    _save(other, clip_sha256="bb" * 32)
    cfg = EvalConfig(checkpoint=str(main_ckpt), compare=(f"x={other}",), **TINY)
    with pytest.raises(ValueError, match=r"compare: .*bbbb.*aaaa"):
        evaluate(cfg)


def test_default_checkpoint_loads_outside_the_checkout(tmp_path, monkeypatch):
    """hnr-eval's default ``assets/...`` checkpoint is found inside assets_dir() from any
    working folder, as navigation and hnr-bench decision find theirs."""
    from pathlib import Path

    from hnr_taichi import load_checkpoint
    from hnr_taichi.assets import DEFAULT_HNR_FILE, assets_dir
    from hnr_taichi.hnr_eval import _load_model

    monkeypatch.chdir(tmp_path)
    spec = EvalConfig().checkpoint
    assert not Path(spec).exists()  # relative to the checkout, not to this folder
    model, ckpt = _load_model(spec)
    reference = load_checkpoint(assets_dir() / DEFAULT_HNR_FILE, expected_model="hnr")
    assert ckpt.config == reference.config and ckpt.state["step"] == reference.state["step"]


def test_a_checkpoint_named_twice_is_loaded_and_rendered_once(tmp_path, monkeypatch):
    """--k-checkpoints 6=X with --compare k6=X (the ablation script's pairing) is one model
    under two names: one load, one render per episode, the same rows."""
    import hnr_taichi.hnr_eval as hnr_eval

    main_ckpt, other = tmp_path / "hnr.pt", tmp_path / "other.pt"
    _save(main_ckpt)
    _save(other, seed=1)
    loads, renders = [], []
    real_load, real_render = hnr_eval._load_model, HNR.render
    monkeypatch.setattr(hnr_eval, "_load_model", lambda p: loads.append(p) or real_load(p))

    def counting_render(self, *args, **kwargs):
        renders.append(id(self))
        return real_render(self, *args, **kwargs)

    monkeypatch.setattr(HNR, "render", counting_render)
    same_path = str(tmp_path / "." / "other.pt")  # another spelling of the same file
    cfg = EvalConfig(
        checkpoint=str(main_ckpt),
        compare=(f"a={other}", f"b={same_path}"),
        **{**TINY, "k_values": (4,)},
    )
    result = evaluate(cfg)
    episodes = {r["episode"] for r in result["per_view"]}
    assert episodes and len(loads) == 2
    assert len(renders) == 2 * len(episodes) and len(set(renders)) == 2
    assert result["view"]["a"] == result["view"]["b"]
    assert result["comparisons"]["a"] == result["comparisons"]["b"]
    assert all(r["view"]["a"] == r["view"]["b"] for r in result["per_view"])
