"""Relative neighbour encoding: rotation invariance, missing neighbours, fused == explicit."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from hnr_taichi.model import NeighborEncoder, gather_neighbors, ray_headings, relative_encoding
from hnr_taichi.model.fused import fused_input_layer, fused_tables


def _rot(phi: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(phi), math.sin(phi)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def _scene(seed: int, n: int = 20, k: int = 4):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    nb = p[:, None] + 0.5 * torch.randn(n, k, 3, generator=g, dtype=torch.float64)
    yaw = torch.rand(n, k, generator=g, dtype=torch.float64) * 6.28
    size = torch.rand(n, k, generator=g, dtype=torch.float64)
    return p, d, nb, yaw, size


@given(phi=st.floats(-math.pi, math.pi), seed=st.integers(0, 1000))
def test_relative_encoding_is_rotation_invariant(phi, seed):
    p, d, nb, yaw, size = _scene(seed)
    rot = _rot(phi)
    base = relative_encoding(p, ray_headings(d), nb, yaw, size)
    turned = relative_encoding(p @ rot.T, ray_headings(d @ rot.T), nb @ rot.T, yaw + phi, size)
    torch.testing.assert_close(turned, base, atol=1e-10, rtol=0)


def test_relative_encoding_matches_the_paper_formula():
    p = torch.zeros(1, 3, dtype=torch.float64)
    d = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)  # heading +90 deg
    nb = torch.tensor([[[0.0, 2.0, 0.5]]], dtype=torch.float64)  # 2 m straight ahead
    enc = relative_encoding(p, ray_headings(d), nb, torch.tensor([[math.pi]]).double(), None)
    # ahead along the ray is +x in the ray frame; relative yaw = pi - pi/2 = pi/2
    torch.testing.assert_close(enc[0, 0], torch.tensor([2.0, 0.0, 0.5, 1.0, 0.0]).double())


def test_rotating_only_the_scene_changes_the_encoding():
    p, d, nb, yaw, size = _scene(3)
    rot = _rot(0.7)
    base = relative_encoding(p, ray_headings(d), nb, yaw, size)
    scene_only = relative_encoding(p @ rot.T, ray_headings(d), nb @ rot.T, yaw + 0.7, size)
    assert (scene_only - base).abs().max() > 0.1


def test_missing_neighbours_get_the_missing_embedding_and_no_nan():
    enc = NeighborEncoder(16)
    feats = torch.randn(0, 16)
    idx = torch.full((5, 4), -1)
    g, valid = gather_neighbors(feats, idx)  # empty cloud
    assert g.shape == (5, 4, 16) and not valid.any()
    out = enc(g, torch.zeros(5, 4, 6), valid)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, enc.missing.detach().expand(5, 4, 16))


@pytest.mark.parametrize("use_pos", [True, False])
def test_fused_input_layer_equals_explicit_forward_and_backward(use_pos):
    torch.manual_seed(0)
    d, k, width, n = 32, 4, 24, 50
    enc = NeighborEncoder(d, use_pos_embedding=use_pos).double()
    with torch.no_grad():  # non-trivial LayerNorm affine
        enc.norm.weight.uniform_(0.5, 1.5)
        enc.norm.bias.normal_()
    lin = torch.nn.Linear(k * d, width).double()
    feats = torch.randn(30, d, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(-1, 30, (n, k))
    rel = torch.randn(n, k, 6, dtype=torch.float64)
    g, valid = gather_neighbors(feats, idx)
    explicit = lin(enc(g, rel, valid).reshape(n, -1))
    fused = fused_input_layer(fused_tables(enc, lin, feats, k), lin, idx, rel)
    torch.testing.assert_close(fused, explicit, atol=1e-10, rtol=1e-10)
    w = torch.randn(n, width, dtype=torch.float64)
    params = [feats, lin.weight, lin.bias, enc.missing]
    if use_pos:
        params += [enc.linear.weight, enc.linear.bias, enc.norm.weight, enc.norm.bias]
    ge = torch.autograd.grad((explicit * w).sum(), params)
    gf = torch.autograd.grad((fused * w).sum(), params)
    for a, b in zip(gf, ge, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)
