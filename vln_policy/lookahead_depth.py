"""Waypoints on HNR's predicted depth: what the HNR-lookahead variant's lookahead nodes rest on.

`evaluate_lookahead_depth`: for each episode, the agent "observes" real panoramas at the first
``observed`` nodes of the reference path (headings along the path, the agent's 112 px views),
lifts them into a feature cloud and an RGB cloud as `LookaheadAgent` does, and predicts the
panorama at the next, unvisited node. The waypoint predictor then runs on several depth sources
of that panorama and its candidates are scored against the occupancy grid's navigable openings
there (the predictor's training targets; `vln_policy.waypoints.waypoint_recall`):

- ``real``: the real depth (the ground-truth-lookahead variant's input); ``real_16``: it
  area-downsized to 16 x 16; ``real_16_up``: that bilinear to ``upsample``;
- ``rgbd_R``: HNR's RGB-D branch at R x R per view, bilinear to ``upsample`` (the agent's
  default is R = 12, 64);
- ``feature_7x7``: the feature branch's 7 x 7 region depth, bilinear to ``upsample``;
- ``feature_7x7_nearest16``: the same, nearest to 16 x 16 (the agent before the RGB-D branch).

Also the mean absolute depth error of each rendered source against the real depth at the same
resolution (pixels with a return), split by whether a pixel's true surface point lies within
``coverage_radius`` of an observed feature (`hnr_taichi.hnr_eval.observed_cells`: what HNR can
render from the observations, against what it must infer), and the seconds per predicted
panorama. The command line is
`vln_policy.cli.lookahead_depth` (``scripts/eval_lookahead_depth.py``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks, geometry

__all__ = ["evaluate_lookahead_depth"]


def _heading(a: np.ndarray, b: np.ndarray) -> float:
    d = np.asarray(b, np.float64)[:2] - np.asarray(a, np.float64)[:2]
    return float(math.atan2(d[1], d[0]))


def evaluate_lookahead_depth(
    episodes: Sequence,
    world_for,
    clip,
    hnr,
    waypoints,
    *,
    observed: int = 2,
    resolutions: Sequence[int] = (12,),
    upsample: int = 64,
    view_resolution: int = 112,
    coverage_radius: float = 0.5,
) -> dict:
    """The comparison above on ``episodes`` (those with more than ``observed`` path nodes);
    ``world_for(episode)`` gives its `World`. Returns the JSON-ready summary."""
    from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
    from hnr_taichi.hnr_eval import observed_cells
    from vln_policy.agent import AgentConfig, lift_observation
    from vln_policy.waypoints import free_distances, waypoint_recall, waypoint_targets

    if observed < 1:
        raise ValueError(f"observed: expected an int >= 1, got {observed!r}")
    checks.number("coverage_radius", coverage_radius, above=0, wrong_type=ValueError)
    side = AgentConfig().rgb_points_per_side
    hits: dict[str, list[int]] = {}
    errors: dict[str, list[float]] = {}
    seconds: dict[str, list[float]] = {}
    n_used = 0

    def score(name: str, depth: torch.Tensor, free: torch.Tensor) -> None:
        pred = waypoints.predict(depth.float(), max_candidates=5, threshold=0.3)
        tgt = waypoint_targets(free)
        rec = waypoint_recall(pred.angles, pred.mask, tgt.angles, tgt.mask)
        h = hits.setdefault(name, [0, 0, 0, 0])
        h[0] += rec.n_hit
        h[1] += rec.n_total
        h[2] += int(pred.mask.sum())
        h[3] += 1

    # per source: [sum |error| observed, observed pixels, sum |error| unobserved, pixels]
    split: dict[str, list[float]] = {}

    def error(name: str, depth: torch.Tensor, real: torch.Tensor, poses: torch.Tensor) -> None:
        ref = F.interpolate(real, size=depth.shape[-2:], mode="area")
        valid = ref > 0
        err = (depth - ref).abs()
        errors.setdefault(name, []).append(float(err[valid].mean()))
        r, c = depth.shape[-2:]
        # the surface points of the reference depth at this resolution (area-averaged, as the
        # error is measured; any resolution, not only divisors of the view's side)
        near, _ = observed_cells(cloud, ref[0], poses, (int(r), int(c)), coverage_radius)
        near = near.reshape(valid.shape) & valid
        far = valid & ~near
        acc = split.setdefault(name, [0.0, 0.0, 0.0, 0.0])
        acc[0] += float(err[near].sum())
        acc[1] += float(near.sum())
        acc[2] += float(err[far].sum())
        acc[3] += float(far.sum())

    for ep in episodes:
        path = np.asarray(ep.reference_path, np.float64)
        if len(path) <= observed:
            continue
        world = world_for(ep)
        cloud, rgb = None, RGBPointCloud.empty()
        for t in range(observed):
            h = _heading(path[t], path[t + 1])
            pano = world.render_panorama(path[t], h, resolution=view_resolution, ids=False)
            grid = clip.encode_views(torch.from_numpy(pano.rgb)).grid
            cloud = cloud if cloud is not None else FeatureCloud.empty(int(grid.shape[-1]))
            lift_observation(cloud, rgb, grid, pano.rgb, pano.depth, path[t], h, t, side)
        target = path[observed]
        h = _heading(path[observed - 1], target)
        free = torch.from_numpy(free_distances(world, target[None], np.array([h])))
        real = world.render_panorama(target, h, resolution=view_resolution, ids=False).depth
        real_t = torch.from_numpy(real)[None].float()
        score("real", real_t, free)
        real16 = F.interpolate(real_t, size=(16, 16), mode="area")
        score("real_16", real16, free)
        score("real_16_up", F.interpolate(real16, size=(upsample, upsample), mode="bilinear"), free)
        prepared = hnr.prepare(cloud)
        pos, hd = torch.as_tensor(target)[None], torch.tensor([h])
        poses = geometry.panorama_poses(pos, hd)[0]
        with torch.no_grad():
            t0 = time.perf_counter()
            out = hnr.render_panoramas(prepared, pos, hd)
            seconds.setdefault("feature_7x7", []).append(time.perf_counter() - t0)
            d7 = out.depth.float()
            error("feature_7x7", d7, real_t, poses)
            score(
                "feature_7x7", F.interpolate(d7, size=(upsample, upsample), mode="bilinear"), free
            )
            score("feature_7x7_nearest16", F.interpolate(d7, size=(16, 16), mode="nearest"), free)
            for r in resolutions:
                t0 = time.perf_counter()
                d = hnr.render_rgbd(prepared, rgb, poses, resolution=r).depth.float()[None]
                seconds.setdefault(f"rgbd_{r}", []).append(time.perf_counter() - t0)
                error(f"rgbd_{r}", d, real_t, poses)
                up = F.interpolate(d, size=(upsample, upsample), mode="bilinear")
                score(f"rgbd_{r}", up, free)
        n_used += 1
    rows = {}
    for name, (n_hit, n_total, n_cand, n_pano) in hits.items():
        rows[name] = {
            "recall": n_hit / n_total if n_total else None,
            "n_hit": n_hit,
            "n_total": n_total,
            "candidates_per_panorama": n_cand / max(n_pano, 1),
            "depth_l1_m": float(np.mean(errors[name])) if name in errors else None,
            **_split_row(split.get(name)),
            "seconds_per_panorama": float(np.median(seconds[name])) if name in seconds else None,
        }
    return {
        "n_panoramas": n_used,
        "observed": observed,
        "upsample": upsample,
        "coverage_radius_m": coverage_radius,
        "rows": rows,
    }


def _split_row(acc: list[float] | None) -> dict:
    """The depth error of a source's observed and unobserved pixels (pooled over pixels)."""
    if acc is None:
        return {}
    obs_sum, obs_n, far_sum, far_n = acc
    return {
        "depth_l1_observed_m": obs_sum / obs_n if obs_n else None,
        "depth_l1_unobserved_m": far_sum / far_n if far_n else None,
        "observed_pixel_fraction": obs_n / (obs_n + far_n) if obs_n + far_n else None,
    }
