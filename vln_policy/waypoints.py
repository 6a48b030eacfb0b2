"""Depth-only waypoint predictor (ETPNav / CWP style): 12 depth views -> 120 x 12 heatmap -> NMS.

Conventions (pinned by tests/test_waypoints.py):

- Input: 12 depth views ``[batch, 12, H, W]`` in metres (0 = no return, NaN and inf count as
  no return too; values clipped to ``[0, max_depth]`` = ``[0, 10]``), HFOV 90 deg; view ``k``
  looks at ``heading + k * 30 deg`` (counter-clockwise), as everywhere in the project.
- Heatmap: ``[batch, 120, 12]``. Angle bin ``a`` is the direction ``heading + a * 3 deg``
  (counter-clockwise; bin ``a`` covers ``[a * 3 - 1.5, a * 3 + 1.5)`` deg), so view ``k`` is
  centred on angle bin ``10 * k``. Distance bin ``j`` is ``(j + 1) * 0.25`` m, 0.25 .. 3.0 m.
- Candidates from `nms_waypoints`: angle in radians relative to the heading, in
  ``[0, 2 pi)``, counter-clockwise; distance in metres; score (the heatmap value).

Architecture: a small CNN depth encoder shared by the 12 views (input: depth / max_depth and a
"has return" channel) gives one token per view; a transformer over the 12 view tokens whose
attention has a learned bias per head and *circular view offset* ``(j - i) mod 12`` (so the
model is exactly equivariant to rotating the panorama by whole views: rolling the views by
``s`` rolls the heatmap by ``10 s`` angle bins); a linear head turns view token ``k`` into the
``10 x 12`` logits of the angle bins ``10 k - 5 .. 10 k + 4`` it faces.

Training targets (`waypoint_targets`) come from the per-angle *free distance* ``[batch, 120]``
(how far the agent can travel along each angle bin's direction before hitting an obstacle;
the caller computes it from the occupancy grid): openings are circular local maxima of the
free distance (plateaus give their centre, wide plateaus several evenly spaced peaks), placed
at ``min(free - clearance, 3 m)``, and blurred with a Gaussian in angle (wrapping) and distance.

Example::

    net = WaypointPredictor(WaypointPredictorConfig())
    logits = net(depth)                              # depth: [batch, 12, H, W] -> [batch, 120, 12]
    cands = nms_waypoints(torch.sigmoid(logits), threshold=0.3)
    cands.candidates(0)                              # [(angle_rad, distance_m, score), ...]
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hnr_taichi import checks
from hnr_taichi.checkpoint import load_checkpoint, save_checkpoint
from hnr_taichi.geometry import N_VIEWS

__all__ = [
    "WAYPOINT_MODEL_NAME",
    "WaypointPredictorConfig",
    "WaypointPredictor",
    "WaypointCandidates",
    "WaypointTargets",
    "WaypointRecall",
    "angle_bin_radians",
    "distance_bin_metres",
    "nms_waypoints",
    "waypoint_targets",
    "waypoint_loss",
    "waypoint_recall",
    "save_waypoint_predictor",
    "load_waypoint_predictor",
    "free_distances",
    "occupancy_waypoints",
]

logger = logging.getLogger(__name__)

WAYPOINT_MODEL_NAME = "waypoint_predictor"

N_ANGLES = 120
N_DISTANCES = 12
DISTANCE_STEP = 0.25


@dataclass(frozen=True)
class WaypointPredictorConfig:
    """Configuration of a `WaypointPredictor` (the heatmap layout is fixed: 120 x 12)."""

    hidden_size: int = 128  # width of the view tokens and the transformer
    n_layers: int = 2  # transformer layers over the 12 view tokens
    n_heads: int = 4  # attention heads (must divide hidden_size)
    dropout: float = 0.0  # dropout in the transformer
    cnn_channels: tuple[int, ...] = (16, 32, 64, 64)  # channels of the stride-2 conv stages
    max_depth: float = 10.0  # depth is clipped to [0, max_depth] and divided by it

    def __post_init__(self) -> None:
        for name, low in (("hidden_size", 1), ("n_layers", 0), ("n_heads", 1)):
            value = checks.integer(name, getattr(self, name), minimum=low, wrong_type=ValueError)
            object.__setattr__(self, name, value)
        checks.divisor("n_heads", self.n_heads, "hidden_size", self.hidden_size)
        checks.number("dropout", self.dropout, minimum=0, below=1, wrong_type=ValueError)
        channels = tuple(self.cnn_channels)
        if not channels:
            raise ValueError("cnn_channels: expected at least one stage, got ()")
        channels = tuple(
            checks.integer("cnn_channels", c, minimum=1, wrong_type=ValueError) for c in channels
        )
        object.__setattr__(self, "cnn_channels", channels)  # lists (from a checkpoint) -> tuple
        checks.number("max_depth", self.max_depth, above=0, wrong_type=ValueError)


def angle_bin_radians(n_angles: int = N_ANGLES) -> torch.Tensor:
    """Direction of each angle bin relative to the heading: ``[n_angles]`` rad, ``a * 2 pi / n``."""
    return torch.arange(n_angles, dtype=torch.float32) * (2.0 * math.pi / n_angles)


def distance_bin_metres(n_distances: int = N_DISTANCES) -> torch.Tensor:
    """Distance of each distance bin: ``[n_distances]`` metres, ``(j + 1) * 0.25``."""
    return (torch.arange(n_distances, dtype=torch.float32) + 1.0) * DISTANCE_STEP


# ----------------------------------------------------------------------------- model


class _CircularViewAttentionLayer(nn.Module):
    """Pre-norm transformer layer whose attention bias depends on the circular view offset."""

    def __init__(self, hidden: int, heads: int, n_views: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.n_views = n_views
        self.norm1 = nn.LayerNorm(hidden)
        self.attn = nn.MultiheadAttention(hidden, heads, dropout=dropout, batch_first=True)
        self.offset_bias = nn.Parameter(torch.zeros(heads, n_views))
        self.norm2 = nn.LayerNorm(hidden)
        self.ffn = nn.Sequential(
            nn.Linear(hidden, 2 * hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(2 * hidden, hidden),
        )
        self.drop = nn.Dropout(dropout)
        idx = torch.arange(n_views)
        self.register_buffer("offsets", (idx[None, :] - idx[:, None]) % n_views, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[0]
        bias = self.offset_bias[:, self.offsets]  # [heads, 12, 12]
        bias = (
            bias.unsqueeze(0).expand(batch, -1, -1, -1).reshape(batch * self.heads, *bias.shape[1:])
        )
        h = self.norm1(x)
        h, _ = self.attn(h, h, h, attn_mask=bias.to(h.dtype), need_weights=False)
        x = x + self.drop(h)
        return x + self.drop(self.ffn(self.norm2(x)))


class WaypointPredictor(nn.Module):
    """Depth-only waypoint predictor: ``[batch, 12, H, W]`` depth -> ``[batch, 120, 12]`` logits.

    Differentiable in its parameters (the depth input too). Any ``H, W >= 2 **
    len(cnn_channels)`` works (the CNN ends with adaptive pooling); 64 x 64 (HNR's rendered
    depth) and 224 x 224 (the simulator's) are typical.
    """

    def __init__(self, config: WaypointPredictorConfig | None = None) -> None:
        super().__init__()
        config = WaypointPredictorConfig() if config is None else config
        if not isinstance(config, WaypointPredictorConfig):
            raise TypeError(
                f"config: expected WaypointPredictorConfig, got {type(config).__name__}"
            )
        self.config = config
        layers: list[nn.Module] = []
        c_in = 2
        for c in config.cnn_channels:
            layers += [
                nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=1),
                nn.GroupNorm(1, c),
                nn.ReLU(inplace=True),
            ]
            c_in = c
        layers.append(nn.AdaptiveAvgPool2d((4, 4)))
        self.cnn = nn.Sequential(*layers)
        self.token = nn.Sequential(
            nn.Flatten(), nn.Linear(c_in * 16, config.hidden_size), nn.LayerNorm(config.hidden_size)
        )
        self.layers = nn.ModuleList(
            _CircularViewAttentionLayer(config.hidden_size, config.n_heads, N_VIEWS, config.dropout)
            for _ in range(config.n_layers)
        )
        self.norm = nn.LayerNorm(config.hidden_size)
        self.per_view = N_ANGLES // N_VIEWS
        self.head = nn.Linear(config.hidden_size, self.per_view * N_DISTANCES)
        # start from a sparse heatmap (sigmoid = 0.01 everywhere), as in focal-loss detectors:
        # otherwise the first steps are spent pushing the background down
        nn.init.constant_(self.head.bias, math.log(0.01 / 0.99))

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """Heatmap logits.

        Args:
            depth: ``[batch, 12, H, W]`` metres (0 = no return; NaN and inf are read as no
                return too); clipped to ``[0, max_depth]``.

        Returns:
            ``[batch, 120, 12]`` logits; ``sigmoid`` gives the heatmap.
        """
        if not isinstance(depth, torch.Tensor):
            raise TypeError(f"depth: expected a torch.Tensor, got {type(depth).__name__}")
        if depth.ndim != 4 or depth.shape[1] != N_VIEWS:
            raise ValueError(
                f"depth: expected shape [batch, {N_VIEWS}, H, W], got {list(depth.shape)}"
            )
        min_size = 2 ** len(self.config.cnn_channels)
        if depth.shape[2] < min_size or depth.shape[3] < min_size:
            raise ValueError(
                f"depth: expected H, W >= {min_size}, got {depth.shape[2]} x {depth.shape[3]}"
            )
        batch, n_views, h, w = depth.shape
        d = torch.nan_to_num(depth.float(), nan=0.0, posinf=0.0, neginf=0.0)
        d = d.clamp(0.0, self.config.max_depth)
        x = torch.stack([d / self.config.max_depth, (d > 0).float()], dim=2)
        tokens = self.token(self.cnn(x.reshape(batch * n_views, 2, h, w)))
        tokens = tokens.reshape(batch, n_views, -1)
        for layer in self.layers:
            tokens = layer(tokens)
        logits = self.head(self.norm(tokens))  # [batch, 12, 10 * 12]
        # view k's row j is angle bin 10 k + j - 5: roll so that index = angle bin
        logits = logits.reshape(batch, N_ANGLES, N_DISTANCES)
        return torch.roll(logits, shifts=-(self.per_view // 2), dims=1)

    @torch.no_grad()
    def predict(
        self,
        depth: torch.Tensor,
        *,
        max_candidates: int = 5,
        threshold: float = 0.3,
        angle_window: int = 7,
        distance_window: int = 5,
    ) -> WaypointCandidates:
        """Heatmap (sigmoid of `forward`) and `nms_waypoints` in one call (no gradients)."""
        return nms_waypoints(
            torch.sigmoid(self(depth)),
            max_candidates=max_candidates,
            threshold=threshold,
            angle_window=angle_window,
            distance_window=distance_window,
        )


# ----------------------------------------------------------------------------- NMS


class WaypointCandidates(NamedTuple):
    """Candidates from `nms_waypoints`, padded to ``max_candidates`` (best first).

    Attributes:
        angles: ``[batch, k]`` rad relative to the heading, ``[0, 2 pi)``, counter-clockwise.
        distances: ``[batch, k]`` metres.
        scores: ``[batch, k]`` heatmap values (``-inf`` at padding).
        mask: ``[batch, k]`` bool, True for real candidates.
        angle_bins: ``[batch, k]`` int64 angle bin (-1 at padding).
        distance_bins: ``[batch, k]`` int64 distance bin (-1 at padding).
    """

    angles: torch.Tensor
    distances: torch.Tensor
    scores: torch.Tensor
    mask: torch.Tensor
    angle_bins: torch.Tensor
    distance_bins: torch.Tensor

    def candidates(self, index: int) -> list[tuple[float, float, float]]:
        """``[(angle_rad, distance_m, score), ...]`` of batch element ``index``, best first."""
        keep = self.mask[index]
        return [
            (float(a), float(d), float(s))
            for a, d, s in zip(
                self.angles[index][keep].tolist(),
                self.distances[index][keep].tolist(),
                self.scores[index][keep].tolist(),
                strict=True,
            )
        ]


def nms_waypoints(
    heatmap: torch.Tensor,
    *,
    max_candidates: int = 5,
    threshold: float = 0.3,
    angle_window: int = 7,
    distance_window: int = 5,
) -> WaypointCandidates:
    """Greedy non-maximum suppression over a waypoint heatmap.

    Repeatedly takes the highest remaining cell (ties: the lowest flat index, angle-major) and
    suppresses every cell within ``angle_window // 2`` angle bins (circularly: bin 119 and bin
    0 are neighbours) and ``distance_window // 2`` distance bins of it. Stops after
    ``max_candidates`` picks or when the best remaining value is below ``threshold``.

    Args:
        heatmap: ``[batch, n_angles, n_distances]`` scores (e.g. ``sigmoid`` of the logits);
            not differentiated.
        max_candidates: at most this many candidates per element (5 in ETPNav).
        threshold: minimum score of a candidate.
        angle_window: full width of the suppression window in angle bins (odd, >= 1).
        distance_window: full width of the suppression window in distance bins (odd, >= 1).

    Returns:
        `WaypointCandidates` padded to ``max_candidates``.
    """
    if not isinstance(heatmap, torch.Tensor):
        raise TypeError(f"heatmap: expected a torch.Tensor, got {type(heatmap).__name__}")
    if heatmap.ndim != 3:
        raise ValueError(
            f"heatmap: expected shape [batch, n_angles, n_distances], got {list(heatmap.shape)}"
        )
    max_candidates = checks.integer(
        "max_candidates", max_candidates, minimum=1, wrong_type=ValueError
    )
    for name, value in (("angle_window", angle_window), ("distance_window", distance_window)):
        checks.integer(name, value, minimum=1, wrong_type=ValueError)
        if value % 2 == 0:
            raise ValueError(f"{name}: expected an odd window width, got {value}")
    checks.number("threshold", threshold, finite=False)
    batch, n_angles, n_dist = heatmap.shape
    device = heatmap.device
    h = heatmap.detach().float().clone()
    h = torch.nan_to_num(h, nan=-math.inf)
    ang = torch.arange(n_angles, device=device)
    dis = torch.arange(n_dist, device=device)
    a_half, d_half = angle_window // 2, distance_window // 2
    out_a = torch.full((batch, max_candidates), -1, dtype=torch.int64, device=device)
    out_d = torch.full_like(out_a, -1)
    out_s = torch.full((batch, max_candidates), -math.inf, device=device)
    rows = torch.arange(batch, device=device)
    for k in range(max_candidates):
        best, flat = h.reshape(batch, -1).max(dim=1)
        ok = best >= threshold
        a, d = flat // n_dist, flat % n_dist
        out_a[:, k] = torch.where(ok, a, -1)
        out_d[:, k] = torch.where(ok, d, -1)
        out_s[:, k] = torch.where(ok, best, torch.full_like(best, -math.inf))
        da = (ang[None, :] - a[:, None]) % n_angles
        da = torch.minimum(da, n_angles - da)  # circular distance in bins
        dd = (dis[None, :] - d[:, None]).abs()
        window = (da <= a_half)[:, :, None] & (dd <= d_half)[:, None, :]
        h[window & ok[:, None, None]] = -math.inf
        h[rows[~ok]] = -math.inf  # nothing above the threshold is left
    mask = out_a >= 0
    angles = torch.where(mask, out_a.float() * (2.0 * math.pi / n_angles), torch.zeros_like(out_s))
    distances = torch.where(mask, (out_d.float() + 1.0) * DISTANCE_STEP, torch.zeros_like(out_s))
    return WaypointCandidates(angles, distances, out_s, mask, out_a, out_d)


# ----------------------------------------------------------------------------- targets


class WaypointTargets(NamedTuple):
    """Training targets from `waypoint_targets`.

    Attributes:
        heatmap: ``[batch, 120, 12]`` target heatmap in ``[0, 1]`` (max of the Gaussians).
        angle_bins: ``[batch, n_max]`` int64 angle bin of each opening (-1 at padding).
        distances: ``[batch, n_max]`` metres of each opening's peak (0 at padding).
        mask: ``[batch, n_max]`` bool, True for real openings.
    """

    heatmap: torch.Tensor
    angle_bins: torch.Tensor
    distances: torch.Tensor
    mask: torch.Tensor

    @property
    def angles(self) -> torch.Tensor:
        """``[batch, n_max]`` rad of each opening (0 at padding), for `waypoint_recall`."""
        n_angles = self.heatmap.shape[1]
        return torch.where(self.mask, self.angle_bins.float() * (2.0 * math.pi / n_angles), 0.0)


def _opening_bins(peak: list[bool], max_run: int) -> list[int]:
    """Centre bins of the circular runs of True in ``peak``; runs longer than ``max_run``
    are split into ``ceil(len / max_run)`` equal parts, each giving its centre."""
    n = len(peak)
    if not any(peak):
        return []
    if all(peak):
        runs = [(0, n)]
    else:
        start = next(i for i in range(n) if not peak[i]) + 1  # begin just after a False
        runs = []
        i = 0
        while i < n:
            j = (start + i) % n
            if peak[j]:
                length = 0
                while length < n and peak[(j + length) % n]:
                    length += 1
                runs.append((j, length))
                i += length
            else:
                i += 1
    out = []
    for begin, length in runs:
        parts = max(1, math.ceil(length / max_run))
        for p in range(parts):
            lo = begin + p * length / parts
            hi = begin + (p + 1) * length / parts
            out.append(int(math.floor((lo + hi - 1) / 2.0)) % n)
    return sorted(out)


def waypoint_targets(
    free_distance: torch.Tensor,
    *,
    clearance: float = 0.25,
    min_distance: float = 0.5,
    peak_window: int = 5,
    max_opening_width: int = 20,
    sigma_angle: float = 2.0,
    sigma_distance: float = 1.0,
    n_distances: int = N_DISTANCES,
) -> WaypointTargets:
    """Target heatmap with peaks at the navigable openings of a free-distance profile.

    Rule, per element (``f = free_distance`` capped at ``3 m + clearance``):

    1. bin ``a`` is a *peak bin* when ``f[a] >= f[b]`` for every ``b`` within ``peak_window``
       bins of it (circularly) and the agent can go at least ``min_distance`` there,
       ``f[a] - clearance >= min_distance``;
    2. every circular run of consecutive peak bins is one opening at its centre (a run longer
       than ``max_opening_width`` bins, e.g. open space, is split into equal parts, one
       opening each; a full circle is a run starting at bin 0);
    3. an opening at angle bin ``a`` lies at distance ``r = min(free_distance[a] - clearance,
       3 m)``, i.e. fractional distance bin ``r / 0.25 - 1``;
    4. the heatmap is the maximum over openings of
       ``exp(-da^2 / (2 sigma_angle^2) - dj^2 / (2 sigma_distance^2))``, ``da`` the circular
       angle-bin offset and ``dj`` the distance-bin offset (so a peak on a bin centre is 1).

    Directions toward a room's corners are local maxima too, and count as openings when
    deep enough: like the doorways, the agent can walk there.

    Args:
        free_distance: ``[batch, n_angles]`` metres the agent can travel along each angle bin's
            direction (``heading + a * 360 / n_angles`` deg, counter-clockwise) before an
            obstacle; ``inf`` is allowed (no obstacle).
        clearance: metres kept from the obstacle (the agent's radius plus a margin).
        min_distance: openings shallower than this (after the clearance) are not navigable.
        peak_window: half width in bins of the local-maximum test.
        max_opening_width: longest run of peak bins that is one opening.
        sigma_angle: Gaussian width in angle bins.
        sigma_distance: Gaussian width in distance bins.
        n_distances: distance bins (12: 0.25 .. 3 m).

    Returns:
        `WaypointTargets`; its ``angles`` and ``mask`` are the ground-truth navigable
        directions for `waypoint_recall`.
    """
    if not isinstance(free_distance, torch.Tensor):
        raise TypeError(
            f"free_distance: expected a torch.Tensor, got {type(free_distance).__name__}"
        )
    if free_distance.ndim != 2 or free_distance.shape[1] < 1:
        raise ValueError(
            f"free_distance: expected shape [batch, n_angles], got {list(free_distance.shape)}"
        )
    checks.number("clearance", clearance, minimum=0, wrong_type=ValueError)
    checks.number("min_distance", min_distance, minimum=0, wrong_type=ValueError)
    peak_window = checks.integer("peak_window", peak_window, minimum=0, wrong_type=ValueError)
    max_opening_width = checks.integer(
        "max_opening_width", max_opening_width, minimum=1, wrong_type=ValueError
    )
    checks.number("sigma_angle", sigma_angle, above=0, wrong_type=ValueError)
    checks.number("sigma_distance", sigma_distance, above=0, wrong_type=ValueError)
    n_distances = checks.integer("n_distances", n_distances, minimum=1, wrong_type=ValueError)
    batch, n_angles = free_distance.shape
    device = free_distance.device
    max_range = n_distances * DISTANCE_STEP
    raw = torch.nan_to_num(free_distance.detach().float().cpu(), nan=0.0).clamp(min=0.0)
    f = raw.clamp(max=max_range + clearance)
    neighbours = torch.stack(
        [torch.roll(f, shifts=s, dims=1) for s in range(-peak_window, peak_window + 1)], dim=0
    )
    # a tolerance so that equal capped values count as a plateau
    is_peak = (f >= neighbours.max(dim=0).values - 1e-6) & (f - clearance >= min_distance)
    openings = [_opening_bins(row.tolist(), max_opening_width) for row in is_peak]
    n_max = max((len(o) for o in openings), default=0)
    angle_bins = torch.full((batch, n_max), -1, dtype=torch.int64)
    dists = torch.zeros(batch, n_max)
    for b, bins in enumerate(openings):
        for k, a in enumerate(bins):
            angle_bins[b, k] = a
            dists[b, k] = min(float(raw[b, a]) - clearance, max_range)
    mask = angle_bins >= 0
    ang = torch.arange(n_angles, dtype=torch.float32)
    dj = torch.arange(n_distances, dtype=torch.float32)
    da = (ang[None, None, :] - angle_bins.float()[:, :, None]) % n_angles
    da = torch.minimum(da, n_angles - da)  # [batch, n_max, n_angles]
    centre = dists / DISTANCE_STEP - 1.0  # fractional distance bin
    ddist = dj[None, None, :] - centre[:, :, None]  # [batch, n_max, n_distances]
    g = torch.exp(
        -(da[..., :, None] ** 2) / (2 * sigma_angle**2)
        - (ddist[..., None, :] ** 2) / (2 * sigma_distance**2)
    )  # [batch, n_max, n_angles, n_distances]
    g = torch.where(mask[:, :, None, None], g, torch.zeros_like(g))
    heatmap = g.amax(dim=1) if n_max else torch.zeros(batch, n_angles, n_distances)
    return WaypointTargets(
        heatmap.to(device), angle_bins.to(device), dists.to(device), mask.to(device)
    )


def waypoint_loss(logits: torch.Tensor, target: torch.Tensor, kind: str = "bce") -> torch.Tensor:
    """Heatmap loss: ``"bce"`` (binary cross-entropy with logits against the soft target) or
    ``"mse"`` (CWP: mean squared error of ``sigmoid(logits)`` and the target).

    Args:
        logits: ``[batch, 120, 12]`` from `WaypointPredictor` (differentiable).
        target: ``[batch, 120, 12]`` in ``[0, 1]`` (`WaypointTargets.heatmap`).

    Returns:
        Scalar mean loss.
    """
    if logits.shape != target.shape:
        raise ValueError(
            f"target: expected the shape of logits {list(logits.shape)}, got {list(target.shape)}"
        )
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype))
    if kind == "mse":
        return F.mse_loss(torch.sigmoid(logits), target.to(logits.dtype))
    raise ValueError(f"kind: expected 'bce' or 'mse', got {kind!r}")


# ----------------------------------------------------------------------------- recall


class WaypointRecall(NamedTuple):
    """Recall of navigable directions: ``recall = n_hit / n_total`` (NaN when ``n_total`` is 0)."""

    recall: float
    n_hit: int
    n_total: int


def waypoint_recall(
    pred_angles: torch.Tensor,
    pred_mask: torch.Tensor,
    gt_angles: torch.Tensor,
    gt_mask: torch.Tensor,
    tolerance_deg: float = 15.0,
) -> WaypointRecall:
    """Fraction of ground-truth navigable directions with a predicted candidate within
    ``tolerance_deg`` (circular angle difference, inclusive).

    Args:
        pred_angles: ``[batch, k]`` rad (e.g. `WaypointCandidates.angles`).
        pred_mask: ``[batch, k]`` bool, real predictions.
        gt_angles: ``[batch, m]`` rad (e.g. `WaypointTargets.angles`).
        gt_mask: ``[batch, m]`` bool, real ground-truth directions.
        tolerance_deg: the largest angular error that counts as a hit.
    """
    checks.number("tolerance_deg", tolerance_deg, minimum=0, wrong_type=ValueError)
    for name, t, ref in (
        ("pred_mask", pred_mask, pred_angles),
        ("gt_mask", gt_mask, gt_angles),
    ):
        if t.shape != ref.shape or t.ndim != 2:
            raise ValueError(
                f"{name}: expected a [batch, n] mask of shape {list(ref.shape)}, "
                f"got {list(t.shape)}"
            )
    if pred_angles.shape[0] != gt_angles.shape[0]:
        raise ValueError(
            f"gt_angles: expected batch {pred_angles.shape[0]} like pred_angles, "
            f"got {gt_angles.shape[0]}"
        )
    diff = (gt_angles[:, :, None] - pred_angles[:, None, :]).remainder(2 * math.pi)
    diff = torch.minimum(diff, 2 * math.pi - diff)
    close = (diff <= math.radians(tolerance_deg) + 1e-6) & pred_mask[:, None, :].bool()
    hit = close.any(dim=2) & gt_mask.bool()
    n_hit, n_total = int(hit.sum()), int(gt_mask.sum())
    return WaypointRecall(n_hit / n_total if n_total else math.nan, n_hit, n_total)


# ----------------------------------------------------------------------------- checkpoints


def save_waypoint_predictor(
    path: str | Path, model: WaypointPredictor, extra_state: dict | None = None
) -> Path:
    """Save ``model`` (config + state_dict, plus ``extra_state`` entries) as a
    ``"waypoint_predictor"`` checkpoint."""
    if not isinstance(model, WaypointPredictor):
        raise TypeError(f"model: expected WaypointPredictor, got {type(model).__name__}")
    state = {"model": model.state_dict(), **(extra_state or {})}
    return save_checkpoint(path, WAYPOINT_MODEL_NAME, model.config, state)


def load_waypoint_predictor(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> WaypointPredictor:
    """Load a `WaypointPredictor` saved by `save_waypoint_predictor` (eval mode).

    Raises ValueError (naming the file) for another model's checkpoint, a truncated or corrupted
    file (see `hnr_taichi.load_checkpoint`) or weights that do not fit the saved config.
    """
    ckpt = load_checkpoint(path, expected_model=WAYPOINT_MODEL_NAME, map_location=map_location)
    try:
        model = WaypointPredictor(WaypointPredictorConfig(**ckpt.config))
        model.load_state_dict(ckpt.state["model"])
    except (TypeError, ValueError, RuntimeError, KeyError) as exc:
        raise ValueError(
            f"checkpoint file {str(path)!r}: not a loadable waypoint predictor ({exc})"
        ) from exc
    return model.eval()


# ----------------------------------------------------------------------------- oracle


def free_distances(
    world: Any,
    positions: np.ndarray,
    headings: np.ndarray,
    n_angles: int = N_ANGLES,
    max_range: float = 3.25,
    step: float = 0.05,
) -> np.ndarray:
    """How far the agent can go along each angle bin before leaving the navigable floor.

    Args:
        world: the world (its occupancy grid decides).
        positions: ``[n, 3]`` floor points.
        headings: ``[n]`` radians; bin ``a`` is the direction ``heading + a * 2 pi / n_angles``.
        max_range: metres probed (3 m plus the targets' clearance).
        step: probe spacing in metres.

    Returns:
        ``[n, n_angles]`` float32 metres (``max_range`` where nothing blocks).
    """
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    h = np.asarray(headings, np.float64).reshape(-1)
    if len(h) != len(p):
        raise ValueError(f"headings: expected {len(p)} values (one per position), got {len(h)}")
    radii = np.arange(step, max_range + 1e-9, step)
    ang = h[:, None] + np.arange(n_angles) * (2.0 * math.pi / n_angles)  # [n, A]
    xy = (
        p[:, None, None, :2]
        + radii[None, None, :, None] * np.stack([np.cos(ang), np.sin(ang)], -1)[:, :, None, :]
    )  # [n, A, R, 2]
    ok = world.is_navigable(xy.reshape(-1, 2)).reshape(len(p), n_angles, len(radii))
    blocked = ~ok
    first = np.where(blocked.any(-1), blocked.argmax(-1), len(radii))  # index of first blocked
    free = np.where(first > 0, radii[np.maximum(first - 1, 0)], 0.0)
    free = np.where(first == len(radii), max_range, free)
    return free.astype(np.float32)


def occupancy_waypoints(
    world: Any,
    positions: np.ndarray,
    headings: np.ndarray,
    max_candidates: int = 5,
    threshold: float = 0.3,
) -> WaypointCandidates:
    """Waypoints from the occupancy grid (the predictor's training targets, then NMS): the
    oracle used when no trained waypoint predictor is available, and by the tests."""
    free = torch.from_numpy(free_distances(world, positions, headings))
    heat = waypoint_targets(free).heatmap
    return nms_waypoints(heat, max_candidates=max_candidates, threshold=threshold)
