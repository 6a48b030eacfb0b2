"""Waypoints on HNR's predicted depth: what the HNR-lookahead variant's lookahead nodes rest on.

For each episode, the agent "observes" real panoramas at the first ``--observed`` nodes of the
reference path (headings along the path, the agent's 112 px views), lifts them into a feature
cloud and an RGB cloud as `LookaheadAgent` does, and predicts the panorama at the next,
unvisited node. The waypoint predictor then runs on several depth sources of that panorama and
its candidates are scored against the occupancy grid's navigable openings there (the
predictor's training targets; `waypoint_recall`):

- ``real``: the real depth (the ground-truth-lookahead variant's input); ``real_16``: it
  area-downsized to 16 x 16; ``real_16_up``: that bilinear to ``--upsample``;
- ``rgbd_R``: HNR's RGB-D branch at R x R per view, bilinear to ``--upsample`` (the agent's
  default is R = 12, 64);
- ``feature_7x7``: the feature branch's 7 x 7 region depth, bilinear to ``--upsample``;
- ``feature_7x7_nearest16``: the same, nearest to 16 x 16 (the agent before the RGB-D branch).

Also the mean absolute depth error of each rendered source against the real depth at the same
resolution (pixels with a return), and the seconds per predicted panorama. Writes JSON.

Example::

    python scripts/eval_lookahead_depth.py --limit 40 --out outputs/lookahead_depth.json
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks, geometry
from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_json
from vln_policy.cli.common import DEFAULT_EPISODES, DEFAULT_HNR, DEFAULT_HOUSES, DEFAULT_WAYPOINTS

__all__ = ["LookaheadDepthConfig", "evaluate_lookahead_depth", "main", "run"]

PROG = "eval_lookahead_depth"


@dataclass(frozen=True)
class LookaheadDepthConfig:
    """Waypoint recall of the predictor on HNR's predicted depth vs real depth.

    For each episode: real panoramas at the first --observed reference-path nodes, HNR's
    predicted panorama at the next node, and the waypoint predictor's recall of the occupancy
    grid's navigable openings there on each depth source (real, real 16 x 16, HNR's RGB-D
    branch at each of --resolutions, the feature branch's 7 x 7), with the depth error and the
    seconds per panorama. Writes the summary to --out (JSON).
    """

    episodes: Path = DEFAULT_EPISODES  # R2R-CE episode file
    houses_dir: Path = DEFAULT_HOUSES  # folder of house specs / meshes
    hnr: Path = DEFAULT_HNR  # HNR checkpoint
    waypoints: Path = DEFAULT_WAYPOINTS  # waypoint predictor checkpoint
    clip: str = "synthetic"  # CLIP weights spec (hnr_taichi.clip.load_clip)
    limit: int = 40  # the first N episodes
    observed: int = 2  # observed reference-path nodes before the predicted one
    resolutions: tuple[int, ...] = (8, 12, 16)  # sides of HNR's RGB-D depth per view
    upsample: int = 64  # side the rendered depth is upsampled to for the predictor
    view_resolution: int = 112  # side of the real views in pixels
    threads: int = 1  # torch CPU threads
    out: Path = Path("outputs/lookahead_depth.json")  # output JSON file

    def __post_init__(self) -> None:
        for name, value in (
            ("--limit", self.limit),
            ("--observed", self.observed),
            ("--upsample", self.upsample),
            ("--view-resolution", self.view_resolution),
            ("--threads", self.threads),
        ):
            checks.integer(name, value, minimum=1, wrong_type=ValueError)
        if not self.resolutions:
            raise ValueError("--resolutions: expected ints >= 1, got []")
        for r in self.resolutions:
            checks.integer("--resolutions", r, minimum=1, wrong_type=ValueError)
        checks.text(
            "--clip", self.clip, strip=True, what="a CLIP weights spec", wrong_type=ValueError
        )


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
) -> dict:
    """The comparison above on ``episodes`` (those with more than ``observed`` path nodes);
    ``world_for(episode)`` gives its `World`. Returns the JSON-ready summary."""
    from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
    from vln_policy.agent import AgentConfig, lift_observation
    from vln_policy.waypoints import free_distances, waypoint_recall, waypoint_targets

    if observed < 1:
        raise ValueError(f"observed: expected an int >= 1, got {observed!r}")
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

    def error(name: str, depth: torch.Tensor, real: torch.Tensor) -> None:
        ref = F.interpolate(real, size=depth.shape[-2:], mode="area")
        valid = ref > 0
        errors.setdefault(name, []).append(float((depth - ref).abs()[valid].mean()))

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
        with torch.no_grad():
            t0 = time.perf_counter()
            out = hnr.render_panoramas(prepared, pos, hd)
            seconds.setdefault("feature_7x7", []).append(time.perf_counter() - t0)
            d7 = out.depth.float()
            error("feature_7x7", d7, real_t)
            score(
                "feature_7x7", F.interpolate(d7, size=(upsample, upsample), mode="bilinear"), free
            )
            score("feature_7x7_nearest16", F.interpolate(d7, size=(16, 16), mode="nearest"), free)
            poses = geometry.panorama_poses(pos, hd)[0]
            for r in resolutions:
                t0 = time.perf_counter()
                d = hnr.render_rgbd(prepared, rgb, poses, resolution=r).depth.float()[None]
                seconds.setdefault(f"rgbd_{r}", []).append(time.perf_counter() - t0)
                error(f"rgbd_{r}", d, real_t)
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
            "seconds_per_panorama": float(np.median(seconds[name])) if name in seconds else None,
        }
    return {"n_panoramas": n_used, "observed": observed, "upsample": upsample, "rows": rows}


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (``--help`` lists the options); returns the exit status: 0, 2 for a
    bad command line, 1 for an input that cannot be used, each with one line on stderr."""
    return run_command(PROG, LookaheadDepthConfig, run, argv)


def run(args: LookaheadDepthConfig) -> int:
    """Load the models of ``args``, run `evaluate_lookahead_depth`, write and print the
    summary; returns 0."""
    from hnr_taichi.clip import ClipEncoder, load_clip
    from vln_policy.checkpoints import load_hnr
    from vln_policy.episodes.generator import world_for_scene
    from vln_policy.episodes.r2r import read_episodes
    from vln_policy.waypoints import load_waypoint_predictor

    torch.set_num_threads(args.threads)
    eps = read_episodes(args.episodes).episodes[: args.limit]
    worlds: dict[str, object] = {}

    def world_for(ep):
        if ep.scene_id not in worlds:
            worlds[ep.scene_id] = world_for_scene(ep.scene_id, args.houses_dir)
        return worlds[ep.scene_id]

    t0 = time.perf_counter()
    summary = evaluate_lookahead_depth(
        eps,
        world_for,
        ClipEncoder(load_clip(args.clip)),
        load_hnr(args.hnr),
        load_waypoint_predictor(args.waypoints),
        observed=args.observed,
        resolutions=list(args.resolutions),
        upsample=args.upsample,
        view_resolution=args.view_resolution,
    )
    summary.update(
        episodes=str(args.episodes),
        hnr=str(args.hnr),
        waypoints=str(args.waypoints),
        threads=args.threads,
        wall_s=time.perf_counter() - t0,
    )
    atomic_write_json(args.out, summary, indent=2)
    print(f"{summary['n_panoramas']} predicted panoramas ({args.observed} observed nodes each)")
    print(f"{'depth source':24s} {'recall':>7s} {'cands':>6s} {'L1 m':>6s} {'s/pano':>7s}")
    for name, r in summary["rows"].items():
        rec = "n/a" if r["recall"] is None else f"{r['recall']:.3f}"
        l1 = "" if r["depth_l1_m"] is None else f"{r['depth_l1_m']:.3f}"
        sp = "" if r["seconds_per_panorama"] is None else f"{r['seconds_per_panorama']:.3f}"
        print(f"{name:24s} {rec:>7s} {r['candidates_per_panorama']:6.2f} {l1:>6s} {sp:>7s}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
