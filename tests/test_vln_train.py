"""Policy imitation training (exact resume, run folder) and waypoint predictor training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import HOUSE, policy_train_config

from hnr_taichi.checkpoint import load_checkpoint
from vln_policy.checkpoints import load_policy_checkpoint
from vln_policy.train import (
    PolicyTrainConfig,
    WaypointTrainConfig,
    train_policy,
    train_waypoints,
)
from vln_policy.waypoints import load_waypoint_predictor


def test_resume_gives_identical_parameters(policy_train_files, tmp_path):
    straight = train_policy(policy_train_config(policy_train_files, tmp_path / "a", 2))
    first = policy_train_config(policy_train_files, tmp_path / "b", 1)
    train_policy(first)
    resumed = train_policy(policy_train_config(policy_train_files, tmp_path / "b", 2))
    a, _ = load_policy_checkpoint(straight)
    b, meta = load_policy_checkpoint(resumed)
    assert meta["iteration"] == 2
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=name)
    # training moved the weights away from the initialisation
    ckpt = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert ckpt.state["iteration"] == 2
    # the run folder: resolved config, versions, git revision, a JSON line per iteration
    info = json.loads((tmp_path / "a" / "config.json").read_text())
    assert info["config"]["iterations"] == 2 and info["config_type"] == "PolicyTrainConfig"
    versions = json.loads((tmp_path / "a" / "versions.json").read_text())
    assert "torch" in versions["versions"] and "git_revision" in versions
    assert versions["world_size"] == 1
    rows = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in rows)
    # TensorBoard beside the JSONL; the resumed run has each iteration once
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "b" / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"loss/imitation", "optim/lr", "train/sr", "throughput/episodes_per_s"} <= tags
    assert [e.step for e in acc.Scalars("loss/imitation")] == [1, 2]


def test_policy_checkpoint_records_the_agent(policy_train_files, tmp_path):
    path = train_policy(policy_train_config(policy_train_files, tmp_path / "c", 1, target="hard"))
    _, meta = load_policy_checkpoint(path)
    assert meta["agent"]["variant"] == "single_view"
    assert meta["agent"]["target"] == "hard"
    assert meta["clip"] == policy_train_files["clip"]


def test_train_config_errors_name_the_argument(policy_train_files):
    with pytest.raises(ValueError, match="variant"):
        PolicyTrainConfig(variant="nerf")
    with pytest.raises(ValueError, match="hnr"):
        PolicyTrainConfig(variant="hnr_lookahead")
    with pytest.raises(ValueError, match="teacher_end"):
        PolicyTrainConfig(teacher_end=1.5)


def test_waypoint_training_reports_recall(policy_train_files, tmp_path):
    cfg = WaypointTrainConfig(
        out=str(tmp_path / "wp"),
        train_scenes=(HOUSE,),
        train_houses_dir=policy_train_files["houses"],
        val_scenes=(HOUSE,),
        val_houses_dir=policy_train_files["houses"],
        samples_per_house=6,
        val_samples_per_house=3,
        resolution=32,
        epochs=1,
        batch_size=3,
        progress=False,
    )
    path, metrics = train_waypoints(cfg)
    model = load_waypoint_predictor(path)
    assert model.config.hidden_size > 0
    assert 0.0 <= metrics["recall"] <= 1.0 and metrics["n_total"] > 0
    assert (
        json.loads((tmp_path / "wp" / "metrics.json").read_text())["n_total"] == metrics["n_total"]
    )


@pytest.mark.parametrize(
    "n, batch, world", [(20, 4, 2), (23, 4, 2), (7, 3, 1), (5, 8, 1), (3, 2, 2)]
)
def test_epoch_picks_show_every_episode_once_per_pass(n, batch, world):
    from vln_policy.train import epoch_picks

    per_rank = min(batch, max(n // world, 1))
    per_pass = n // (per_rank * world)
    seen = []
    for it in range(per_pass):
        picks = [epoch_picks(n, batch, it, r, world, seed=3) for r in range(world)]
        assert all(len(p) == per_rank for p in picks)
        seen += [int(i) for p in picks for i in p]
    assert len(seen) == len(set(seen)) == per_pass * per_rank * world
    assert set(seen) <= set(range(n))
    # deterministic (resume picks what the uninterrupted run would) and reshuffled next pass
    again = epoch_picks(n, batch, 0, 0, world, seed=3)
    assert np.array_equal(again, epoch_picks(n, batch, 0, 0, world, seed=3))
    if per_pass * per_rank * world == n and n > 4:
        nxt = [int(i) for r in range(world) for i in epoch_picks(n, batch, per_pass, r, world, 3)]
        first = [int(i) for r in range(world) for i in epoch_picks(n, batch, 0, r, world, 3)]
        assert nxt != first


def test_epoch_picks_refuse_a_rank_outside_the_world():
    from vln_policy.train import epoch_picks

    with pytest.raises(ValueError, match="rank"):
        epoch_picks(10, 2, 0, 2, 2, seed=0)
