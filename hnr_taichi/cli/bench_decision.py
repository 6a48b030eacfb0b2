"""Decision benchmark (``hnr-bench decision``): seconds per HNR-lookahead decision.

What one decision of the HNR-lookahead agent spends on HNR, measured on a real episode state:
a held-out house, ``--observed`` panoramas walked along a shortest path, CLIP-encoded (the
shipped synthetic CLIP by default) and lifted into the feature cloud and the RGB point cloud
exactly as the agent does (``vln_policy.agent.lift_observation``); then, timed, what the agent
does per decision for ``--candidates`` candidates: the cloud's grid (``prepare``), the 12
predicted views of every candidate (feature branch: rays, sampling, neighbours, MLP_feature,
compositing, view encoder), the panorama encoder, their depth from the RGB-D branch at
``--depth-resolution`` per view (stages prefixed ``rgbd/``), the bilinear upsampling to 64 x 64
and the waypoint predictor on it (the lookahead nodes).

One row per (sample selection, dtype): ``--caps none`` is the exact render; ``--caps C`` keeps
the first C kept samples of each ray and ``--densest C`` the C densest (the authors' density
proxy, 1 / sum of neighbour distances), in both branches. A selection changes what is
computed, so it only counts for a model trained with it (``hnr-pretrain --max-samples-per-ray``
or ``--densest-per-ray``); the rows report the cosine similarity of the
predicted views and the mean depth difference to the exact fp32 render, the check for pure
optimisations (cosine >= 0.999). Timings on a shared machine are noisy: compare ratios within
one run. JSON rows are written atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..files import atomic_write_json

__all__ = ["main"]


def _parse_caps(text: str) -> list[int | None]:
    caps: list[int | None] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if item == "none":
            caps.append(None)
            continue
        try:
            value = int(item)
        except ValueError:
            raise ValueError(f"--caps: expected 'none' or ints >= 1, got {item!r}") from None
        if value < 1:
            raise ValueError(f"--caps: expected 'none' or ints >= 1, got {item!r}")
        caps.append(value)
    if not caps:
        raise ValueError(f"--caps: expected at least one entry, got {text!r}")
    return caps


def episode_state(
    seed: int, n_rooms: int, n_observed: int, n_candidates: int, clip: str, rng_seed: int
) -> dict[str, Any]:
    """A held-out house, the clouds of ``n_observed`` panoramas along a shortest path and
    ``n_candidates`` navigable candidates 1.5 to 3 m from the last viewpoint."""
    from hnr_taichi.clip import ClipEncoder, load_clip
    from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
    from hnr_taichi.world import World
    from vln_policy.agent import lift_observation

    world = World.from_seed(seed, n_rooms=n_rooms)
    rng = np.random.default_rng(rng_seed)
    for _ in range(200):
        a, b = world.sample_navigable_point(rng, 2)
        path = world.shortest_path(a, b)
        length = float(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1).sum())
        if length >= 1.5 * n_observed:
            break
    else:
        raise RuntimeError(f"house seed {seed}: no path of {1.5 * n_observed} m found")
    seg = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    picks = [int(np.searchsorted(along, 1.5 * k)) for k in range(n_observed)]
    positions = path[np.minimum(picks, len(path) - 1)]
    encoder = ClipEncoder(load_clip(clip))
    cloud = FeatureCloud.empty(encoder.embed_dim)
    rgb_cloud = RGBPointCloud.empty()
    heading = 0.0
    for step, p in enumerate(positions):
        if step + 1 < len(positions):
            d = positions[step + 1] - p
            heading = float(np.arctan2(d[1], d[0]))
        pano = world.render_panorama(p, heading, resolution=224, ids=False)
        feats = encoder.encode_views(torch.from_numpy(pano.rgb))
        lift_observation(cloud, rgb_cloud, feats.grid, pano.rgb, pano.depth, p, heading, step)
    last = positions[-1]
    cands: list[np.ndarray] = []
    for _ in range(10_000):
        (q,) = world.sample_navigable_point(rng, 1)
        if 1.5 <= np.linalg.norm(q[:2] - last[:2]) <= 3.0:
            cands.append(q)
            if len(cands) == n_candidates:
                break
    if len(cands) < n_candidates:
        raise RuntimeError(f"house seed {seed}: found {len(cands)} of {n_candidates} candidates")
    cand = np.stack(cands)
    headings = np.arctan2(cand[:, 1] - last[1], cand[:, 0] - last[0])
    return {
        "world": world,
        "cloud": cloud,
        "rgb_cloud": rgb_cloud,
        "positions": torch.from_numpy(cand),
        "headings": torch.from_numpy(headings),
        "n_features": len(cloud),
        "n_rgb_points": len(rgb_cloud.positions),
        "clip_source": encoder.source,
    }


def _decision(model, waypoints, state, depth_resolution: int, timer) -> dict[str, Any]:
    from hnr_taichi.model.timing import stage

    with torch.no_grad():
        out = model.render_panoramas(
            state["cloud"],
            state["positions"],
            state["headings"],
            depth_resolution=depth_resolution,
            rgb_cloud=state["rgb_cloud"],
            timer=timer,
        )
        with stage(timer, "waypoints"):
            depth = F.interpolate(out.depth.float(), size=(64, 64), mode="bilinear")
            found = None if waypoints is None else waypoints.predict(depth, max_candidates=3)
    return {"views": out.views.float(), "depth": out.depth.float(), "waypoints": found}


def main(argv: list[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="hnr-bench decision", description=__doc__.split("\n")[0])
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="HNR checkpoint (default: shipped)"
    )
    parser.add_argument("--clip", default="synthetic", help="CLIP weights (load_clip spec)")
    parser.add_argument(
        "--waypoints",
        type=Path,
        default=None,
        help="waypoint predictor checkpoint (default: the shipped assets/policy/waypoints.pt)",
    )
    parser.add_argument("--house-seed", type=int, default=5000, help="held-out house seed")
    parser.add_argument("--n-rooms", type=int, default=4)
    parser.add_argument("--observed", type=int, default=5, help="panoramas observed so far")
    parser.add_argument("--candidates", type=int, default=4, help="candidates per decision")
    parser.add_argument("--depth-resolution", type=int, default=12, help="RGB-D side per view")
    parser.add_argument(
        "--caps", default="none,16,8", help="comma list: none or the first samples kept per ray"
    )
    parser.add_argument(
        "--densest",
        default="16,8",
        help="comma list (or ''): the densest samples kept per ray (density-proxy ranking)",
    )
    parser.add_argument("--dtypes", default="fp32,bf16", help="comma list: fp32, bf16")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_decision.json"))
    try:
        args = parser.parse_args(args_in)
        caps = [("first", c) for c in _parse_caps(args.caps)]
        if args.densest.strip():
            caps += [("densest", c) for c in _parse_caps(args.densest) if c is not None]
        dtypes = [d for d in args.dtypes.split(",") if d]
        bad = [d for d in dtypes if d not in ("fp32", "bf16")]
        if bad or not dtypes:
            raise ValueError(f"--dtypes: expected a comma list of fp32, bf16, got {args.dtypes!r}")
        for name in ("threads", "repeats", "observed", "candidates", "depth_resolution"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')}: expected an int >= 1")
    except ValueError as exc:
        print(f"hnr-bench decision: {exc}", file=sys.stderr)
        return 2

    torch.set_num_threads(args.threads)
    os.environ.setdefault("HNR_TAICHI_ARCH", "cpu")
    import hnr_taichi as ht
    from hnr_taichi.clip import bf16_supported
    from hnr_taichi.model import HNR
    from hnr_taichi.model.timing import StageTimer

    ht.init("cpu")
    from hnr_taichi.world import assets_dir

    ckpt = args.checkpoint or assets_dir() / "hnr" / "hnr_small.pt"
    wp_path = args.waypoints or assets_dir() / "policy" / "waypoints.pt"
    try:
        from vln_policy.waypoints import load_waypoint_predictor

        waypoints = load_waypoint_predictor(wp_path)
        t0 = time.perf_counter()
        state = episode_state(
            args.house_seed, args.n_rooms, args.observed, args.candidates, args.clip, args.seed
        )
        setup_s = time.perf_counter() - t0
        base = HNR.load(ckpt).eval()
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"hnr-bench decision: {exc}", file=sys.stderr)
        return 1
    if "bf16" in dtypes and not bf16_supported("cpu"):
        print("hnr-bench decision: this CPU has no bf16 matrix units; bf16 rows skipped")
        dtypes = [d for d in dtypes if d != "bf16"] or ["fp32"]

    def model_for(rule: str, cap: int | None, dtype: str) -> HNR:
        m = HNR.load(ckpt).eval()
        first, densest = (cap, None) if rule == "first" else (None, cap)
        m.cfg = dataclasses.replace(
            m.cfg, max_samples_per_ray=first, densest_per_ray=densest, precision=dtype
        )
        return m

    reference = _decision(
        model_for("first", None, "fp32"), waypoints, state, args.depth_resolution, None
    )
    rows = []
    for rule, cap in caps:
        for dtype in dtypes:
            model = model_for(rule, cap, dtype)
            _decision(model, waypoints, state, args.depth_resolution, None)  # warm-up / compile
            totals, timers = [], []
            for _ in range(args.repeats):
                timer = StageTimer()
                t0 = time.perf_counter()
                out = _decision(model, waypoints, state, args.depth_resolution, timer)
                totals.append(time.perf_counter() - t0)
                timers.append(dict(timer.seconds))
            stages = sorted({k for t in timers for k in t})
            cos = F.cosine_similarity(out["views"], reference["views"], dim=-1)
            row = {
                "cap": cap,
                "selection": "all" if cap is None else rule,
                "dtype": dtype,
                "ms_per_decision": 1e3 * statistics.median(totals),
                "ms_min": 1e3 * min(totals),
                "ms_max": 1e3 * max(totals),
                "stages_ms": {
                    k: 1e3 * statistics.median([t.get(k, 0.0) for t in timers]) for k in stages
                },
                "view_cos_to_exact_fp32_min": float(cos.min()),
                "view_cos_to_exact_fp32_mean": float(cos.mean()),
                "depth_mean_abs_diff_m": float((out["depth"] - reference["depth"]).abs().mean()),
            }
            rows.append(row)
            cos_min = row["view_cos_to_exact_fp32_min"]
            print(
                f"{row['selection']:>7} {str(cap):>4} {dtype}: "
                f"{row['ms_per_decision']:8.1f} ms per decision "
                f"(min {row['ms_min']:.1f}); view cos to exact {cos_min:.4f} min; "
                f"depth diff {row['depth_mean_abs_diff_m']:.3f} m"
            )
            for k in stages:
                print(f"    {k:<24} {row['stages_ms'][k]:8.1f} ms")
    report = {
        "benchmark": "decision",
        "checkpoint": str(ckpt),
        "clip": state["clip_source"],
        "house_seed": args.house_seed,
        "n_rooms": args.n_rooms,
        "observed_panoramas": args.observed,
        "candidates": args.candidates,
        "predicted_views": args.candidates * base.cfg.n_pano_views,
        "depth_resolution": args.depth_resolution,
        "n_features": state["n_features"],
        "n_rgb_points": state["n_rgb_points"],
        "threads": args.threads,
        "repeats": args.repeats,
        "setup_s": setup_s,
        "rows": rows,
        "argv": ["hnr-bench", "--decision", *args_in],
    }
    from ..provenance import machine_versions

    report["versions"] = machine_versions()
    atomic_write_json(args.out, report, indent=1)
    print(f"wrote {args.out}")
    return 0
