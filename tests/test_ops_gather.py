"""gather_relative (neighbours with their geometry in the query's heading frame) against its
torch twin: forward in both dtypes, gradients, invariants and bad input."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import hnr_taichi as ht
from hnr_taichi import reference, workloads
from hnr_taichi.ops import gather_relative


def _case(n_points=500, n_queries=300, k=16, c=3, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    points = (torch.rand(n_points, 3, generator=g) * 4.0).to(dtype)
    values = torch.rand(n_points, c, generator=g).to(dtype)
    queries = (torch.rand(n_queries, 3, generator=g) * 4.0).to(dtype)
    headings = ((torch.rand(n_queries, generator=g) * 2 - 1) * math.pi).to(dtype)
    grid = ht.build_hash_grid(points, 0.3)
    idx = ht.radius_knn(grid, queries, k, 0.3).idx
    return points, values, idx, queries, headings


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("c", [0, 3, 7])
def test_matches_the_twin(dtype, c):
    points, values, idx, queries, headings = _case(c=c, dtype=dtype)
    assert (idx < 0).any() and (idx >= 0).any()  # some neighbours missing, some found
    with torch.no_grad():
        out = gather_relative(points, values, idx, queries, headings, 5.0)
    want = reference.gather_relative(points, values, idx, queries, headings, 5.0)
    assert out.shape == (queries.shape[0], idx.shape[1], c + 4) and out.dtype == dtype
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    torch.testing.assert_close(out, want, atol=tol, rtol=tol)
    missing = idx < 0
    assert bool((out[missing] == 0).all()) and bool((out[~missing][:, -1] == 1).all())


def test_the_rgb_inputs_of_the_indoor_workload():
    """The RGB-D branch's shape of call: 16 neighbours within 0.2 m among surface points."""
    pts = workloads.indoor_cloud(20000, seed=3)
    colours = torch.rand(pts.shape[0], 3, generator=torch.Generator().manual_seed(1))
    o, d = workloads.panorama_rays(n_views=2, grid=7)
    t = ht.ops.sample_times(0.0, 10.0, 24, dtype=torch.float32, device=torch.device("cpu"))
    queries = (o[:, None] + t[None, :, None] * d[:, None]).reshape(-1, 3)
    headings = torch.atan2(d[:, 1], d[:, 0]).repeat_interleave(24)
    idx = ht.radius_knn(ht.build_hash_grid(pts, 0.2), queries, 16, 0.2).idx
    assert (idx >= 0).sum() > 100
    out = gather_relative(pts, colours, idx, queries, headings, 1 / 0.2)
    want = reference.gather_relative(pts, colours, idx, queries, headings, 1 / 0.2)
    torch.testing.assert_close(out, want, atol=1e-6, rtol=1e-6)
    assert float(out[..., 3:6].abs().max()) <= 1.0 + 1e-5  # within the radius, scaled by 1 / R


def test_gradients_in_float64():
    points, values, idx, queries, headings = _case(60, 20, 4, 2, seed=1, dtype=torch.float64)
    args = [x.clone().requires_grad_(True) for x in (points, values, queries, headings)]

    def f(p, v, q, h):
        return gather_relative(p, v, idx, q, h, 2.5)

    assert torch.autograd.gradcheck(f, args)
    out = f(*args)
    assert out.requires_grad
    # the graph's forward equals the kernel's
    with torch.no_grad():
        torch.testing.assert_close(out.detach(), f(*args), atol=1e-13, rtol=1e-13)


@given(angle=st.floats(-math.pi, math.pi), seed=st.integers(0, 1000))
def test_rotating_scene_and_headings_together_changes_nothing(angle, seed):
    points, values, idx, queries, headings = _case(200, 50, 8, 3, seed=seed, dtype=torch.float64)
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    a = gather_relative(points, values, idx, queries, headings, 3.0)
    b = gather_relative(points @ rot.T, values, idx, queries @ rot.T, headings + angle, 3.0)
    torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


def test_empty_inputs():
    points, values, idx, queries, headings = _case()
    none = torch.full((5, 4), -1, dtype=torch.int64)
    out = gather_relative(points[:0], values[:0], none, queries[:5], headings[:5])
    assert out.shape == (5, 4, 7) and bool((out == 0).all())
    out = gather_relative(points, values, idx[:0], queries[:0], headings[:0])
    assert out.shape == (0, idx.shape[1], 7)
    out = gather_relative(points, values, idx[:, :0], queries, headings)
    assert out.shape == (queries.shape[0], 0, 7)


def test_bad_input_names_the_argument():
    points, values, idx, queries, headings = _case()
    with pytest.raises(ValueError, match=r"idx: expected indices in \[-1, 500\)"):
        gather_relative(points, values, idx.clamp(max=499) + 1, queries, headings)
    with pytest.raises(ValueError, match="idx: expected indices"):
        gather_relative(points, values, idx.clamp(min=-2) - 1, queries, headings)
    with pytest.raises(TypeError, match="idx: expected dtype int64"):
        gather_relative(points, values, idx.int(), queries, headings)
    with pytest.raises(ValueError, match="values: expected shape"):
        gather_relative(points, values[:-1], idx, queries, headings)
    with pytest.raises(ValueError, match="queries: expected shape"):
        gather_relative(points, values, idx, queries[:-1], headings)
    with pytest.raises(ValueError, match="headings: expected shape"):
        gather_relative(points, values, idx, queries, headings[:-1])
    with pytest.raises(TypeError, match="values: expected dtype torch.float32"):
        gather_relative(points, values.double(), idx, queries, headings)
    bad = queries.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="queries: expected finite"):
        gather_relative(points, values, idx, bad, headings)
    with pytest.raises(ValueError, match="scale"):
        gather_relative(points, values, idx, queries, headings, float("inf"))
