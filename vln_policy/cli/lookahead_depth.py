"""``eval_lookahead_depth``: waypoint recall on HNR's predicted depth, the command line.

Loads the episodes and the models and runs `vln_policy.lookahead_depth.evaluate_lookahead_depth`
(re-exported here): real panoramas at the first ``--observed`` reference-path nodes of each
episode, HNR's predicted panorama at the next node, and the waypoint predictor's recall of the
occupancy grid's navigable openings there on each depth source (``real``, ``real_16``,
``real_16_up``, ``rgbd_R`` for each R of ``--resolutions``, ``feature_7x7``,
``feature_7x7_nearest16``; that module's docstring describes them), with the depth error and
the seconds per predicted panorama. Writes JSON and prints a table.

Example::

    python scripts/eval_lookahead_depth.py --limit 40 --out outputs/lookahead_depth.json
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from hnr_taichi import checks
from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_json
from vln_policy.cli.common import DEFAULT_EPISODES, DEFAULT_HNR, DEFAULT_HOUSES, DEFAULT_WAYPOINTS
from vln_policy.lookahead_depth import _heading, evaluate_lookahead_depth  # noqa: F401 - moved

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
    clip: str = "synthetic_v2"  # CLIP weights spec (hnr_taichi.clip.load_clip)
    limit: int = 40  # the first N episodes
    observed: int = 2  # observed reference-path nodes before the predicted one
    resolutions: tuple[int, ...] = (8, 12, 16)  # sides of HNR's RGB-D depth per view
    upsample: int = 64  # side the rendered depth is upsampled to for the predictor
    view_resolution: int = 112  # side of the real views in pixels
    # a pixel counts as observed when its true surface lies within this distance of an
    # observed feature (the depth error is split by it)
    coverage_radius: float = 0.5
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
        checks.number("--coverage-radius", self.coverage_radius, above=0, wrong_type=ValueError)
        if not self.resolutions:
            raise ValueError("--resolutions: expected ints >= 1, got []")
        for r in self.resolutions:
            checks.integer("--resolutions", r, minimum=1, wrong_type=ValueError)
        checks.text(
            "--clip", self.clip, strip=True, what="a CLIP weights spec", wrong_type=ValueError
        )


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
        coverage_radius=args.coverage_radius,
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
    print(
        f"{'depth source':24s} {'recall':>7s} {'cands':>6s} {'L1 m':>6s} {'obs':>6s} "
        f"{'unobs':>6s} {'obs %':>6s} {'s/pano':>7s}"
    )

    def cell(v, fmt="{:.3f}"):
        return "" if v is None else fmt.format(v)

    for name, r in summary["rows"].items():
        rec = "n/a" if r["recall"] is None else f"{r['recall']:.3f}"
        print(
            f"{name:24s} {rec:>7s} {r['candidates_per_panorama']:6.2f} "
            f"{cell(r['depth_l1_m']):>6s} {cell(r.get('depth_l1_observed_m')):>6s} "
            f"{cell(r.get('depth_l1_unobserved_m')):>6s} "
            f"{cell(r.get('observed_pixel_fraction'), '{:.1%}'):>6s} "
            f"{cell(r['seconds_per_panorama']):>7s}"
        )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
