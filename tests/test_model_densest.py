"""Densest-sample selection (``HNRConfig.densest_per_ray``): which samples it keeps, and that
rendering with it is exact when it keeps everything and differentiable when it does not."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hnr_taichi import geometry
from hnr_taichi.model import HNR, HNRConfig, candidate_poses, random_feature_cloud
from hnr_taichi.model.render import density_proxy, select_densest
from hnr_taichi.ops import Neighbors, RaySamples


def _samples(counts: list[int], k: int, seed: int) -> tuple[RaySamples, Neighbors]:
    g = torch.Generator().manual_seed(seed)
    ray = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts, dtype=torch.long))
    n = int(ray.numel())
    t = torch.cat([torch.sort(torch.rand(c, generator=g) * 10).values for c in counts])
    dist = torch.sort(torch.rand(n, k, generator=g), dim=1).values
    found = torch.randint(0, k + 1, (n,), generator=g)
    valid = torch.arange(k)[None] < found[:, None]
    dist = torch.where(valid, dist, torch.full_like(dist, float("inf")))
    idx = torch.where(valid, torch.randint(0, 50, (n, k), generator=g), torch.full((n, k), -1))
    samples = RaySamples(ray, t, torch.full((n,), 0.1), torch.rand(n, 3, generator=g), len(counts))
    return samples, Neighbors(idx, dist, found)


def test_density_proxy_is_one_over_the_distance_sum():
    nb = Neighbors(
        torch.tensor([[3, 4], [5, -1], [-1, -1]]),
        torch.tensor([[0.5, 1.5], [0.25, float("inf")], [float("inf"), float("inf")]]),
        torch.tensor([2, 1, 0]),
    )
    torch.testing.assert_close(density_proxy(nb), torch.tensor([0.5, 4.0, 0.0]))


@settings(max_examples=40, deadline=None)
@given(
    counts=st.lists(st.integers(0, 12), min_size=1, max_size=6),
    keep=st.integers(1, 8),
    seed=st.integers(0, 10_000),
)
def test_keeps_the_densest_samples_of_each_ray_in_order(counts, keep, seed):
    samples, nb = _samples(counts, 4, seed)
    kept, kept_nb = select_densest(samples, nb, keep)
    proxy = density_proxy(nb)
    assert kept.n_rays == samples.n_rays
    assert bool((kept.ray_indices[1:] >= kept.ray_indices[:-1]).all())  # packed order holds
    for r, c in enumerate(counts):
        mine = samples.ray_indices == r
        chosen = kept.ray_indices == r
        assert int(chosen.sum()) == min(c, keep)
        if int(chosen.sum()) == 0:
            continue
        t_kept = kept.t[chosen]
        assert bool((t_kept[1:] > t_kept[:-1]).all())  # still ordered along the ray
        # every dropped sample of the ray is at most as dense as every kept one
        kept_mask = mine & torch.isin(samples.t, t_kept)
        dropped = mine & ~kept_mask
        if dropped.any():
            assert float(proxy[dropped].max()) <= float(proxy[kept_mask].min())
    # the neighbours travel with their samples
    pick = torch.isin(samples.t, kept.t)
    assert torch.equal(kept_nb.idx, nb.idx[pick]) and torch.equal(kept_nb.counts, nb.counts[pick])


def test_bad_keep_is_named():
    samples, nb = _samples([3], 2, 0)
    with pytest.raises(ValueError, match="keep"):
        select_densest(samples, nb, 0)
    with pytest.raises(ValueError, match="densest_per_ray"):
        HNRConfig.small(densest_per_ray=0)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = HNR(HNRConfig.small(n_samples=48, dropout=0.0)).eval()
    cloud = random_feature_cloud(600, size=(8.0, 8.0, 3.0), n_boxes=4, seed=1)
    poses = candidate_poses([[1.0, 1.2, 0.0], [5.0, 3.0, 0.0]], n_views=3)
    return model, cloud, poses


def test_keeping_every_sample_is_the_exact_render(setup):
    model, cloud, poses = setup
    with torch.no_grad():
        exact = model.render(cloud, poses)
        model.cfg = dataclasses.replace(model.cfg, densest_per_ray=model.cfg.n_samples)
        try:
            same = model.render(cloud, poses)
            rgbd_same = model.render_rgbd(cloud, None, poses, resolution=4)
        finally:
            model.cfg = dataclasses.replace(model.cfg, densest_per_ray=None)
        rgbd_exact = model.render_rgbd(cloud, None, poses, resolution=4)
    assert same.n_samples == exact.n_samples
    torch.testing.assert_close(same.views, exact.views, rtol=0, atol=0)
    torch.testing.assert_close(rgbd_same.depth, rgbd_exact.depth, rtol=0, atol=0)


def test_few_samples_render_with_gradients(setup):
    model, cloud, poses = setup
    capped = HNR(dataclasses.replace(model.cfg, densest_per_ray=4)).train()
    capped.load_state_dict(model.state_dict())
    out = capped.render(cloud, poses)
    n_rays = poses.shape[0] * capped.cfg.grid_size**2
    assert 0 < out.n_samples <= 4 * n_rays
    out.views.sum().backward()
    grads = [p.grad for p in capped.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    with pytest.raises(ValueError, match="early_termination"), torch.no_grad():
        capped.eval().render(cloud, poses, early_termination=0.01)


def test_kept_samples_lie_nearer_the_features_than_a_cap_on_the_first(setup):
    model, cloud, poses = setup
    pc = model.prepare(cloud)
    origins, dirs = geometry.camera_rays(poses, 7, 7, model.cfg.hfov_deg, normalize=True)
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    from hnr_taichi.model.render import _sample

    cfg = model.cfg
    first, nb_first, _ = _sample(pc, origins, dirs, cfg, 4, None)
    dense, nb_dense, _ = _sample(
        pc, origins, dirs, dataclasses.replace(cfg, densest_per_ray=4), None, None
    )
    assert dense.t.shape[0] == first.t.shape[0]  # the same number of samples per ray
    assert float(density_proxy(nb_dense).mean()) > float(density_proxy(nb_first).mean())
