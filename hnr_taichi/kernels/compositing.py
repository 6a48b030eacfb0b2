"""Volume-rendering compositing kernels and their autograd bridge (private).

Per ray r with samples i = s0 .. s1 - 1 (packed, contiguous):
    T_i = exp(-sum_{j<i} sigma_j delta_j),  w_i = T_i (1 - exp(-sigma_i delta_i)),
    value_r = sum_i w_i v_i,  opacity_r = sum_i w_i,  depth_r = sum_i w_i t_i.
Backward (one thread per ray, reverse loop with running suffix sums), with
g_i = dL/dw_i + v_i . dL/dvalue_r + t_i dL/ddepth_r + dL/dopacity_r:
    dL/dsigma_i = delta_i ((T_i - w_i) g_i - sum_{j>i} w_j g_j - sum_{j>i} T_j dL/dT_j)
    dL/dv_i = w_i dL/dvalue_r

How the kernels stay fast (issue 15; 1M samples of 4096 rays, one thread: forward 6.5-7 ms,
backward 7-8 ms, against 12 and 16 ms for the landed kernels):
- The forward takes the samples' ray indices and finds each ray's range itself (a galloping
  search from the range a uniform split would give: two reads when the rays have equal
  lengths; no torch pre-pass), and proves the packing while it reads the samples.
- The exps ``exp(-sigma_i delta_i)`` are computed before the kernel by torch's vectorised
  exp, straight into the transmittance buffer (libm's scalar expf, called per sample in the
  kernel, took about 40 % of the forward, and inside the scan it made the running sums
  spill on every sample); they may differ from libm's in the last place.
- Per chunk of 256 samples of a ray: a load-only check loop (LLVM vectorises it; one error
  flag per ray, one atomic only when a check failed), then the scan with its loads before
  its stores (every store makes the following ndarray loads reload their addresses).
- autograd passes None for outputs that get no gradient (``set_materialize_grads(False)``);
  the backward kernel is compiled per set of present upstream gradients and of needed input
  gradients, and reads and writes only those. The present per-ray gradients travel as one
  buffer, the per-sample ones as another; the error flags and the ray offsets share one
  int32 buffer (each tensor argument costs a launch about 20 us).
- Values with at most 8 channels are passed flattened (``[n * c]``), with the channel loops
  unrolled: no shape loads or index multiplies per sample.
"""

import functools
import warnings

import taichi as ti
import torch
from torch.autograd.function import once_differentiable

from ._runtime import ensure_init

_TI_DTYPES = {torch.float32: ti.f32, torch.float64: ti.f64}
_TI_INDEX = {torch.int32: ti.i32, torch.int64: ti.i64}
_MAX_STATIC_CHANNELS = 8  # channel loops up to this size are unrolled
_CHUNK = 256  # samples per check pass: the checks' and the scan's reads stay in L1

# error bits written by the forward kernel to ints[0]
_ERR_SIGMA, _ERR_DELTA, _ERR_RAYS = 1, 2, 4


@ti.func
def _ray_start(ri: ti.template(), target: ti.i64, n: ti.i64, n_r: ti.i64) -> ti.i64:
    """First index i with ri[i] >= target (ri sorted), searched from target * n / n_r.

    A deterministic function of ``target``: the end of ray r and the start of ray r + 1 are
    the same number whatever ri holds, so the ranges tile [start(0), start(n_r)).
    """
    g = target * n // n_r
    lo = ti.cast(-1, ti.i64)
    hi = n
    down = 1
    if g < n:
        if ri[g] < target:
            down = 0
    step = ti.cast(1, ti.i64)
    if down == 1:  # ri[g] >= target (or g == n): gallop down to a sample below target
        hi = g
        lo = g - 1
        while lo >= 0:
            if ri[lo] < target:
                break
            hi = lo
            lo = hi - step
            step *= 2
        lo = ti.max(lo, -1)
    else:  # ri[g] < target: gallop up to a sample at or above target
        lo = g
        hi = g + 1
        while hi < n:
            if ri[hi] >= target:
                break
            lo = hi
            hi = lo + step
            step *= 2
        hi = ti.min(hi, n)
    while hi - lo > 1:  # ri[lo] < target <= ri[hi], with ri[-1] = -inf and ri[n] = +inf
        mid = lo + (hi - lo) // 2
        if ri[mid] >= target:
            hi = mid
        else:
            lo = mid
    return hi


@functools.cache
def _fwd_kernel(dtype: torch.dtype, n_static: int, index_dtype: torch.dtype | None, has_t: bool):
    """Forward kernel factory. ``index_dtype`` None: dense rays of ``n_per`` samples each;
    else packed samples with ray indices of that dtype. ``n_static`` > 0 unrolls the channel
    loops (small c) in registers and takes the values flattened (``[n_samples * c]``)."""
    ns = max(n_static, 1)
    ensure_init()
    dt = _TI_DTYPES[dtype]
    packed = index_dtype is not None
    it = _TI_INDEX[index_dtype] if packed else ti.i32
    v_ndim = 1 if n_static > 0 else 2

    @ti.kernel
    def _composite_fwd(
        sigmas: ti.types.ndarray(dtype=dt, ndim=1),
        values: ti.types.ndarray(dtype=dt, ndim=v_ndim),
        deltas: ti.types.ndarray(dtype=dt, ndim=1),
        t: ti.types.ndarray(dtype=dt, ndim=1),
        ray_indices: ti.types.ndarray(dtype=it, ndim=1),
        n_per: ti.i32,
        ints: ti.types.ndarray(dtype=ti.i32, ndim=1),  # [err, offsets (n_rays + 1)]
        weights: ti.types.ndarray(dtype=dt, ndim=1),
        trans: ti.types.ndarray(dtype=dt, ndim=1),
        out_values: ti.types.ndarray(dtype=dt, ndim=2),
        opacity: ti.types.ndarray(dtype=dt, ndim=1),
        depth: ti.types.ndarray(dtype=dt, ndim=1),
    ):
        n = sigmas.shape[0]
        n_c = out_values.shape[1]
        n_r = ints.shape[0] - 2
        for r in range(n_r):
            s0 = 0
            s1 = 0
            bad = 0
            if ti.static(packed):
                n64 = ti.cast(n, ti.i64)
                nr64 = ti.cast(n_r, ti.i64)
                s0 = ti.cast(_ray_start(ray_indices, ti.cast(r, ti.i64), n64, nr64), ti.i32)
                s1 = ti.cast(_ray_start(ray_indices, ti.cast(r + 1, ti.i64), n64, nr64), ti.i32)
                # with every sample of [s0, s1) checked to carry index r below, ranges that
                # tile [0, n) prove the indices sorted and in [0, n_rays)
                if s1 < s0:
                    bad |= _ERR_RAYS
                    s1 = s0
                if r == 0 and s0 != 0:
                    bad |= _ERR_RAYS
                if r == n_r - 1 and s1 != n:
                    bad |= _ERR_RAYS
            else:
                s0 = r * n_per
                s1 = s0 + n_per
            ints[r + 1] = s0
            if r == n_r - 1:
                ints[n_r + 1] = s1
            inf = ti.cast(ti.math.inf, dt)
            one = ti.cast(1.0, dt)
            acc = ti.Vector.zero(dt, ns)
            if ti.static(n_static == 0):
                for c in range(n_c):
                    out_values[r, c] = ti.cast(0.0, dt)
            trans_i = one
            op = ti.cast(0.0, dt)
            dep = ti.cast(0.0, dt)
            for k in range((s1 - s0 + _CHUNK - 1) // _CHUNK):
                c0 = s0 + k * _CHUNK
                c1 = ti.min(c0 + _CHUNK, s1)
                # pass 0: the checks (NaN fails both comparisons); loads only, so LLVM
                # vectorises it
                other = ti.cast(0, it)
                for i in range(c0, c1):
                    sg = sigmas[i]
                    dl = deltas[i]
                    bad |= ti.select(sg >= 0.0, 0, _ERR_SIGMA) | ti.select(sg < inf, 0, _ERR_SIGMA)
                    bad |= ti.select(dl >= 0.0, 0, _ERR_DELTA) | ti.select(dl < inf, 0, _ERR_DELTA)
                    if ti.static(packed):
                        other |= ray_indices[i] ^ ti.cast(r, it)
                if other != 0:
                    bad |= _ERR_RAYS
                # the scan (the exps are in trans already), T_{i+1} = T_i exp(-sigma_i delta_i);
                # loads before stores (each store makes the following loads reload their
                # array's address)
                for i in range(c0, c1):
                    e = trans[i]
                    v = ti.Vector.zero(dt, ns)
                    if ti.static(n_static > 0):
                        for c in ti.static(range(n_static)):
                            v[c] = values[i * n_static + c]
                    t_i = ti.cast(0.0, dt)
                    if ti.static(has_t):
                        t_i = t[i]
                    w = trans_i * (one - e)
                    if ti.static(n_static > 0):
                        for c in ti.static(range(n_static)):
                            acc[c] += w * v[c]
                    else:
                        for c in range(n_c):
                            out_values[r, c] += w * values[i, c]
                    op += w
                    if ti.static(has_t):
                        dep += w * t_i
                    trans[i] = trans_i
                    weights[i] = w
                    trans_i *= e
            if bad != 0:
                ti.atomic_or(ints[0], bad)
            if ti.static(n_static > 0):
                for c in ti.static(range(n_static)):
                    out_values[r, c] = acc[c]
            opacity[r] = op
            depth[r] = dep

    return _composite_fwd


@functools.cache
def _bwd_kernel(
    dtype: torch.dtype,
    n_static: int,
    g_v: bool,
    g_w: bool,
    g_t: bool,
    g_op: bool,
    g_dep: bool,
    need_ds: bool,
    need_dv: bool,
):
    """Backward kernel factory, one per set of present upstream gradients (``g_*``) and of
    needed input gradients (``need_*``); absent ones are neither passed nor read."""
    ns = max(n_static, 1)
    ensure_init()
    dt = _TI_DTYPES[dtype]
    v_ndim = 1 if n_static > 0 else 2

    @ti.kernel
    def _composite_bwd(
        values: ti.types.ndarray(dtype=dt, ndim=v_ndim),
        deltas: ti.types.ndarray(dtype=dt, ndim=1),
        t: ti.types.ndarray(dtype=dt, ndim=1),
        ints: ti.types.ndarray(dtype=ti.i32, ndim=1),
        weights: ti.types.ndarray(dtype=dt, ndim=1),
        trans: ti.types.ndarray(dtype=dt, ndim=1),
        g_ray: ti.types.ndarray(dtype=dt, ndim=1),  # the present ones of g_values, g_op, g_depth
        g_samples: ti.types.ndarray(dtype=dt, ndim=1),  # the present ones of g_weights, g_trans
        d_sigmas: ti.types.ndarray(dtype=dt, ndim=1),
        d_values: ti.types.ndarray(dtype=dt, ndim=v_ndim),
    ):
        n_c = n_static
        if ti.static(n_static == 0):
            n_c = values.shape[1]
        n_r = ints.shape[0] - 2
        off_op = n_r * n_c if ti.static(g_v) else 0
        off_dep = off_op + n_r if ti.static(g_op) else off_op
        off_gt = weights.shape[0] if ti.static(g_w) else 0
        for r in range(n_r):
            s0 = ints[r + 1]
            s1 = ints[r + 2]
            suffix_w = ti.cast(0.0, dt)
            suffix_t = ti.cast(0.0, dt)
            gop = ti.cast(0.0, dt)
            if ti.static(g_op):
                gop = g_ray[off_op + r]
            gdep = ti.cast(0.0, dt)
            if ti.static(g_dep):
                gdep = g_ray[off_dep + r]
            gv = ti.Vector.zero(dt, ns)
            if ti.static(g_v and n_static > 0):
                for c in ti.static(range(n_static)):
                    gv[c] = g_ray[r * n_static + c]
            for j in range(s1 - s0):
                i = s1 - 1 - j
                # loads first: each store makes the following loads reload their address
                w = weights[i]
                tr = ti.cast(0.0, dt)
                dl = ti.cast(0.0, dt)
                if ti.static(need_ds):
                    tr = trans[i]
                    dl = deltas[i]
                gw_i = ti.cast(0.0, dt)
                if ti.static(need_ds and g_w):
                    gw_i = g_samples[i]
                gt_i = ti.cast(0.0, dt)
                if ti.static(need_ds and g_t):
                    gt_i = g_samples[off_gt + i]
                t_i = ti.cast(0.0, dt)
                if ti.static(need_ds and g_dep):
                    t_i = t[i]
                v = ti.Vector.zero(dt, ns)
                if ti.static(need_ds and g_v and n_static > 0):
                    for c in ti.static(range(n_static)):
                        v[c] = values[i * n_static + c]
                # the landed kernel's order of additions (absent terms were zeros there)
                g = gop
                if ti.static(need_ds and g_w):
                    g += gw_i
                if ti.static(need_ds and g_dep):
                    g += t_i * gdep
                if ti.static(need_ds and g_v and n_static > 0):
                    for c in ti.static(range(n_static)):
                        g += v[c] * gv[c]
                elif ti.static(g_v and n_static == 0):
                    for c in range(n_c):
                        gvc = g_ray[r * n_c + c]
                        if ti.static(need_ds):
                            g += values[i, c] * gvc
                        if ti.static(need_dv):
                            d_values[i, c] = w * gvc
                if ti.static(need_ds):
                    d_sigmas[i] = dl * ((tr - w) * g - suffix_w - suffix_t)
                    suffix_w += w * g
                    if ti.static(g_t):
                        suffix_t += tr * gt_i
                if ti.static(need_dv and n_static > 0):
                    for c in ti.static(range(n_static)):
                        d_values[i * n_static + c] = w * gv[c]

    return _composite_bwd


class _CompositeFunction(torch.autograd.Function):
    """Packed compositing; differentiable w.r.t. sigmas and values.

    Returns values, weights, transmittance, opacity, depth (zeros without t) and the int32
    buffer ``[error bits, ray offsets (n_rays + 1)]`` (not differentiable).
    """

    @staticmethod
    def forward(ctx, sigmas, values, deltas, t, ray_indices, n_rays: int, n_per: int, has_t):
        ctx.set_materialize_grads(False)
        sig = sigmas.detach().contiguous()
        val = values.detach().contiguous()
        n, c = sig.shape[0], val.shape[1]
        dev, dtype = sig.device, sig.dtype
        ints = torch.zeros((n_rays + 2,), dtype=torch.int32, device=dev)
        weights = torch.empty_like(sig)
        trans = torch.empty_like(sig)
        out_values = torch.empty((n_rays, c), dtype=dtype, device=dev)
        opacity = torch.empty((n_rays,), dtype=dtype, device=dev)
        depth = torch.empty((n_rays,), dtype=dtype, device=dev)
        if n_rays > 0 and n > 0:
            index_dtype = None if ray_indices is None else ray_indices.dtype
            n_static = _static_channels(c)
            fwd = _fwd_kernel(dtype, n_static, index_dtype, has_t)
            ri = ints if ray_indices is None else ray_indices
            v = val.view(-1) if n_static else val
            # the exps exp(-sigma delta), in torch: vectorised (libm's scalar expf
            # called per sample in the kernel took about 40 % of the forward)
            torch.mul(sig, deltas, out=trans).neg_().exp_()
            fwd(sig, v, deltas, t, ri, n_per, ints, weights, trans, out_values, opacity, depth)
            code = int(ints[0])
            if code:
                _raise_input_errors(code, ray_indices, n_rays)
        else:
            out_values.zero_()
            opacity.zero_()
            depth.zero_()
        ctx.save_for_backward(val, deltas, t, ints, weights, trans)
        ctx.has_t = has_t
        ctx.mark_non_differentiable(ints)
        return out_values, weights, trans, opacity, depth, ints

    @staticmethod
    @once_differentiable  # first order only: a double backward raises, never returns 0
    def backward(ctx, g_values, g_weights, g_trans, g_opacity, g_depth, _g_ints):
        val, deltas, t, ints, weights, trans = (x.detach() for x in ctx.saved_tensors)
        need_ds, need_dv = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        n, c = val.shape
        n_rays = ints.shape[0] - 2
        if not ctx.has_t:
            g_depth = None  # depth is a constant 0 without t
        need_dv = need_dv and g_values is not None
        present = (g_values, g_weights, g_trans, g_opacity, g_depth)
        need_ds = need_ds and any(g is not None for g in present)
        nones = (None,) * 6
        if not (need_ds or need_dv):
            return None, None, *nones
        if n_rays == 0 or n == 0:
            d_sig = torch.zeros_like(weights) if need_ds else None
            return d_sig, torch.zeros_like(val) if need_dv else None, *nones
        d_sigmas = torch.empty_like(weights) if need_ds else weights  # unused when not needed
        d_values = torch.empty_like(val) if need_dv else val
        n_static = _static_channels(c)
        bwd = _bwd_kernel(
            weights.dtype,
            n_static,
            g_values is not None,
            g_weights is not None,
            g_trans is not None,
            g_opacity is not None,
            g_depth is not None,
            need_ds,
            need_dv,
        )
        g_ray = _packed_grads((g_values, g_opacity, g_depth), weights)
        g_samples = _packed_grads((g_weights, g_trans), weights)
        v, d_v = (val.view(-1), d_values.view(-1)) if n_static else (val, d_values)
        bwd(v, deltas, t, ints, weights, trans, g_ray, g_samples, d_sigmas, d_v)
        return d_sigmas if need_ds else None, d_values if need_dv else None, *nones


def _packed_grads(grads, placeholder: torch.Tensor) -> torch.Tensor:
    """The present gradients flattened end to end (one kernel argument), in their order."""
    present = [g.detach().reshape(-1) for g in grads if g is not None]
    if not present:
        return placeholder  # never read
    return present[0].contiguous() if len(present) == 1 else torch.cat(present)


def _static_channels(c: int) -> int:
    return c if 1 <= c <= _MAX_STATIC_CHANNELS else 0


def _raise_input_errors(code: int, ray_indices: torch.Tensor | None, n_rays: int) -> None:
    if code & _ERR_RAYS:
        _raise_ray_index_error(ray_indices, n_rays)
    if code & _ERR_SIGMA:
        raise ValueError("sigmas: expected finite values >= 0, got a negative, NaN or inf entry")
    if code & _ERR_DELTA:
        raise ValueError("deltas: expected finite values >= 0, got a negative, NaN or inf entry")


def _raise_ray_index_error(ray_indices: torch.Tensor, n_rays: int) -> None:
    lo, hi = (int(v) for v in torch.aminmax(ray_indices))
    if lo < 0 or hi >= n_rays:
        raise ValueError(
            f"ray_indices: expected values in [0, n_rays = {n_rays}), got range [{lo}, {hi}]"
        )
    raise ValueError("ray_indices: expected a non-decreasing (packed) order")


_WIDE_CHANNELS = 32  # from this many channels the values go through a sparse matrix product


class _WeightedSegmentSum(torch.autograd.Function):
    """``out[r] = sum_{i in ray r} w_i v_i`` as a CSR matrix product (no copy of ``values``).

    Wide values (HNR's 512-D latents, a column slice of the MLP's output) cost the Taichi
    kernel a contiguous copy and a channel loop; the CSR product reads them strided. The
    backward is two gathers: ``d_v_i = w_i g_r``, ``d_w_i = <v_i, g_r>``.
    """

    @staticmethod
    def forward(ctx, weights, values, offsets, ray_indices):
        n_rays, n = offsets.shape[0] - 1, weights.shape[0]
        w = weights.detach()
        v = values.detach()
        if n_rays == 0 or n == 0:
            out = v.new_zeros((n_rays, v.shape[1]))
        else:
            crow = offsets.to(torch.int64)
            cols = torch.arange(n, dtype=torch.int64, device=w.device)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "CSR support is in beta"
                m = torch.sparse_csr_tensor(crow, cols, w, size=(n_rays, n), check_invariants=False)
                out = m @ v
        ctx.save_for_backward(w, v, ray_indices)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        w, v, ri = ctx.saved_tensors
        if w.shape[0] == 0:
            return torch.zeros_like(w), torch.zeros_like(v), None, None
        g_s = g.detach()[ri]  # [n_samples, c]
        d_w = (v * g_s).sum(1) if ctx.needs_input_grad[0] else None
        d_v = w[:, None] * g_s if ctx.needs_input_grad[1] else None
        return d_w, d_v, None, None


def composite_packed(
    sigmas: torch.Tensor,
    values: torch.Tensor,
    deltas: torch.Tensor,
    t: torch.Tensor | None,
    n_rays: int,
    ray_indices: torch.Tensor | None = None,
    samples_per_ray: int | None = None,
):
    """Run the bridge on packed samples: ``ray_indices [n_samples]`` (int32 or int64), or
    ``samples_per_ray`` for dense rays (``n_samples = n_rays * samples_per_ray``).

    With ray indices the kernel finds each ray's range and checks that the indices are
    non-decreasing and in [0, n_rays); it always checks that sigmas and deltas are finite and
    >= 0 (ValueError). Returns values, weights, transmittance, opacity, depth.
    """
    has_t = t is not None
    dl = deltas.detach().contiguous()
    t_arg = t.detach().contiguous() if has_t else dl  # a placeholder the kernel never reads
    ri = None if ray_indices is None else ray_indices.detach().contiguous()
    n = sigmas.shape[0]
    if ri is not None and n_rays == 0 and n > 0:
        _raise_ray_index_error(ri, n_rays)
    n_per = 0 if samples_per_ray is None else int(samples_per_ray)
    if values.dim() == 2 and values.shape[1] >= _WIDE_CHANNELS and ri is not None:
        # the kernel composites weights, transmittance, opacity and depth (no channels);
        # the values go through the CSR product, which autograd chains to the weights
        no_values = sigmas.detach().new_empty((n, 0))
        _, w, trans, opacity, depth, ints = _CompositeFunction.apply(
            sigmas, no_values, dl, t_arg, ri, n_rays, n_per, has_t
        )
        out = _WeightedSegmentSum.apply(w, values, ints[1:], ri.to(torch.int64))
        return out, w, trans, opacity, depth
    out = _CompositeFunction.apply(sigmas, values, dl, t_arg, ri, n_rays, n_per, has_t)
    return out[:5]
