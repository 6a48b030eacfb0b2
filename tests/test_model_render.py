"""HNR rendering: shapes, rotation invariance, empty inputs, gradients, batching, bf16."""

import math

import pytest
import torch

from hnr_taichi import geometry
from hnr_taichi.clip import bf16_supported
from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
from hnr_taichi.model import HNR, HNRConfig, candidate_poses, random_feature_cloud

SIZE = (8.0, 8.0, 3.0)
CANDS = [[1.0, 1.2, 0.0], [5.0, 3.0, 0.0]]


def small_cfg(**kw) -> HNRConfig:
    return HNRConfig.small(n_samples=48, dropout=0.0, **kw)


@pytest.fixture(scope="module")
def cloud() -> FeatureCloud:
    return random_feature_cloud(600, size=SIZE, n_boxes=4, seed=1)


@pytest.fixture(scope="module")
def model() -> HNR:
    torch.manual_seed(0)
    return HNR(small_cfg()).eval()


def _poses(n_views=3, dtype=torch.float32):
    return candidate_poses(CANDS, n_views=n_views, dtype=dtype)


def test_small_config_shapes_and_finite(model, cloud):
    poses = _poses()
    regions, views, depth = model.render_views(cloud, poses)
    n = poses.shape[0]
    assert regions.shape == (n, 7, 7, 512) and views.shape == (n, 512) and depth.shape == (n, 7, 7)
    out = model.render(cloud, poses)
    assert out.n_samples > 0 and (out.opacity > 0).any()
    assert torch.isfinite(regions).all() and torch.isfinite(views).all()
    assert (depth >= 0).all() and (depth <= model.cfg.far + 1e-4).all() and (depth > 0).any()


def test_paper_config_shapes_on_tiny_inputs():
    torch.manual_seed(0)
    model = HNR(HNRConfig.paper()).eval()
    g = torch.Generator().manual_seed(2)
    pos = torch.rand(60, 3, generator=g) * 2.0 + torch.tensor([1.0, -1.0, 0.5])  # ahead of view 0
    cloud = FeatureCloud(torch.randn(60, 512, generator=g), pos, torch.zeros(60), torch.ones(60))
    poses = candidate_poses([[0.0, 0.0, 0.0]], n_views=2)
    with torch.no_grad():
        out = model.render(cloud, poses)
        pano = model.render_panoramas(cloud, [[0.0, 0.0, 0.0]], [0.3])
    assert out.regions.shape == (2, 7, 7, 512) and out.views.shape == (2, 512)
    assert out.n_samples > 0 and torch.isfinite(out.regions).all()
    assert pano.views.shape == (1, 12, 512) and pano.encoded.shape == (1, 12, 512)
    assert pano.candidate.shape == (1, 512) and pano.depth.shape == (1, 12, 7, 7)
    n_mlp = sum(p.numel() for p in model.feature_mlp.parameters())
    assert n_mlp == (2048 * 512 + 512) + 2 * 512 + 8 * (512 * 512 + 512) + (512 * 513 + 513)


def test_panorama_depth_from_the_rgbd_branch(model, cloud):
    """render_panoramas(depth_resolution=r) is render_rgbd of the 12 views of each candidate
    (one call for all candidates); without it the depth is the feature branch's 7 x 7."""
    g = torch.Generator().manual_seed(3)
    rgb_cloud = RGBPointCloud(cloud.positions.clone(), torch.rand(len(cloud), 3, generator=g))
    heads = [0.3, -1.0]
    with torch.no_grad():
        plain = model.render_panoramas(cloud, CANDS, heads)
        pano = model.render_panoramas(cloud, CANDS, heads, depth_resolution=6, rgb_cloud=rgb_cloud)
        poses = geometry.panorama_poses(
            torch.tensor(CANDS, dtype=torch.float64), torch.tensor(heads)
        )
        ref = model.render_rgbd(cloud, rgb_cloud, poses.reshape(-1, 4, 4), resolution=6)
    assert plain.depth.shape == (2, 12, 7, 7) and pano.depth.shape == (2, 12, 6, 6)
    torch.testing.assert_close(pano.depth, ref.depth.reshape(2, 12, 6, 6))
    torch.testing.assert_close(pano.views, plain.views)
    assert (pano.depth > 0).any() and torch.isfinite(pano.depth).all()
    with pytest.raises(ValueError, match="depth_resolution"):
        model.render_panoramas(cloud, CANDS, heads, depth_resolution=0)


def _rotated(cloud: FeatureCloud, poses: torch.Tensor, phi: float):
    c, s = math.cos(phi), math.sin(phi)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    turned = FeatureCloud(cloud.features, cloud.positions @ rot.T, cloud.yaw + phi, cloud.size)
    rot4 = torch.eye(4, dtype=torch.float64)
    rot4[:3, :3] = rot
    return turned, rot4 @ poses


@pytest.mark.parametrize("phi", [0.4, -2.0])
def test_render_is_rotation_invariant(cloud, phi):
    torch.manual_seed(0)
    model = HNR(small_cfg()).double().eval()
    c64 = cloud.to(dtype=torch.float64)
    poses = _poses(dtype=torch.float64)
    with torch.no_grad():
        base = model.render(c64, poses)
        turned = model.render(*_rotated(c64, poses, phi))
    assert base.n_samples == turned.n_samples > 0
    torch.testing.assert_close(turned.rendered, base.rendered, atol=1e-9, rtol=1e-7)
    torch.testing.assert_close(turned.regions, base.regions, atol=1e-8, rtol=1e-6)
    torch.testing.assert_close(turned.views, base.views, atol=1e-8, rtol=1e-6)
    torch.testing.assert_close(turned.depth, base.depth, atol=1e-9, rtol=1e-7)


def test_empty_cloud_renders_zeros_without_nan(model):
    out = model.render(FeatureCloud.empty(512), _poses(2))
    assert out.n_samples == 0
    assert torch.equal(out.rendered, torch.zeros_like(out.rendered))
    assert torch.equal(out.depth, torch.zeros_like(out.depth))
    assert torch.isfinite(out.regions).all() and torch.isfinite(out.views).all()


def test_rays_without_kept_samples_render_zeros(model, cloud):
    far_away = FeatureCloud(
        cloud.features, cloud.positions + torch.tensor([100.0, 0.0, 0.0]), cloud.yaw, cloud.size
    )
    out = model.render(far_away, _poses(2))
    assert out.n_samples == 0 and torch.equal(out.opacity, torch.zeros_like(out.opacity))
    assert torch.equal(out.rendered, torch.zeros_like(out.rendered))
    assert torch.isfinite(out.views).all()


def test_gradients_reach_the_parameters(cloud):
    torch.manual_seed(0)
    model = HNR(small_cfg()).train()
    out = model.render(cloud, _poses(2))
    g = torch.Generator().manual_seed(5)
    target = torch.randn(out.regions.shape, generator=g)
    loss = model.losses(
        pred_regions=out.regions,
        target_regions=target,
        pred_views=out.views,
        target_views=target[:, 0, 0],
    )["total"]
    loss.backward()
    for name, p in [
        ("neighbor_encoder.linear.weight", model.neighbor_encoder.linear.weight),
        ("feature_mlp.input.weight", model.feature_mlp.input.weight),
        ("feature_mlp.output.weight", model.feature_mlp.output.weight),
        ("view_encoder.view_token", model.view_encoder.view_token),
    ]:
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_batched_equals_per_view(model, cloud):
    poses = _poses(3)
    with torch.no_grad():
        batched = model.render(cloud, poses)
        parts = [model.render(cloud, poses[i : i + 1]) for i in range(poses.shape[0])]
    assert batched.n_samples == sum(p.n_samples for p in parts)
    for field in ("rendered", "regions", "views", "depth", "opacity"):
        single = torch.cat([getattr(p, field) for p in parts])
        torch.testing.assert_close(getattr(batched, field), single, atol=1e-5, rtol=1e-5)


def test_fused_path_equals_explicit_path(model, cloud):
    with torch.no_grad():
        a = model.render(cloud, _poses(2))
        b = model.render(cloud, _poses(2), fused=False)
    torch.testing.assert_close(a.rendered, b.rendered, atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(a.views, b.views, atol=1e-5, rtol=1e-4)


def test_fused_path_equals_explicit_path_forward_and_backward_in_float64(cloud):
    """The fused path composites MLP_feature's last hidden layer and applies the latent's
    output rows once per ray; the explicit path composites every sample's latent. Same values
    and the same gradients for every parameter and the cloud features."""
    torch.manual_seed(0)
    model = HNR(small_cfg()).double().train()
    c64 = cloud.to(dtype=torch.float64)
    feats = c64.features.clone().requires_grad_(True)
    c64 = FeatureCloud(feats, c64.positions, c64.yaw, c64.size)
    poses = _poses(2, dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    results = []
    for fused in (True, False):
        out = model.render(c64, poses, fused=fused)
        w_r = torch.randn(out.rendered.shape, generator=g, dtype=torch.float64)
        w_v = torch.randn(out.views.shape, generator=g, dtype=torch.float64)
        loss = (out.rendered * w_r).sum() + (out.views * w_v).sum() + out.depth.sum()
        params = [p for p in model.parameters() if p.requires_grad]
        grads = torch.autograd.grad(loss, [*params, feats], allow_unused=True)
        results.append((out, grads))
        g = torch.Generator().manual_seed(5)  # the same loss weights for both paths
    (a, ga), (b, gb) = results
    assert a.n_samples == b.n_samples > 0
    torch.testing.assert_close(a.rendered, b.rendered, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(a.views, b.views, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(a.opacity, b.opacity, atol=1e-12, rtol=1e-10)
    for x, y in zip(ga, gb, strict=True):
        if x is None or y is None:
            assert x is None and y is None
        else:
            torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-8)
    assert any(x is not None and bool(x.abs().sum() > 0) for x in ga)


def test_latent_of_a_weighted_sum_of_hiddens_is_the_weighted_sum_of_latents():
    torch.manual_seed(0)
    mlp = HNR(small_cfg()).double().feature_mlp
    pre = torch.randn(30, mlp.input.out_features, dtype=torch.float64)
    ray = torch.arange(30) // 7  # 5 rays, the last one of 2 samples
    w = torch.rand(30, dtype=torch.float64)
    latent, sigma = mlp.head(pre)
    hidden, sigma_h = mlp.hidden_head(pre)
    torch.testing.assert_close(sigma_h, sigma, atol=1e-12, rtol=1e-12)
    want = torch.zeros(5, latent.shape[1], dtype=torch.float64).index_add_(
        0, ray, w[:, None] * latent
    )
    h_sum = torch.zeros(5, hidden.shape[1], dtype=torch.float64).index_add_(
        0, ray, w[:, None] * hidden
    )
    w_sum = torch.zeros(5, dtype=torch.float64).index_add_(0, ray, w)
    torch.testing.assert_close(mlp.latent_of(h_sum, w_sum), want, atol=1e-12, rtol=1e-10)


def test_max_samples_per_ray_caps_the_samples(model, cloud):
    with torch.no_grad():
        full = model.render(cloud, _poses(2))
        capped = model.render(cloud, _poses(2), max_samples_per_ray=2)
    assert 0 < capped.n_samples <= 2 * 2 * len(CANDS) * 49 < full.n_samples


@pytest.mark.skipif(not bf16_supported(), reason="no bfloat16 matrix instructions")
def test_bf16_is_close_to_fp32(cloud):
    torch.manual_seed(0)
    model = HNR(small_cfg()).eval()
    with torch.no_grad():
        ref = model.render(cloud, _poses(2))
        model.set_precision("bf16")
        low = model.render(cloud, _poses(2))
    assert low.regions.dtype == torch.float32
    cos_view = torch.nn.functional.cosine_similarity(low.views, ref.views, dim=-1)
    cos_reg = torch.nn.functional.cosine_similarity(low.regions, ref.regions, dim=-1)
    assert cos_view.min() > 0.99 and cos_reg.min() > 0.99
    torch.testing.assert_close(low.depth, ref.depth, atol=0.1, rtol=0.05)


def test_render_rgbd_shapes_and_gradients(cloud):
    torch.manual_seed(0)
    model = HNR(small_cfg()).train()
    g = torch.Generator().manual_seed(3)
    rgb_cloud = RGBPointCloud(cloud.positions.clone(), torch.rand(len(cloud), 3, generator=g))
    out = model.render_rgbd(cloud, rgb_cloud, _poses(1), resolution=8)
    assert out.rgb.shape == (2, 8, 8, 3) and out.depth.shape == (2, 8, 8)
    assert ((out.rgb >= 0) & (out.rgb <= 1)).all() and (out.depth > 0).any()
    losses = model.losses(
        pred_rgb=out.rgb,
        target_rgb=torch.zeros_like(out.rgb),
        pred_depth=out.depth,
        target_depth=torch.full_like(out.depth, 2.0),
    )
    losses["total"].backward()
    for p in (model.rgbd_mlp.rgb_input.weight, model.rgbd_encoder.linear.weight):
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    depth_only = model.render_rgbd(cloud, None, _poses(1), resolution=8)  # navigation
    assert torch.isfinite(depth_only.depth).all()


def test_bad_inputs_are_named(model, cloud):
    with pytest.raises(ValueError, match="poses"):
        model.render(cloud, torch.eye(4))
    with pytest.raises(ValueError, match="cloud"):
        model.render(FeatureCloud.empty(64), _poses(1))
    with pytest.raises(TypeError, match="cloud"):
        model.render(cloud.positions, _poses(1))
    with pytest.raises(ValueError, match="precision"):
        model.set_precision("fp16")


def _ert_model(density_bias: float) -> HNR:
    torch.manual_seed(0)
    model = HNR(small_cfg()).double().eval()
    with torch.no_grad():  # a denser field, so that rays become opaque within a few samples
        model.feature_mlp.output.bias[model.cfg.feature_dim] = density_bias
    return model


@pytest.mark.parametrize(("threshold", "per_round"), [(1e-2, 2), (1e-3, 3)])
def test_early_termination_matches_exact_up_to_dropped_transmittance(cloud, threshold, per_round):
    model = _ert_model(8.0)
    poses = _poses(2, dtype=torch.float64)
    latents = []
    hook = model.feature_mlp.output.register_forward_hook(
        lambda _m, _i, out: latents.append(out[:, : model.cfg.feature_dim].abs().max())
    )
    with torch.no_grad():
        model.render(cloud, poses, fused=False)  # every sample's latent r_n, for the bound
        hook.remove()
        exact = model.render(cloud, poses)
        ert = model.render(cloud, poses, early_termination=threshold, termination_round=per_round)
    r_max = float(torch.stack(latents).max())
    assert 0 < ert.n_samples < exact.n_samples  # some rays were dropped early
    # what was dropped weighs at most T_drop < threshold (values: times the largest |r_n|)
    diff = (ert.rendered - exact.rendered).abs().max()
    assert float(diff) <= threshold * r_max + 1e-12
    assert float((ert.opacity - exact.opacity).abs().max()) <= threshold + 1e-12
    assert float((ert.depth - exact.depth).abs().max()) <= threshold * model.cfg.far + 1e-12
    assert (exact.opacity - ert.opacity).min() >= -1e-12  # dropped weights are >= 0


def test_early_termination_without_drops_equals_exact(cloud):
    model = _ert_model(0.5)
    poses = _poses(2, dtype=torch.float64)
    with torch.no_grad():
        exact = model.render(cloud, poses)
        # a threshold no ray reaches: every kept sample is evaluated, in rounds of 3
        ert = model.render(cloud, poses, early_termination=1e-200, termination_round=3)
    assert ert.n_samples == exact.n_samples
    torch.testing.assert_close(ert.rendered, exact.rendered, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(ert.depth, exact.depth, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(ert.views, exact.views, atol=1e-10, rtol=1e-8)


def test_early_termination_is_inference_only_and_checked(model, cloud):
    with pytest.raises(ValueError, match="early_termination.*grad"):
        model.render(cloud, _poses(1), early_termination=1e-3)
    with torch.no_grad():
        for bad in (0.0, 1.0, -1e-3):
            with pytest.raises(ValueError, match="early_termination"):
                model.render(cloud, _poses(1), early_termination=bad)
        with pytest.raises(TypeError, match="early_termination"):
            model.render(cloud, _poses(1), early_termination="1e-3")
        with pytest.raises(ValueError, match="termination_round"):
            model.render(cloud, _poses(1), early_termination=1e-3, termination_round=0)


def test_sample_gives_the_queries_of_render(model, cloud):
    poses = _poses(2)
    samples = model.sample(cloud, poses)
    capped = model.sample(cloud, poses, max_samples_per_ray=3)
    with torch.no_grad():
        out = model.render(cloud, poses)
    assert samples.n_rays == poses.shape[0] * 49 and samples.t.shape[0] == out.n_samples > 0
    assert samples.positions.shape == (out.n_samples, 3)
    assert 0 < capped.t.shape[0] < out.n_samples


@pytest.mark.parametrize("fused", [True, False])
def test_rgbd_panorama_depth_of_empty_clouds(model, cloud, fused):
    """The first step: no RGB points, or no features at all: defined depth, never NaN."""
    with torch.no_grad():
        p = model.render_panoramas(
            cloud, CANDS[:1], [0.0], depth_resolution=4, rgb_cloud=RGBPointCloud.empty()
        )
        assert p.depth.shape == (1, 12, 4, 4) and torch.isfinite(p.depth).all()
        empty = FeatureCloud.empty(512)
        p = model.render_panoramas(
            empty, CANDS[:1], [0.0], depth_resolution=4, rgb_cloud=RGBPointCloud.empty()
        )
        assert (p.depth == 0).all() and torch.isfinite(p.views).all()
        out = model.render_rgbd(empty, None, _poses(1), resolution=4, fused=fused)
    assert (out.rgb == 0).all() and (out.depth == 0).all() and (out.opacity == 0).all()
