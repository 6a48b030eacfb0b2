"""Volume-rendering compositing kernels and their autograd bridge (private).

Per ray r with samples i = s0 .. s1 - 1 (packed, contiguous):
    T_i = exp(-sum_{j<i} sigma_j delta_j),  w_i = T_i (1 - exp(-sigma_i delta_i)),
    value_r = sum_i w_i v_i,  opacity_r = sum_i w_i,  depth_r = sum_i w_i t_i.
Backward (one thread per ray, reverse loop with running suffix sums), with
g_i = dL/dw_i + v_i . dL/dvalue_r + t_i dL/ddepth_r + dL/dopacity_r:
    dL/dsigma_i = delta_i ((T_i - w_i) g_i - sum_{j>i} w_j g_j - sum_{j>i} T_j dL/dT_j)
    dL/dv_i = w_i dL/dvalue_r
"""

import functools
import warnings

import taichi as ti
import torch

from ._runtime import ensure_init

_TI_DTYPES = {torch.float32: ti.f32, torch.float64: ti.f64}
_MAX_STATIC_CHANNELS = 8  # channel loops up to this size are unrolled


@functools.cache
def _kernels(dtype: torch.dtype, n_static: int = 0):
    """Kernel factory; ``n_static`` > 0 unrolls the channel loops (small c) in registers."""
    ns = max(n_static, 1)
    ensure_init()
    dt = _TI_DTYPES[dtype]

    @ti.kernel
    def _composite_fwd(
        sigmas: ti.types.ndarray(dtype=dt, ndim=1),
        values: ti.types.ndarray(dtype=dt, ndim=2),
        deltas: ti.types.ndarray(dtype=dt, ndim=1),
        t: ti.types.ndarray(dtype=dt, ndim=1),
        offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        ray_indices: ti.types.ndarray(dtype=ti.i64, ndim=1),
        check_rays: ti.i32,
        has_t: ti.i32,
        err: ti.types.ndarray(dtype=ti.i32, ndim=1),
        out_values: ti.types.ndarray(dtype=dt, ndim=2),
        weights: ti.types.ndarray(dtype=dt, ndim=1),
        trans: ti.types.ndarray(dtype=dt, ndim=1),
        opacity: ti.types.ndarray(dtype=dt, ndim=1),
        depth: ti.types.ndarray(dtype=dt, ndim=1),
    ):
        n_c = values.shape[1]
        for r in range(out_values.shape[0]):
            s0 = offsets[r]
            s1 = offsets[r + 1]
            acc = ti.Vector.zero(dt, ns)
            if ti.static(n_static == 0):
                for c in range(n_c):
                    out_values[r, c] = ti.cast(0.0, dt)
            trans_i = ti.cast(1.0, dt)
            op = ti.cast(0.0, dt)
            dep = ti.cast(0.0, dt)
            inf = ti.cast(ti.math.inf, dt)
            for i in range(s0, s1):
                sg = sigmas[i]
                dl = deltas[i]
                # input checks fused into the pass (NaN fails both comparisons)
                if not (sg >= 0.0 and sg < inf):
                    ti.atomic_or(err[0], 1)
                if not (dl >= 0.0 and dl < inf):
                    ti.atomic_or(err[0], 2)
                if check_rays != 0 and ray_indices[i] != r:
                    ti.atomic_or(err[0], 4)
                # running product: T_{i+1} = T_i exp(-sigma_i delta_i), one exp per sample
                e = ti.exp(-sg * dl)
                w = trans_i * (ti.cast(1.0, dt) - e)
                trans[i] = trans_i
                weights[i] = w
                if ti.static(n_static > 0):
                    for c in ti.static(range(n_static)):
                        acc[c] += w * values[i, c]
                else:
                    for c in range(n_c):
                        out_values[r, c] += w * values[i, c]
                op += w
                if has_t != 0:
                    dep += w * t[i]
                trans_i *= e
            if ti.static(n_static > 0):
                for c in ti.static(range(n_static)):
                    out_values[r, c] = acc[c]
            opacity[r] = op
            depth[r] = dep

    @ti.kernel
    def _composite_bwd(
        sigmas: ti.types.ndarray(dtype=dt, ndim=1),
        values: ti.types.ndarray(dtype=dt, ndim=2),
        deltas: ti.types.ndarray(dtype=dt, ndim=1),
        t: ti.types.ndarray(dtype=dt, ndim=1),
        offsets: ti.types.ndarray(dtype=ti.i32, ndim=1),
        has_t: ti.i32,
        has_gw: ti.i32,
        has_gt: ti.i32,
        weights: ti.types.ndarray(dtype=dt, ndim=1),
        trans: ti.types.ndarray(dtype=dt, ndim=1),
        g_values: ti.types.ndarray(dtype=dt, ndim=2),
        g_weights: ti.types.ndarray(dtype=dt, ndim=1),
        g_trans: ti.types.ndarray(dtype=dt, ndim=1),
        g_opacity: ti.types.ndarray(dtype=dt, ndim=1),
        g_depth: ti.types.ndarray(dtype=dt, ndim=1),
        d_sigmas: ti.types.ndarray(dtype=dt, ndim=1),
        d_values: ti.types.ndarray(dtype=dt, ndim=2),
    ):
        n_c = values.shape[1]
        for r in range(g_values.shape[0]):
            s0 = offsets[r]
            s1 = offsets[r + 1]
            suffix_w = ti.cast(0.0, dt)
            suffix_t = ti.cast(0.0, dt)
            gv = ti.Vector.zero(dt, ns)
            if ti.static(n_static > 0):
                for c in ti.static(range(n_static)):
                    gv[c] = g_values[r, c]
            for j in range(s1 - s0):
                i = s1 - 1 - j
                w = weights[i]
                g = g_opacity[r]
                if has_gw != 0:
                    g += g_weights[i]
                if has_t != 0:
                    g += t[i] * g_depth[r]
                if ti.static(n_static > 0):
                    for c in ti.static(range(n_static)):
                        g += values[i, c] * gv[c]
                        d_values[i, c] = w * gv[c]
                else:
                    for c in range(n_c):
                        g += values[i, c] * g_values[r, c]
                        d_values[i, c] = w * g_values[r, c]
                d_sigmas[i] = deltas[i] * ((trans[i] - w) * g - suffix_w - suffix_t)
                suffix_w += w * g
                if has_gt != 0:
                    suffix_t += trans[i] * g_trans[i]

    return _composite_fwd, _composite_bwd


class _CompositeFunction(torch.autograd.Function):
    """Packed compositing; differentiable w.r.t. sigmas and values."""

    @staticmethod
    def forward(ctx, sigmas, values, deltas, t, offsets, ray_indices, has_t: bool):
        n_rays = offsets.shape[0] - 1
        sig = sigmas.detach().contiguous()
        val = values.detach().contiguous()
        dev, dtype = sig.device, sig.dtype
        out_values = torch.empty((n_rays, val.shape[1]), dtype=dtype, device=dev)
        weights = torch.empty_like(sig)
        trans = torch.empty_like(sig)
        opacity = torch.empty((n_rays,), dtype=dtype, device=dev)
        depth = torch.empty((n_rays,), dtype=dtype, device=dev)
        err = torch.zeros((1,), dtype=torch.int32, device=dev)
        if n_rays > 0 and sig.shape[0] > 0:
            fwd, _ = _kernels(dtype, _static_channels(val.shape[1]))
            check = ray_indices is not None
            ri = ray_indices if check else offsets.new_zeros((1,), dtype=torch.int64)
            fwd(
                sig,
                val,
                deltas,
                t,
                offsets,
                ri,
                int(check),
                int(has_t),
                err,
                out_values,
                weights,
                trans,
                opacity,
                depth,
            )
            _raise_input_errors(int(err[0]))
        else:
            out_values.zero_()
            opacity.zero_()
            depth.zero_()
        ctx.save_for_backward(sig, val, deltas, t, offsets, weights, trans)
        ctx.has_t = has_t
        return out_values, weights, trans, opacity, depth

    @staticmethod
    def backward(ctx, g_values, g_weights, g_trans, g_opacity, g_depth):
        sig, val, deltas, t, offsets, weights, trans = (x.detach() for x in ctx.saved_tensors)
        n_rays = offsets.shape[0] - 1
        if n_rays == 0 or sig.shape[0] == 0:
            return torch.zeros_like(sig), torch.zeros_like(val), None, None, None, None, None
        # every sample belongs to a ray (checked in forward), so the kernel writes every entry
        d_sigmas = torch.empty_like(sig)
        d_values = torch.empty_like(val)
        _, bwd = _kernels(sig.dtype, _static_channels(val.shape[1]))
        ray_zeros = torch.zeros((n_rays,), dtype=sig.dtype, device=sig.device)
        one = sig.new_zeros((1,))
        bwd(
            sig,
            val,
            deltas,
            t,
            offsets,
            int(ctx.has_t),
            int(g_weights is not None),
            int(g_trans is not None),
            weights,
            trans,
            _grad_or(
                g_values, torch.zeros((n_rays, val.shape[1]), dtype=sig.dtype, device=sig.device)
            ),
            _grad_or(g_weights, one),
            _grad_or(g_trans, one),
            _grad_or(g_opacity, ray_zeros),
            _grad_or(g_depth, ray_zeros),
            d_sigmas,
            d_values,
        )
        return d_sigmas, d_values, None, None, None, None, None


def _static_channels(c: int) -> int:
    return c if 1 <= c <= _MAX_STATIC_CHANNELS else 0


def _grad_or(g: torch.Tensor | None, default: torch.Tensor) -> torch.Tensor:
    return default if g is None else g.detach().contiguous()


def _raise_input_errors(code: int) -> None:
    if code & 1:
        raise ValueError("sigmas: expected finite values >= 0, got a negative, NaN or inf entry")
    if code & 2:
        raise ValueError("deltas: expected finite values >= 0, got a negative, NaN or inf entry")
    if code & 4:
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
    offsets: torch.Tensor,
    ray_indices: torch.Tensor | None = None,
):
    """Run the bridge. ``offsets [n_rays + 1]`` int32 gives each ray's sample range.

    With ``ray_indices [n_samples]`` (int64) the kernel also checks that every sample of ray
    r has index r; it always checks that sigmas and deltas are finite and >= 0 (ValueError).
    """
    has_t = t is not None
    t_arg = t.detach().contiguous() if has_t else deltas.new_zeros((1,))
    ri = None if ray_indices is None else ray_indices.detach().contiguous()
    dl, offs = deltas.detach().contiguous(), offsets.contiguous()
    if values.dim() == 2 and values.shape[1] >= _WIDE_CHANNELS and ri is not None:
        # the kernel composites weights, transmittance, opacity and depth (one dummy channel);
        # the values go through the CSR product, which autograd chains to the weights
        dummy = sigmas.detach().new_zeros((sigmas.shape[0], 1))
        _, w, trans, opacity, depth = _CompositeFunction.apply(
            sigmas, dummy, dl, t_arg, offs, ri, has_t
        )
        out = _WeightedSegmentSum.apply(w, values, offs, ri.to(torch.int64))
        return out, w, trans, opacity, depth
    return _CompositeFunction.apply(sigmas, values, dl, t_arg, offs, ri, has_t)
