"""sample_rays against the brute-force reference, and its invariants."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import hnr_taichi as ht
from hnr_taichi import reference, workloads


def _assert_same(s, r):
    assert s.n_rays == r.n_rays
    for a, b in zip(s[:4], r[:4], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.fixture(scope="module")
def indoor():
    return workloads.indoor_cloud(8000, seed=5)


@pytest.mark.parametrize("max_per_ray", [None, 8])
def test_panorama_matches_reference(indoor, max_per_ray):
    o, d = workloads.panorama_rays(n_views=4, grid=7)
    grid = ht.build_hash_grid(indoor, 1.0)
    s = ht.sample_rays(grid, o, d, 0.0, 10.0, 64, 1.0, max_per_ray=max_per_ray)
    _assert_same(s, reference.sample_rays(indoor, o, d, 0.0, 10.0, 64, 1.0, max_per_ray))
    kept = torch.bincount(s.ray_indices, minlength=s.n_rays)
    assert 0 < s.t.numel() < s.n_rays * 64  # sparse: some samples kept, some culled
    if max_per_ray is not None:
        assert kept.max() <= max_per_ray


def test_single_ray_and_ragged_rays(indoor):
    grid = ht.build_hash_grid(indoor, 0.5)
    o = torch.tensor([[2.5, 2.5, 1.25], [2.5, 2.5, 1.25], [-50.0, -50.0, 1.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    for n in (1, 3):
        s = ht.sample_rays(grid, o[:n], d[:n], 0.5, 6.0, 40, 0.5)
        _assert_same(s, reference.sample_rays(indoor, o[:n], d[:n], 0.5, 6.0, 40, 0.5))
    counts = torch.bincount(s.ray_indices, minlength=3)
    assert counts[2] == 0 and counts[0] != counts[1]  # ragged, one ray empty


def test_positions_on_rays_and_direction_normalised(indoor):
    grid = ht.build_hash_grid(indoor, 1.0)
    o, d = workloads.panorama_rays(n_views=2, grid=3)
    s1 = ht.sample_rays(grid, o, d, 0.0, 8.0, 50, 1.0)
    s2 = ht.sample_rays(grid, o, d * 3.0, 0.0, 8.0, 50, 1.0)
    torch.testing.assert_close(s1.t, s2.t)
    expect = o[s1.ray_indices] + s1.t[:, None] * d[s1.ray_indices]
    torch.testing.assert_close(s1.positions, expect, rtol=0, atol=1e-5)
    torch.testing.assert_close(s1.delta, torch.full_like(s1.t, 8.0 / 50))


def test_empty_cloud_keeps_nothing():
    grid = ht.build_hash_grid(torch.zeros(0, 3), 1.0)
    o, d = workloads.panorama_rays(n_views=1, grid=2)
    s = ht.sample_rays(grid, o, d, 0.0, 10.0, 16, 1.0)
    assert s.t.numel() == 0 and s.positions.shape == (0, 3) and s.n_rays == 4


def test_no_rays():
    grid = ht.build_hash_grid(torch.rand(10, 3), 1.0)
    s = ht.sample_rays(grid, torch.zeros(0, 3), torch.zeros(0, 3), 0.0, 1.0, 4, 1.0)
    assert s.n_rays == 0 and s.t.numel() == 0


f = st.floats(-2.0, 2.0, allow_nan=False, width=32)


@given(
    st.lists(st.tuples(f, f, f), min_size=1, max_size=40),
    st.lists(st.tuples(f, f, f, f, f, f), min_size=1, max_size=6),
    st.floats(0.0, 1.0),
    st.floats(0.1, 4.0),
    st.integers(1, 24),
    st.floats(0.05, 1.0),
    st.one_of(st.none(), st.integers(1, 5)),
)
def test_sampling_properties(points, rays, near, span, n_samples, radius, cap):
    pts = torch.tensor(points, dtype=torch.float32)
    r = torch.tensor(rays, dtype=torch.float32)
    o, d = r[:, :3], r[:, 3:]
    d = torch.where(d.norm(dim=1, keepdim=True) > 1e-3, d, torch.ones_like(d))
    far = near + span
    s = ht.sample_rays(ht.build_hash_grid(pts, 0.4), o, d, near, far, n_samples, radius, cap)
    _assert_same(s, reference.sample_rays(pts, o, d, near, far, n_samples, radius, cap))
    # packed: ray indices non-decreasing, t strictly increasing within a ray, inside the range
    if s.t.numel() > 1:
        assert (s.ray_indices[1:] >= s.ray_indices[:-1]).all()
        same = s.ray_indices[1:] == s.ray_indices[:-1]
        assert (s.t[1:][same] > s.t[:-1][same]).all()
    assert ((s.t >= near) & (s.t <= far)).all()
    # every kept sample has a point within the radius
    if s.t.numel() > 0:
        dist = torch.cdist(s.positions.double(), pts.double()).min(1).values
        assert (dist <= radius * (1 + 1e-5) + 1e-6).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cap", [1, 3, 64])
def test_first_within_is_any_within_up_to_the_cap(indoor, dtype, cap):
    """The capped pass (each ray stops at its cap-th hit) keeps exactly the first ``cap`` of
    what the uncapped test keeps."""
    from hnr_taichi.ops.neighbors import any_within, first_within

    pts = indoor.to(dtype)
    grid = ht.build_hash_grid(pts, 1.0)
    g = torch.Generator().manual_seed(1)
    lo, hi = pts.min(0).values, pts.max(0).values
    samples = lo + (hi - lo) * torch.rand(50, 40, 3, generator=g, dtype=dtype)
    full = any_within(grid, samples.reshape(-1, 3), 0.3).reshape(50, 40)
    want = full & (torch.cumsum(full, 1) <= cap)
    got = first_within(grid, samples, 0.3, cap)
    assert got.dtype == torch.bool and torch.equal(got, want)
    assert 0 < int(full.sum()) < full.numel()
    with pytest.raises(ValueError, match="cap"):
        first_within(grid, samples, 0.3, 0)
    with pytest.raises(ValueError, match="samples"):
        first_within(grid, samples.reshape(-1, 3), 0.3, 2)
