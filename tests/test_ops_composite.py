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
    # a first-order op (backward once_differentiable): with create_graph=True the gradients
    # are still right, but differentiating them again raises instead of returning zeros
    out = ht.composite(sig, val, delta, ri, n_rays, t=t)
    grads = torch.autograd.grad(
        out.values.pow(2).sum() + out.depth.sum(), (sig, val), create_graph=True
    )
    ref = reference.composite(sig, val, delta, ri, n_rays, t=t)
    expected = torch.autograd.grad(ref.values.pow(2).sum() + ref.depth.sum(), (sig, val))
    for a, b in zip(grads, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    for g in grads:
        assert g.requires_grad  # a graph that ends in the once_differentiable error
        with pytest.raises(RuntimeError, match="differentiate twice"):
            g.sum().backward()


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


# --------------------------------------------------------------- issue 15: the new code paths

_OUTPUTS = ("values", "weights", "transmittance", "opacity", "depth")


def _grads_on(fn, sig, val, delta, ri, n_rays, t, used, ups):
    """Gradients w.r.t. (sigmas, values) of a loss over only the ``used`` outputs (the
    others get no upstream gradient: autograd passes None for them); zeros where unused."""
    s = sig.detach().clone().requires_grad_(sig.requires_grad)
    v = val.detach().clone().requires_grad_(val.requires_grad)
    out = fn(s, v, delta, ri, n_rays, t=t)
    loss = sum((getattr(out, k) * ups[k]).sum() for k in used)
    inputs = [x for x in (s, v) if x.requires_grad]
    if loss.requires_grad:
        got = torch.autograd.grad(loss, inputs, allow_unused=True)
    else:  # the used outputs do not depend on the inputs that require grad
        got = [None] * len(inputs)
    grads = dict(zip([id(x) for x in inputs], got, strict=True))
    return [
        None
        if not x.requires_grad
        else torch.zeros_like(x)
        if grads[id(x)] is None
        else grads[id(x)]
        for x in (s, v)
    ]


def _upstream(sig, val, n_rays, seed):
    g = torch.Generator().manual_seed(seed)
    n, c = val.shape
    shapes = {"values": (n_rays, c), "weights": (n,), "transmittance": (n,)}
    shapes |= {"opacity": (n_rays,), "depth": (n_rays,)}
    return {k: torch.randn(s, generator=g, dtype=sig.dtype) for k, s in shapes.items()}


@pytest.mark.parametrize(
    "used",
    [
        ("values",),
        ("weights",),
        ("transmittance",),
        ("opacity",),
        ("depth",),
        ("weights", "transmittance"),
        ("values", "depth"),
        ("opacity", "transmittance"),
        _OUTPUTS,
    ],
)
@pytest.mark.parametrize("c", [3, 12, 40])
def test_backward_with_some_outputs_used_matches_reference(used, c):
    """Only the used outputs get upstream gradients (None for the others): every subset
    gives the reference's gradients (the kernel variant reads only the present ones)."""
    sig, val, delta, ri, n_rays, t = _packed(30, 25, c, seed=11, empty_every=6)
    ups = _upstream(sig, val, n_rays, seed=12)
    ga = _grads_on(ht.composite, sig, val, delta, ri, n_rays, t, used, ups)
    gb = _grads_on(reference.composite, sig, val, delta, ri, n_rays, t, used, ups)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("which", ["sigmas", "values"])
@pytest.mark.parametrize("c", [2, 11])
def test_backward_when_only_one_input_requires_grad(which, c):
    sig, val, delta, ri, n_rays, t = _packed(20, 30, c, seed=13, empty_every=3)
    sig.requires_grad_(which == "sigmas")
    val.requires_grad_(which == "values")
    ups = _upstream(sig, val, n_rays, seed=14)
    for used in (_OUTPUTS, ("values",), ("opacity", "depth")):
        ga = _grads_on(ht.composite, sig, val, delta, ri, n_rays, t, used, ups)
        gb = _grads_on(reference.composite, sig, val, delta, ri, n_rays, t, used, ups)
        for a, b in zip(ga, gb, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


def test_unused_values_gradient_is_none_and_unused_infinite_values_stay_out():
    """With no gradient for out.values the backward neither writes d_values nor reads the
    values: inf values (unused) leave the sigma gradient finite, as in the reference."""
    sig, val, delta, ri, n_rays, t = _packed(10, 12, 3, seed=15)
    val = val.detach().clone()
    val[::5, 1] = torch.inf
    val.requires_grad_()
    out = ht.composite(sig, val, delta, ri, n_rays, t=t)
    d_sig, d_val = torch.autograd.grad(
        out.opacity.sum() + out.depth.sum(), (sig, val), allow_unused=True
    )
    assert d_val is None
    ref = reference.composite(sig, val, delta, ri, n_rays, t=t)
    (r_sig,) = torch.autograd.grad(ref.opacity.sum() + ref.depth.sum(), (sig,))
    assert torch.isfinite(d_sig).all()
    torch.testing.assert_close(d_sig, r_sig, rtol=1e-9, atol=1e-11)


@pytest.mark.gradcheck
@pytest.mark.parametrize(
    "used", [("weights",), ("transmittance", "opacity"), ("values", "depth"), ("depth",)]
)
def test_gradcheck_float64_output_subsets(used):
    sig, val, delta, ri, n_rays, t = _packed(5, 6, 2, seed=16, empty_every=4)

    def f(s, v):
        out = ht.composite(s, v, delta, ri, n_rays, t=t)
        return tuple(getattr(out, k) for k in used)

    assert torch.autograd.gradcheck(f, (sig, val), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_int32_and_int64_ray_indices_give_identical_results(dtype):
    sig, val, delta, ri, n_rays, t = _packed(40, 30, 3, dtype=dtype, seed=17, empty_every=4)
    ups = _upstream(sig, val, n_rays, seed=18)
    res = []
    for idx in (ri.to(torch.int64), ri.to(torch.int32)):
        out = ht.composite(sig, val, delta, idx, n_rays, t=t)
        loss = sum((getattr(out, k) * ups[k]).sum() for k in _OUTPUTS)
        res.append([x.detach() for x in out] + list(torch.autograd.grad(loss, (sig, val))))
    for a, b in zip(*res, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize(
    "counts",
    [
        [0, 0, 700, 0, 3, 1, 0],  # a ray longer than the kernel's 256-sample chunks
        [256] * 9,  # equal lengths: the uniform guess is each range exactly
        [1] * 50 + [0] * 50,  # all samples in the first half of the rays
        [0] * 50 + [2] * 50,  # all in the second half
        [0] * 31 + [97],  # only the last ray has samples
        [97] + [0] * 31,  # only the first
    ],
)
def test_ray_ranges_found_in_kernel_match_reference(counts):
    """The kernel finds each ray's range by a search from the uniform split's guess: ragged,
    equal and lopsided lengths, leading and trailing empty rays, long rays."""
    g = torch.Generator().manual_seed(sum(counts))
    counts = torch.tensor(counts)
    n_rays = len(counts)
    ri = torch.repeat_interleave(torch.arange(n_rays), counts)
    n = int(counts.sum())
    sig = (torch.rand(n, generator=g, dtype=torch.float64) * 0.05).requires_grad_()
    val = torch.randn(n, 2, generator=g, dtype=torch.float64).requires_grad_()
    delta = torch.rand(n, generator=g, dtype=torch.float64) * 0.2 + 0.01
    _check_against_reference(sig, val, val, delta, ri, n_rays, torch.cumsum(delta, 0), seed=19)


@pytest.mark.parametrize(
    ("ray_indices", "n_rays", "match"),
    [
        ([0, 0, 2, 1, 1], 3, "non-decreasing"),
        ([1, 1, 0, 0], 2, "non-decreasing"),
        ([0, 1, 0, 1], 2, "non-decreasing"),
        ([0, 0, 1, 1, 0], 2, "non-decreasing"),
        ([0, 0, 3], 3, r"values in \[0, n_rays = 3\), got range \[0, 3\]"),
        ([-1, 0, 1], 3, r"got range \[-1, 1\]"),
        ([0, 0, 1], 0, r"values in \[0, n_rays = 0\)"),
        ([5, 5, 5], 3, r"got range \[5, 5\]"),
    ],
)
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
def test_ray_index_errors_found_in_kernel(ray_indices, n_rays, match, index_dtype):
    ri = torch.tensor(ray_indices, dtype=index_dtype)
    n = len(ray_indices)
    with pytest.raises(ValueError, match=match):
        ht.composite(torch.rand(n), torch.rand(n, 3), torch.full((n,), 0.1), ri, n_rays)


def test_valid_trailing_empty_rays_and_sigma_errors_after_ray_checks():
    ri = torch.tensor([0, 0, 0])
    out = ht.composite(torch.rand(3), torch.rand(3, 2), torch.full((3,), 0.1), ri, 4)
    assert (out.values[1:] == 0).all() and (out.opacity[1:] == 0).all()
    with pytest.raises(ValueError, match="ray_indices"):  # checked before sigmas, as before
        ht.composite(-torch.rand(3), torch.rand(3, 2), torch.full((3,), 0.1), ri.flip(0) + 1, 1)
    with pytest.raises(ValueError, match="deltas: expected finite"):
        ht.composite(torch.rand(3), torch.rand(3, 2), torch.tensor([0.1, torch.inf, 0.1]), ri, 4)


@pytest.mark.parametrize("c", [0, 1, 9])
def test_dense_channel_counts_match_reference(c):
    g = torch.Generator().manual_seed(20 + c)
    sig = (torch.rand(6, 300, generator=g, dtype=torch.float64) * 0.02).requires_grad_()
    val = torch.randn(6, 300, c, generator=g, dtype=torch.float64).requires_grad_()
    delta = torch.full((300,), 0.3, dtype=torch.float64)
    t = torch.linspace(0.1, 90.0, 300, dtype=torch.float64)
    out = ht.composite(sig, val, delta, t=t)
    ref = reference.composite(sig, val, delta, t=t)
    _compare(out, ref, 1e-12)
    ups = [torch.randn(x.shape, generator=g, dtype=x.dtype) for x in out]
    inputs = (sig, val) if c else (sig,)
    ga = torch.autograd.grad(out, inputs, ups)
    gb = torch.autograd.grad(ref, inputs, ups)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


def test_outputs_can_be_modified_in_place():
    """Every output is its own tensor (no views of one buffer): in-place edits of the
    per-ray results, as a background blend does, work under autograd."""
    sig, val, delta, ri, n_rays, t = _packed(8, 6, 3, seed=21)
    out = ht.composite(sig, val, delta, ri, n_rays, t=t)
    ref = reference.composite(sig, val, delta, ri, n_rays, t=t)
    for o in (out, ref):
        o.values.add_(1.0 - o.opacity[:, None])
        o.depth.mul_(2.0)
    ga = torch.autograd.grad(out.values.sum() + out.depth.sum(), (sig, val))
    gb = torch.autograd.grad(ref.values.sum() + ref.depth.sum(), (sig, val))
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
