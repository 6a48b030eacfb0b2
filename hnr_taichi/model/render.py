"""Batched region rendering through the project's ops (PAPER.md, steps 2 and 3).

One call of each op for all rays of all views: ``sample_rays`` (sparse) -> ``radius_knn`` on
the kept samples -> gather + relative encoding -> MLP (chunked over samples) -> ``composite``.
"""

from __future__ import annotations

import contextlib
import logging
from typing import NamedTuple

import torch

from .. import checks
from ..feature_cloud import FeatureCloud, RGBPointCloud
from ..ops import (
    HashGrid,
    Neighbors,
    RaySamples,
    build_hash_grid,
    composite,
    gather_relative,
    radius_knn,
    sample_rays,
)
from .config import HNRConfig
from .embedding import NeighborEncoder, gather_neighbors, ray_headings, relative_encoding
from .fused import fused_input_layer, fused_tables
from .networks import RGBDMLP, FeatureMLP
from .timing import StageTimer, stage

__all__ = [
    "PreparedCloud",
    "PreparedRGBCloud",
    "RayRender",
    "prepare_cloud",
    "prepare_rgb_cloud",
    "render_feature_rays",
    "render_rgbd_rays",
    "sample_feature_rays",
    "select_densest",
]

logger = logging.getLogger(__name__)


class PreparedCloud(NamedTuple):
    """A feature cloud in the model's dtype and device, with its hash grid.

    Fields: ``features [n_points, D]``, ``positions [n_points, 3]``, ``yaw [n_points]``,
    ``size [n_points]``, ``grid`` (cell size ``max(R, R_hat)``), ``geometry [n_points, 5]``
    (positions, yaw and size side by side).
    """

    features: torch.Tensor
    positions: torch.Tensor
    yaw: torch.Tensor
    size: torch.Tensor
    grid: HashGrid
    geometry: torch.Tensor  # [n_points, 5]: x, y, z, yaw, size (one gather per sample)

    @property
    def n_points(self) -> int:
        return int(self.positions.shape[0])


class PreparedRGBCloud(NamedTuple):
    """An RGB point cloud in the model's dtype and device: ``positions [n, 3]``,
    ``colours [n, 3]`` in [0, 1], and its hash grid (cell size = the RGB radius)."""

    positions: torch.Tensor
    colours: torch.Tensor
    grid: HashGrid


class RayRender(NamedTuple):
    """Composited result per ray.

    Fields: ``values [n_rays, c]`` (region latents or colours), ``depth [n_rays]`` (expected
    distance along the unit ray, ``sum_n w_n t_n``; 0 on empty rays), ``opacity [n_rays]``,
    ``n_samples`` (samples evaluated by the MLP, an int: the kept samples, or fewer with early
    ray termination).
    """

    values: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    n_samples: int


def prepare_cloud(
    cloud: FeatureCloud,
    cfg: HNRConfig,
    dtype: torch.dtype,
    device: torch.device,
    grid: HashGrid | None = None,
) -> PreparedCloud:
    """Cast ``cloud`` to ``dtype`` / ``device`` and build (or reuse) its hash grid.

    Raises:
        TypeError: ``cloud`` is not a FeatureCloud; ValueError: its feature size is not D.
    """
    if isinstance(cloud, PreparedCloud):
        return cloud
    if not isinstance(cloud, FeatureCloud):
        raise TypeError(f"cloud: expected a FeatureCloud, got {type(cloud).__name__}")
    if cloud.dim != cfg.feature_dim:
        raise ValueError(
            f"cloud: expected features of size feature_dim = {cfg.feature_dim}, got {cloud.dim}"
        )

    def cast(t: torch.Tensor) -> torch.Tensor:
        return t.detach().to(device=device, dtype=dtype).contiguous()

    positions = cast(cloud.positions)
    if positions.numel() and not bool(torch.isfinite(positions).all()):
        raise ValueError("cloud: expected finite positions, got NaN or inf")
    if grid is None:
        grid = build_hash_grid(positions, cfg.cell_size)
    elif not isinstance(grid, HashGrid) or grid.n_points != positions.shape[0]:
        raise ValueError(
            f"grid: expected a HashGrid of the cloud's {positions.shape[0]} points, "
            f"got {type(grid).__name__}"
        )
    features = cloud.features.to(device=device, dtype=dtype)
    yaw, size = cast(cloud.yaw), cast(cloud.size)
    geometry = torch.cat([positions, yaw[:, None], size[:, None]], dim=1).contiguous()
    return PreparedCloud(features, positions, yaw, size, grid, geometry)


def prepare_rgb_cloud(
    rgb_cloud: RGBPointCloud | None,
    cfg: HNRConfig,
    dtype: torch.dtype,
    device: torch.device,
) -> PreparedRGBCloud:
    """Cast an RGB cloud (None = no RGB points) and build its grid (cell = RGB radius)."""
    if rgb_cloud is None:
        positions = torch.zeros(0, 3, dtype=dtype, device=device)
        colours = torch.zeros(0, 3, dtype=dtype, device=device)
    elif isinstance(rgb_cloud, PreparedRGBCloud):
        return rgb_cloud
    elif isinstance(rgb_cloud, RGBPointCloud):
        positions = rgb_cloud.positions.detach().to(device=device, dtype=dtype).contiguous()
        colours = rgb_cloud.colours.detach().to(device=device, dtype=dtype)
    else:
        raise TypeError(
            f"rgb_cloud: expected an RGBPointCloud or None, got {type(rgb_cloud).__name__}"
        )
    return PreparedRGBCloud(positions, colours, build_hash_grid(positions, cfg.rgb_radius))


def _autocast(device: torch.device, bf16: bool):
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(i, min(n, i + size)) for i in range(0, n, size)] or [(0, 0)]


def _first_layer(
    cloud: PreparedCloud,
    encoder: NeighborEncoder,
    layer: torch.nn.Linear,
    tables,
    positions: torch.Tensor,
    headings: torch.Tensor,
    idx: torch.Tensor,
    bf16: bool,
    timer: StageTimer | None,
) -> torch.Tensor:
    """The pre-activation of an MLP's first layer ``layer`` (over the K encoded neighbours) for
    one chunk of samples, ``[n, width]``: from the fused ``tables`` of the cloud, or, when
    ``tables`` is None, through the explicit ``g_k (+) q_k`` encoding (same values)."""
    with stage(timer, "gather"):
        rel = _relative(cloud, positions, headings, idx)
    with stage(timer, "mlp"), _autocast(cloud.positions.device, bf16):
        if tables is not None:
            return fused_input_layer(tables, layer, idx, rel)
        feats, valid = gather_neighbors(cloud.features, idx)
        enc = encoder(feats, rel, valid)
        return layer(enc.reshape(idx.shape[0], layer.in_features))


def _relative(
    cloud: PreparedCloud, positions: torch.Tensor, headings: torch.Tensor, idx: torch.Tensor
) -> torch.Tensor:
    """``[n, K, 6]`` relative geometry of the neighbours ``idx [n, K]``.

    Missing neighbours (-1) get finite placeholder values (those of point 0, or zeros for an
    empty cloud); the encoders replace them by the missing embedding.
    """
    if cloud.n_points == 0:
        nb = cloud.geometry.new_zeros(*idx.shape, 5)
    else:
        nb = cloud.geometry[idx.clamp(min=0)]
    return relative_encoding(positions, headings, nb[..., :3], nb[..., 3], nb[..., 4])


def _sample_rays(
    cloud: PreparedCloud,
    origins: torch.Tensor,
    directions: torch.Tensor,
    cfg: HNRConfig,
    max_per_ray: int | None,
    timer: StageTimer | None,
) -> RaySamples:
    with stage(timer, "sampling"):
        return sample_rays(
            cloud.grid,
            origins,
            directions,
            cfg.near,
            cfg.far,
            cfg.n_samples,
            cfg.sample_radius,
            max_per_ray=max_per_ray,
        )


def _sample(
    cloud: PreparedCloud,
    origins: torch.Tensor,
    directions: torch.Tensor,
    cfg: HNRConfig,
    max_per_ray: int | None,
    timer: StageTimer | None,
):
    samples = _sample_rays(cloud, origins, directions, cfg, max_per_ray, timer)
    with stage(timer, "knn"):
        nb = radius_knn(cloud.grid, samples.positions, cfg.k_neighbors, cfg.knn_radius)
    if cfg.densest_per_ray is not None:
        with stage(timer, "select"):
            samples, nb = select_densest(samples, nb, cfg.densest_per_ray)
    headings = ray_headings(directions)[samples.ray_indices]
    return samples, nb, headings


def density_proxy(nb: Neighbors) -> torch.Tensor:
    """The authors' density proxy of ray samples, ``[n_samples]``: 1 / (sum of the distances to
    the found neighbours); 0 for a sample with no neighbour."""
    dist = torch.where(
        nb.counts[:, None] > torch.arange(nb.dist.shape[1], device=nb.dist.device),
        nb.dist,
        torch.zeros((), dtype=nb.dist.dtype, device=nb.dist.device),
    )
    total = dist.sum(dim=1)
    proxy = 1.0 / total.clamp_min(torch.finfo(total.dtype).tiny)
    return torch.where(nb.counts > 0, proxy, torch.zeros_like(proxy))


def select_densest(samples: RaySamples, nb: Neighbors, keep: int) -> tuple[RaySamples, Neighbors]:
    """At most ``keep`` samples per ray: those of highest :func:`density_proxy` (ties: the
    nearer sample), in their order along the ray, with their neighbours.

    The authors' sparse sampling keeps 8 points per ray ranked this way; unlike a cap on the
    first kept samples (``max_per_ray``), the kept samples stay near the features wherever they
    lie along the ray. Exact for rays with at most ``keep`` samples. Not differentiable w.r.t.
    the choice (it is an index selection).
    """
    keep = checks.integer("keep", keep, minimum=1, wrong_type=ValueError)
    n = samples.t.shape[0]
    device = samples.t.device
    if n == 0:
        return samples, nb
    per_ray = torch.bincount(samples.ray_indices, minlength=samples.n_rays)
    most = int(per_ray.max())
    if most <= keep:
        return samples, nb
    # one row per ray of its samples' proxies (-inf padding), sorted stably: ties keep the
    # nearer sample first
    start = torch.cumsum(per_ray, 0) - per_ray
    slot = torch.arange(n, device=device) - start[samples.ray_indices]
    proxy = density_proxy(nb)
    rows = torch.full((samples.n_rays, most), float("-inf"), dtype=proxy.dtype, device=device)
    rows[samples.ray_indices, slot] = proxy
    order = torch.sort(rows, dim=1, descending=True, stable=True).indices[:, :keep]
    chosen = torch.zeros(samples.n_rays, most, dtype=torch.bool, device=device)
    chosen.scatter_(1, order, True)
    mask = chosen[samples.ray_indices, slot]
    if bool(mask.all()):
        return samples, nb
    kept = RaySamples(
        samples.ray_indices[mask],
        samples.t[mask],
        samples.delta[mask],
        samples.positions[mask],
        samples.n_rays,
    )
    return kept, Neighbors(nb.idx[mask], nb.dist[mask], nb.counts[mask])


def sample_feature_rays(
    cloud: PreparedCloud,
    origins: torch.Tensor,
    directions: torch.Tensor,
    cfg: HNRConfig,
    *,
    max_per_ray: int | None = None,
) -> RaySamples:
    """The kept samples that :func:`render_feature_rays` evaluates (its sampling stage).

    Args:
        cloud: from :func:`prepare_cloud`.
        origins, directions: ``[n_rays, 3]`` in the cloud's dtype.
        max_per_ray: cap on kept samples per ray (None = all).

    Returns:
        :class:`hnr_taichi.ops.RaySamples`: ``positions [n_samples, 3]`` are the queries of the
        renderer's ``radius_knn(cloud.grid, positions, cfg.k_neighbors, cfg.knn_radius)``.
    """
    return _sample_rays(cloud, origins, directions, cfg, max_per_ray, None)


def _composite(sigma, values, samples, timer, dtype) -> tuple:
    with stage(timer, "composite"):
        out = composite(
            sigma.to(dtype),
            values.to(dtype),
            samples.delta,
            samples.ray_indices,
            samples.n_rays,
            t=samples.t,
        )
    return out


def _feature_values(
    cloud: PreparedCloud,
    samples: RaySamples,
    headings: torch.Tensor,
    idx: torch.Tensor,
    encoder: NeighborEncoder,
    mlp: FeatureMLP,
    cfg: HNRConfig,
    tables,
    bf16: bool,
    timer: StageTimer | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """MLP_feature over ``samples`` in chunks: ``values``, ``sigma [n_samples]``.

    ``headings [n_samples]`` and ``idx [n_samples, K]`` belong to the samples; ``tables`` are
    the fused tables of the cloud (None = the explicit encoder path). The values are the
    latents ``[n_samples, D]`` on the explicit path and, on the fused path, the last hidden
    layer ``[n_samples, width]``: the latent is affine in it, so the rays composite the
    hidden layer and :func:`_latents` applies the output rows once per ray (exact, and ``D /
    width`` times less work and memory for the output layer and the compositing).
    """
    device = cloud.positions.device
    latents, sigmas = [], []
    for lo, hi in _chunks(samples.t.shape[0], cfg.mlp_chunk):
        pos, head, nb_idx = samples.positions[lo:hi], headings[lo:hi], idx[lo:hi]
        pre = _first_layer(cloud, encoder, mlp.input, tables, pos, head, nb_idx, bf16, timer)
        with stage(timer, "mlp"), _autocast(device, bf16):
            r, s = mlp.head(pre) if tables is None else mlp.hidden_head(pre)
        latents.append(r)
        sigmas.append(s)
    latent = latents[0] if len(latents) == 1 else torch.cat(latents)
    sigma = sigmas[0] if len(sigmas) == 1 else torch.cat(sigmas)
    return latent, sigma


def _latents(
    mlp: FeatureMLP,
    values: torch.Tensor,
    opacity: torch.Tensor,
    folded: bool,
    bf16: bool,
    timer: StageTimer | None,
) -> torch.Tensor:
    """The rays' latents ``[n_rays, D]`` from the composited values of :func:`_feature_values`
    and the rays' opacity (their weights' sum): the values as they are, or (``folded``: the
    fused path's hidden layer) through the output rows."""
    if not folded:
        return values
    with stage(timer, "mlp"), _autocast(values.device, bf16):
        latents = mlp.latent_of(values, opacity)
    return latents.to(values.dtype)


def check_early_termination(early_termination: object, termination_round: object) -> None:
    """Validate the early-termination arguments of :func:`render_feature_rays`.

    Raises:
        TypeError / ValueError: ``early_termination`` is not None or a number in (0, 1), or
            ``termination_round`` is not an int >= 1.
    """
    if early_termination is not None:
        checks.number(
            "early_termination",
            early_termination,
            above=0.0,
            below=1.0,
            what="None or a transmittance threshold in (0, 1)",
        )
    checks.integer(
        "termination_round",
        termination_round,
        minimum=1,
        what="an int >= 1 (samples per ray per round)",
        wrong_type=ValueError,
    )


def _check_inference_only(cloud: PreparedCloud, *modules: torch.nn.Module) -> None:
    if not torch.is_grad_enabled():
        return
    needs_grad = cloud.features.requires_grad or any(
        p.requires_grad for m in modules for p in m.parameters()
    )
    if needs_grad:
        raise ValueError(
            "early_termination: expected inference (torch.no_grad() or torch.inference_mode(), "
            "or parameters with requires_grad=False), got grad mode on with parameters that "
            "require grad; early termination drops samples, so its gradients would be those "
            "of a truncated sum"
        )


def render_feature_rays(
    cloud: PreparedCloud,
    origins: torch.Tensor,
    directions: torch.Tensor,
    encoder: NeighborEncoder,
    mlp: FeatureMLP,
    cfg: HNRConfig,
    *,
    bf16: bool = False,
    max_per_ray: int | None = None,
    fused: bool = True,
    early_termination: float | None = None,
    termination_round: int = 16,
    timer: StageTimer | None = None,
) -> RayRender:
    """Region features of rays: ``R = sum_n tau_n (1 - exp(-sigma_n Delta_n)) r_n``.

    Args:
        cloud: from :func:`prepare_cloud`.
        origins: ``[n_rays, 3]`` in the cloud's dtype.
        directions: ``[n_rays, 3]`` (normalised inside ``sample_rays``).
        encoder, mlp: the neighbour encoder and MLP_feature.
        bf16: run the encoder and MLP under ``torch.autocast(bfloat16)``; compositing stays in
            the cloud's dtype.
        max_per_ray: cap on kept samples per ray (None = all; the authors' code uses 8).
        fused: evaluate the encoder and the MLP's input layer through
            :mod:`hnr_taichi.model.fused` and composite the MLP's last hidden layer, applying
            the latent's output rows once per ray (both exact, much cheaper); False = the
            explicit path.
        early_termination: None = every kept sample goes through the MLP. A threshold in
            (0, 1) = early ray termination (inference only): the kept samples of each ray are
            evaluated front to back, ``termination_round`` per ray per round (neighbours, MLP,
            compositing), and a ray whose transmittance has fallen below the threshold is
            dropped before the next round. Each ray's result differs from the exact one by at
            most ``T_drop * max |r_n|`` (values), ``T_drop * far`` (depth) and ``T_drop``
            (opacity), with ``T_drop < early_termination`` its transmittance when dropped.
        termination_round: samples per ray per round of early termination.
        timer: optional :class:`StageTimer`.

    Returns:
        :class:`RayRender` with ``values [n_rays, D]``; ``n_samples`` counts the samples that
        went through the MLP. Differentiable w.r.t. the encoder and MLP parameters and the
        cloud features (not with ``early_termination``). Rays with no kept sample give zeros.

    Raises:
        ValueError: ``early_termination`` is given while grad mode is on and the encoder, the
            MLP or the cloud features require grad.
    """
    check_early_termination(early_termination, termination_round)
    dtype = cloud.positions.dtype
    device = cloud.positions.device
    if early_termination is not None:
        if cfg.densest_per_ray is not None:
            raise ValueError(
                "early_termination: expected None with cfg.densest_per_ray set (the densest "
                "samples are chosen after the neighbour search of every sample), got "
                f"{early_termination!r} with densest_per_ray={cfg.densest_per_ray}"
            )
        _check_inference_only(cloud, encoder, mlp)
        samples = _sample_rays(cloud, origins, directions, cfg, max_per_ray, timer)
    else:
        samples, nb, headings = _sample(cloud, origins, directions, cfg, max_per_ray, timer)
    tables = None
    if fused:
        with stage(timer, "mlp"), _autocast(device, bf16):
            tables = fused_tables(encoder, mlp.input, cloud.features, cfg.k_neighbors)
    if early_termination is not None:
        return _render_in_rounds(
            cloud,
            samples,
            ray_headings(directions),
            encoder,
            mlp,
            cfg,
            tables,
            bf16,
            float(early_termination),
            termination_round,
            timer,
        )
    latent, sigma = _feature_values(
        cloud, samples, headings, nb.idx, encoder, mlp, cfg, tables, bf16, timer
    )
    out = _composite(sigma, latent, samples, timer, dtype)
    values = _latents(mlp, out.values, out.opacity, tables is not None, bf16, timer)
    return RayRender(values, out.depth, out.opacity, samples.t.shape[0])


def _render_in_rounds(
    cloud: PreparedCloud,
    samples: RaySamples,
    ray_heading: torch.Tensor,
    encoder: NeighborEncoder,
    mlp: FeatureMLP,
    cfg: HNRConfig,
    tables,
    bf16: bool,
    threshold: float,
    per_round: int,
    timer: StageTimer | None,
) -> RayRender:
    """Early ray termination over packed ``samples`` (``ray_heading [n_rays]``).

    Round j evaluates the samples of rank ``j * per_round .. (j + 1) * per_round - 1`` of every
    live ray, composites them on their own (transmittance restarting at 1), and adds them to
    the running result scaled by the ray's transmittance before the round:
    ``T_ray * sum_i T'_i (1 - exp(-sigma_i delta_i)) v_i`` with ``T_ray T'_i`` the exact
    transmittance of sample i. ``T_ray`` is kept as the optical depth ``sum sigma delta``.
    """
    dtype = cloud.positions.dtype
    device = cloud.positions.device
    n_rays, n = samples.n_rays, samples.t.shape[0]
    ri = samples.ray_indices
    with stage(timer, "sampling"):
        counts = torch.bincount(ri, minlength=n_rays)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(n, device=device) - starts[ri]
    channels = cfg.feature_dim if tables is None else mlp.output.in_features
    values = torch.zeros(n_rays, channels, dtype=dtype, device=device)
    depth = torch.zeros(n_rays, dtype=dtype, device=device)
    opacity = torch.zeros(n_rays, dtype=dtype, device=device)
    optical = torch.zeros(n_rays, dtype=dtype, device=device)  # sum sigma delta so far
    live = counts > 0
    evaluated = 0
    n_rounds = -(-int(counts.max()) // per_round) if n > 0 else 0
    for j in range(n_rounds):
        with stage(timer, "sampling"):
            pick = (rank >= j * per_round) & (rank < (j + 1) * per_round) & live[ri]
            sel = pick.nonzero(as_tuple=True)[0]
        if sel.numel() == 0:
            break
        part = RaySamples(
            ri[sel], samples.t[sel], samples.delta[sel], samples.positions[sel], n_rays
        )
        with stage(timer, "knn"):
            nb = radius_knn(cloud.grid, part.positions, cfg.k_neighbors, cfg.knn_radius)
        latent, sigma = _feature_values(
            cloud,
            part,
            ray_heading[part.ray_indices],
            nb.idx,
            encoder,
            mlp,
            cfg,
            tables,
            bf16,
            timer,
        )
        sigma = sigma.to(dtype)
        out = _composite(sigma, latent, part, timer, dtype)
        with stage(timer, "composite"):
            trans = torch.exp(-optical)
            values += trans[:, None] * out.values
            depth += trans * out.depth
            opacity += trans * out.opacity
            optical.index_add_(0, part.ray_indices, sigma * part.delta)
            live &= torch.exp(-optical) >= threshold
        evaluated += int(sel.numel())
    values = _latents(mlp, values, opacity, tables is not None, bf16, timer)
    return RayRender(values, depth, opacity, evaluated)


def _rgb_inputs(
    rgb: PreparedRGBCloud,
    positions: torch.Tensor,
    headings: torch.Tensor,
    cfg: HNRConfig,
) -> torch.Tensor:
    """``[n, n_rgb, 7]``: colour, rotated relative position / radius, valid flag (zeros for a
    missing point), in one pass (:func:`gather_relative`)."""
    nb = radius_knn(rgb.grid, positions, cfg.rgb_neighbors, cfg.rgb_radius)
    scale = 1.0 / cfg.rgb_radius
    return gather_relative(rgb.positions, rgb.colours, nb.idx, positions, headings, scale)


def render_rgbd_rays(
    cloud: PreparedCloud,
    rgb: PreparedRGBCloud,
    origins: torch.Tensor,
    directions: torch.Tensor,
    encoder: NeighborEncoder,
    mlp: RGBDMLP,
    cfg: HNRConfig,
    *,
    bf16: bool = False,
    max_per_ray: int | None = None,
    fused: bool = True,
    timer: StageTimer | None = None,
) -> RayRender:
    """Colour and depth of rays through MLP_rgbd: samples where the feature cloud is within
    R_hat, K nearest features plus ``rgb_neighbors`` nearest RGB points within ``rgb_radius``.

    Returns :class:`RayRender` with ``values [n_rays, 3]`` (colour in [0, 1]) and the expected
    ray distance as depth (0 on empty rays).
    """
    dtype = cloud.positions.dtype
    device = cloud.positions.device
    samples, nb, headings = _sample(cloud, origins, directions, cfg, max_per_ray, timer)
    n = samples.t.shape[0]
    tables = None
    if fused:
        with stage(timer, "mlp"), _autocast(device, bf16):
            tables = fused_tables(encoder, mlp.feature_input, cloud.features, cfg.k_neighbors)
    colours, sigmas = [], []
    for lo, hi in _chunks(n, cfg.mlp_chunk):
        pos, head, idx = samples.positions[lo:hi], headings[lo:hi], nb.idx[lo:hi]
        pre = _first_layer(cloud, encoder, mlp.feature_input, tables, pos, head, idx, bf16, timer)
        with stage(timer, "rgb_neighbors"):
            rgb_in = _rgb_inputs(rgb, pos, head, cfg)
        with stage(timer, "mlp"), _autocast(device, bf16):
            c, s = mlp.head(pre, rgb_in)
        colours.append(c)
        sigmas.append(s)
    colour = colours[0] if len(colours) == 1 else torch.cat(colours)
    sigma = sigmas[0] if len(sigmas) == 1 else torch.cat(sigmas)
    out = _composite(sigma, colour, samples, timer, dtype)
    return RayRender(out.values, out.depth, out.opacity, n)
