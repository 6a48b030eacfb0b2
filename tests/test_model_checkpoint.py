"""HNR checkpoints through hnr_taichi.save_checkpoint / load_checkpoint."""

import pytest
import torch

import hnr_taichi
from hnr_taichi.model import HNR, HNRConfig, candidate_poses, random_feature_cloud


def test_round_trip_restores_config_weights_and_outputs(tmp_path):
    torch.manual_seed(0)
    cfg = HNRConfig.small(n_samples=32, mlp_layers=2, max_samples_per_ray=8)
    model = HNR(cfg).eval()
    path = model.save(tmp_path / "hnr.ckpt", step=7)
    ckpt = hnr_taichi.load_checkpoint(path, expected_model="hnr")
    assert ckpt.config == cfg.to_dict() and ckpt.state["step"] == 7
    loaded = HNR.load(path).eval()
    assert loaded.cfg == cfg
    for (name, a), (_, b) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    cloud = random_feature_cloud(300, size=(8.0, 8.0, 3.0), n_boxes=2, seed=4)
    poses = candidate_poses([[1.0, 1.2, 0.0]], n_views=2)
    with torch.no_grad():
        a, b = model.render(cloud, poses), loaded.render(cloud, poses)
    assert a.n_samples > 0
    torch.testing.assert_close(b.views, a.views, atol=0, rtol=0)


def test_load_refuses_another_models_checkpoint(tmp_path):
    path = hnr_taichi.save_checkpoint(tmp_path / "clip.ckpt", "clip", {"a": 1}, {"model": {}})
    with pytest.raises(ValueError, match="clip"):
        HNR.load(path)


def test_load_refuses_an_invalid_config(tmp_path):
    bad = {**HNRConfig.small().to_dict(), "k_neighbors": 0}
    path = hnr_taichi.save_checkpoint(tmp_path / "bad.ckpt", "hnr", bad, {"model": {}})
    with pytest.raises(ValueError, match="k_neighbors"):
        HNR.load(path)
