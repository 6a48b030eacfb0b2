"""composite: forward and backward against the cumulative-sum reference, gradcheck, layouts."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import hnr_taichi as ht
from hnr_taichi import reference


def _packed(n_rays, max_samples, c, dtype=torch.float64, seed=0, empty_every=0):
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_samples + 1, (n_rays,), generator=g)
    if empty_every:
        counts[::empty_every] = 0
    ray_indices = torch.repeat_interleave(torch.arange(n_rays), counts)
    n = int(counts.sum())
    sig = (torch.rand(n, generator=g, dtype=dtype) * 3).requires_grad_()
    val = torch.randn(n, c, generator=g, dtype=dtype).requires_grad_()
    delta = torch.rand(n, generator=g, dtype=dtype) * 0.2 + 0.01
    t = torch.cumsum(delta, 0)
    return sig, val, delta, ray_indices, n_rays, t


def _compare(out, ref, atol):
    for name, a, b in zip(out._fields, out, ref, strict=True):
        if a is None:
            assert b is None
            continue
        torch.testing.assert_close(a, b, rtol=1e-6, atol=atol, msg=name)


def _check_against_reference(sig, val, values, delta, ri, n_rays, t, seed):
    """Forward and backward (random upstream gradients) of ``composite`` on ``values`` (a
    view of the leaf ``val``) against the reference on a contiguous copy."""
    out = ht.composite(sig, values, delta, ri, n_rays, t=t)
    ref = reference.composite(sig, values.contiguous(), delta, ri, n_rays, t=t)
    _compare(out, ref, 1e-12)
    g = torch.Generator().manual_seed(seed)
    ups = [torch.randn(x.shape, generator=g, dtype=x.dtype) for x in out]
    ga = torch.autograd.grad(out, (sig, val), ups)
    gb = torch.autograd.grad(ref, (sig, val), ups)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("c", [1, 3, 16, 40])
def test_forward_backward_match_reference(c):
    sig, val, delta, ri, n_rays, t = _packed(50, 40, c, empty_every=7)
    _check_against_reference(sig, val, val, delta, ri, n_rays, t, seed=9)


def test_float32_close_to_float64_reference():
    sig, val, delta, ri, n_rays, t = _packed(200, 200, 3)
    out = ht.composite(sig.float(), val.float(), delta.float(), ri, n_rays, t=t.float())
    ref = reference.composite(sig, val, delta, ri, n_rays, t=t)
    for a, b in zip(out, ref, strict=True):
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-5)


@pytest.mark.gradcheck
def test_gradcheck_float64():
    sig, val, delta, ri, n_rays, t = _packed(5, 6, 2, seed=3, empty_every=4)

    def f(s, v):
        return tuple(ht.composite(s, v, delta, ri, n_rays, t=t))

    assert torch.autograd.gradcheck(f, (sig, val), eps=1e-6, atol=1e-8)
    assert torch.autograd.gradgradcheck is not None  # first-order op; second order not claimed


@pytest.mark.gradcheck
def test_gradcheck_dense_float64():
    g = torch.Generator().manual_seed(4)
    sig = (torch.rand(3, 5, generator=g, dtype=torch.float64) + 0.1).requires_grad_()
    val = torch.randn(3, 5, 2, generator=g, dtype=torch.float64).requires_grad_()
    delta = torch.full((5,), 0.3, dtype=torch.float64)
    t = torch.linspace(0.1, 1.5, 5, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda s, v: tuple(ht.composite(s, v, delta, t=t)), (sig, val), eps=1e-6, atol=1e-8
    )


def test_parameter_backprop_twice_matches_reference():
    sig, val, delta, ri, n_rays, t = _packed(20, 10, 4, seed=5)
    p_sig = torch.nn.Parameter(sig.detach().clone())
    p_val = torch.nn.Parameter(val.detach().clone())
    for _ in range(2):
        out = ht.composite(p_sig, p_val, delta, ri, n_rays, t=t)
        (out.values.sum() + out.depth.pow(2).sum()).backward()
    r_sig = sig.detach().clone().requires_grad_()
    r_val = val.detach().clone().requires_grad_()
    for _ in range(2):
        ref = reference.composite(r_sig, r_val, delta, ri, n_rays, t=t)
        (ref.values.sum() + ref.depth.pow(2).sum()).backward()
    torch.testing.assert_close(p_sig.grad, r_sig.grad, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(p_val.grad, r_val.grad, rtol=1e-9, atol=1e-12)


def test_dense_equals_packed_and_empty_samples_are_zero_density():
    g = torch.Generator().manual_seed(6)
    n_rays, n_s, c = 8, 12, 3
    sig = torch.rand(n_rays, n_s, generator=g, dtype=torch.float64) * 2
    keep = torch.rand(n_rays, n_s, generator=g) > 0.5
    sig = sig * keep
    val = torch.randn(n_rays, n_s, c, generator=g, dtype=torch.float64)
    delta = torch.full((n_s,), 0.25, dtype=torch.float64)
    t = torch.arange(n_s, dtype=torch.float64) * 0.25
    dense = ht.composite(sig, val, delta, t=t)
    ri, si = keep.nonzero(as_tuple=True)
    packed = ht.composite(sig[ri, si], val[ri, si], delta[si], ri, n_rays, t=t[si])
    torch.testing.assert_close(dense.values, packed.values, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dense.opacity, packed.opacity, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dense.depth, packed.depth, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dense.weights[ri, si], packed.weights, rtol=1e-12, atol=1e-12)
    _compare(dense, reference.composite(sig, val, delta, t=t), 1e-12)


def test_no_depth_without_t_and_empty_inputs():
    sig, val, delta, ri, n_rays, _ = _packed(4, 3, 2)
    assert ht.composite(sig, val, delta, ri, n_rays).depth is None
    e = ht.composite(
        torch.zeros(0), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, dtype=torch.int64), 5
    )
    assert e.values.shape == (5, 3) and (e.values == 0).all() and (e.opacity == 0).all()
    z = ht.composite(
        torch.zeros(0), torch.zeros(0, 2), torch.zeros(0), torch.zeros(0, dtype=torch.int64), 0
    )
    assert z.values.shape == (0, 2)


@given(st.integers(1, 12), st.integers(0, 30), st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_weight_properties(n_rays, max_samples, c, seed):
    sig, val, delta, ri, n_rays, t = _packed(n_rays, max_samples, c, seed=seed)
    out = ht.composite(sig, val, delta, ri, n_rays, t=t)
    w = out.weights.detach()
    assert (w >= 0).all()
    per_ray = torch.zeros(n_rays, dtype=w.dtype).index_add(0, ri, w)
    assert (per_ray <= 1 + 1e-12).all()
    torch.testing.assert_close(per_ray, out.opacity.detach(), rtol=0, atol=1e-12)
    trans = out.transmittance.detach()
    same = ri[1:] == ri[:-1]
    assert (trans[1:][same] <= trans[:-1][same]).all()  # non-increasing within a ray
    assert ((trans > 0) & (trans <= 1)).all()


@pytest.mark.gradcheck
def test_gradcheck_float64_wide_values():
    """From 32 channels the values take the CSR-product path: gradients to sigma chain
    through the weights."""
    sig, val, delta, ri, n_rays, t = _packed(5, 6, 33, seed=6, empty_every=4)

    def f(s, v):
        return tuple(ht.composite(s, v, delta, ri, n_rays, t=t))

    assert torch.autograd.gradcheck(f, (sig, val), eps=1e-6, atol=1e-8)


def test_wide_strided_values_match_reference():
    """A column slice of a wider tensor (as an MLP head's output) composites like a copy."""
    sig, val, delta, ri, n_rays, t = _packed(30, 20, 65, seed=7, empty_every=5)
    sliced = val[:, :64]
    assert not sliced.is_contiguous()
    _check_against_reference(sig, val, sliced, delta, ri, n_rays, t, seed=2)
