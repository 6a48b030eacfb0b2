"""HNR pre-training: where the future views stand ("candidates" / "reachable") and a run that
starts from another checkpoint's weights (``init``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import TINY_PRETRAIN, tiny_pretrain_cfg

from hnr_taichi import load_checkpoint
from hnr_taichi.model import HNR
from hnr_taichi.pretrain import (
    CHECKPOINT_NAME,
    EpisodeSampler,
    HouseViews,
    PretrainConfig,
    export_model,
    pretrain,
)


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"future_views": "anywhere"}, "future_views"),
        ({"future_min_distance": 0.0}, "future_min_distance"),
        ({"future_min_distance": 2.0, "future_max_distance": 2.0}, "future_max_distance"),
        ({"future_max_distance": float("inf")}, "future_max_distance"),
        ({"init": ""}, "init"),
    ],
)
def test_config_errors_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        PretrainConfig(**kw)


@pytest.fixture(scope="module")
def house(pretrain_encoder):
    cfg = PretrainConfig(**{**TINY_PRETRAIN, "n_rooms": 3, "nodes_per_house": 16})
    return HouseViews(2000, cfg, pretrain_encoder)


def test_reachable_future_views_stand_anywhere_reachable_in_the_distance_range(
    house, pretrain_encoder
):
    cfg = PretrainConfig(
        **{**TINY_PRETRAIN, "n_rooms": 3, "nodes_per_house": 16, "n_candidates": 4},
        future_views="reachable",
        future_min_distance=0.5,
        future_max_distance=6.0,
    )
    sampler = EpisodeSampler(cfg, pretrain_encoder, [2000], (0, 0))
    grid = house.world.occupancy
    dists, hidden = [], 0
    for node in house.starts:
        points = sampler._reachable_points(house, node, 4)
        assert points.shape[1] == 3 and 1 <= len(points) <= 4
        agent = house.nodes[node]
        assert (grid.component_of(points) == grid.component_of(agent)).all()
        assert np.allclose(points[:, 2], agent[2])
        d = np.linalg.norm(points[:, :2] - agent[:2], axis=1)
        assert ((d >= 0.5) & (d <= 6.0)).all()
        for p in points:
            assert math.isfinite(house.world.geodesic_distance(agent, p))
            hidden += not grid.segment_navigable(agent, p)
        dists.extend(d)
    dists = np.asarray(dists)
    # unlike the walk's candidates (1-3 m, straight navigable segments): far and behind walls
    assert (dists > 3.0).mean() > 0.2 and (dists < 1.0).any()
    assert hidden > 0


def test_reachable_mode_walks_the_candidate_graph_and_renders_its_future_views(pretrain_encoder):
    cfg = PretrainConfig(
        **{**TINY_PRETRAIN, "n_candidates": 3}, future_views="reachable", future_max_distance=5.0
    )
    sampler = EpisodeSampler(cfg, pretrain_encoder, [2000], (0, 0))
    for _ in range(3):
        before = list(sampler.episode["path"]) if sampler.episode else None
        batch = sampler.next_batch()
        path = sampler.episode["path"]
        house = sampler.house(sampler.episode["house"])
        assert int(path[-1]) in house.neighbors[int(path[-2])].tolist()
        if before is not None and len(path) == len(before) + 1:
            assert path[:-1] == before
        cams = batch.poses[:, :3, 3].double().numpy()
        agent = house.nodes[int(path[-2])]
        d = np.linalg.norm(cams[:, :2] - agent[:2], axis=1)
        assert batch.poses.shape[0] == batch.target_views.shape[0] <= 3
        assert ((d >= cfg.future_min_distance - 1e-4) & (d <= 5.0 + 1e-4)).all()


def test_reachable_mode_resumes_exactly(tmp_path, pretrain_encoder):
    kw = dict(future_views="reachable")
    full = pretrain(tiny_pretrain_cfg(tmp_path, "full", steps=4, **kw), encoder=pretrain_encoder)
    pretrain(tiny_pretrain_cfg(tmp_path, "half", steps=2, **kw), encoder=pretrain_encoder)
    resumed = pretrain(
        tiny_pretrain_cfg(tmp_path, "half", steps=4, resume=True, **kw), encoder=pretrain_encoder
    )
    assert _same_weights(full.model, resumed.model)
    other = pretrain(tiny_pretrain_cfg(tmp_path, "cands", steps=4), encoder=pretrain_encoder)
    assert not _same_weights(full.model, other.model)  # the setting changes what is trained


def test_init_starts_from_the_checkpoint_s_weights_and_records_it(tmp_path, pretrain_encoder):
    first = pretrain(tiny_pretrain_cfg(tmp_path, "first", steps=2), encoder=pretrain_encoder)
    small = export_model(tmp_path / "first" / CHECKPOINT_NAME, tmp_path / "first.pt")
    start = pretrain(
        tiny_pretrain_cfg(tmp_path, "start", steps=0, init=str(small)), encoder=pretrain_encoder
    )
    assert _same_weights(start.model, first.model)
    assert not _same_weights(start.model, HNR(first.model.cfg))
    extra = load_checkpoint(tmp_path / "start" / CHECKPOINT_NAME).extra
    assert extra["init"] == str(small) and extra["init_step"] == 2
    assert len(extra["init_sha256"]) == 64
    more = pretrain(
        tiny_pretrain_cfg(tmp_path, "more", steps=2, init=str(small)), encoder=pretrain_encoder
    )
    assert not _same_weights(more.model, first.model)  # and trains on from there


def test_init_of_another_model_or_clip_is_refused_naming_both(tmp_path, pretrain_encoder):
    pretrain(tiny_pretrain_cfg(tmp_path, "first", steps=0), encoder=pretrain_encoder)
    ckpt = tmp_path / "first" / CHECKPOINT_NAME
    with pytest.raises(ValueError, match="init: .*another model config"):
        pretrain(
            tiny_pretrain_cfg(tmp_path, "k2", steps=0, init=str(ckpt), k_neighbors=2),
            encoder=pretrain_encoder,
        )
    other = export_model(ckpt, tmp_path / "other_clip.pt", clip_sha256="ab" * 32)
    with pytest.raises(ValueError, match=r"init: .*SHA-256 abab.*this run's clip 'random'"):
        pretrain(
            tiny_pretrain_cfg(tmp_path, "clip", steps=0, init=str(other)), encoder=pretrain_encoder
        )
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        pretrain(
            tiny_pretrain_cfg(tmp_path, "gone", steps=0, init=str(tmp_path / "missing.pt")),
            encoder=pretrain_encoder,
        )
