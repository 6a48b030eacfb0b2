"""HNR.with_k_neighbors (K' < K nearest features at inference) and the library home of hnr-eval
(hnr_taichi.hnr_eval, re-exported by the command line hnr_taichi.cli.eval_hnr)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
from hnr_taichi.model import HNR, HNRConfig, candidate_poses

D = 512


def _model(dtype: torch.dtype = torch.float32) -> HNR:
    torch.manual_seed(3)
    model = HNR(HNRConfig.small(n_samples=32)).to(dtype).eval()
    with torch.no_grad():  # a "missing" embedding that is not zero, so folding it matters
        model.neighbor_encoder.missing.normal_()
        model.rgbd_encoder.missing.normal_()
    return model


def _sparse_cloud(dtype: torch.dtype = torch.float32) -> FeatureCloud:
    """Features more than 2 R apart around the origin: no ray sample has two within R."""
    positions = torch.tensor(
        [[2.0, 0.0, 1.2], [0.0, 2.5, 1.0], [-2.2, -0.3, 1.4], [0.4, -2.4, 1.1]], dtype=dtype
    )
    assert torch.pdist(positions).min() > 2 * HNRConfig.small().knn_radius
    g = torch.Generator().manual_seed(0)
    feats = torch.nn.functional.normalize(torch.randn(4, D, generator=g), dim=-1).to(dtype)
    yaw = torch.atan2(-positions[:, 1], -positions[:, 0])  # observed from the origin
    return FeatureCloud(feats, positions, yaw, torch.full((4,), 0.3, dtype=dtype))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_with_k_neighbors_renders_what_the_model_renders_with_k_features_in_reach(k):
    """With at most one feature within the radius of any sample, the K = 4 model and its
    k-neighbour copy render the same views (feature branch) and RGB-D (colour branch)."""
    model = _model()
    small = model.with_k_neighbors(k)
    assert small is not model and small.cfg.k_neighbors == k and not small.training
    assert dataclasses.replace(small.cfg, k_neighbors=model.cfg.k_neighbors) == model.cfg
    cloud = _sparse_cloud()
    poses = candidate_poses([[0.0, 0.0, 0.0]])
    g = torch.Generator().manual_seed(1)
    rgb = RGBPointCloud(cloud.positions + 0.05 * torch.randn(4, 3, generator=g), torch.rand(4, 3))
    with torch.no_grad():
        full, part = model.render(cloud, poses), small.render(cloud, poses)
        full_rgbd = model.render_rgbd(cloud, rgb, poses, resolution=8)
        part_rgbd = small.render_rgbd(cloud, rgb, poses, resolution=8)
    assert full.n_samples == part.n_samples > 0
    assert float(full.opacity.max()) > 0.0  # the views see the features
    for a, b in ((full.views, part.views), (full.regions, part.regions)):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(part.depth, full.depth, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(part_rgbd.rgb, full_rgbd.rgb, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(part_rgbd.depth, full_rgbd.depth, rtol=1e-4, atol=1e-5)


def test_with_k_neighbors_keeps_the_model_and_its_settings():
    model = _model(torch.float64).set_precision("bf16")
    before = {key: value.clone() for key, value in model.state_dict().items()}
    small = model.with_k_neighbors(2)
    assert model.with_k_neighbors(model.cfg.k_neighbors) is model
    assert small.precision == "bf16"
    assert {p.dtype for p in small.parameters()} == {torch.float64}
    after = model.state_dict()
    assert all(torch.equal(before[key], after[key]) for key in before)  # the original untouched
    width = model.cfg.mlp_width
    assert small.feature_mlp.input.weight.shape == (width, 2 * D)
    assert small.rgbd_mlp.feature_input.weight.shape == (model.cfg.rgbd_width, 2 * D)


@pytest.mark.parametrize("k", [0, 5, -1])
def test_with_k_neighbors_refuses_k_outside_1_to_K(k):
    with pytest.raises(ValueError, match=r"k: expected 1 <= k <= 4 \(the model's K\)"):
        _model().with_k_neighbors(k)


def test_cli_module_reexports_the_library():
    from hnr_taichi import hnr_eval
    from hnr_taichi.cli import eval_hnr as cli

    for name in ("BIN_EDGES", "BIN_NAMES", "EvalConfig", "adapt_k", "evaluate", "plot_png"):
        assert getattr(cli, name) is getattr(hnr_eval, name)
    model = _model()
    small = hnr_eval.adapt_k(model, 2)
    expected = model.with_k_neighbors(2).state_dict()
    assert all(torch.equal(value, expected[key]) for key, value in small.state_dict().items())
