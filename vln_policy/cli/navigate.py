"""``vln-navigate``: run one VLN episode with the lookahead policy and draw it.

On the shipped default (the first val_unseen episode in assets/episodes, the checkpoints in
assets/) it runs the episode with a progress bar, prints TL, NE, OSR, SR, SPL, nDTW, SDTW,
and writes a top-down map PNG (agent path, candidates, lookahead nodes, goal) and an open3d
PNG of the episode's feature cloud. A missing checkpoint is named, with the command that
creates it, and replaced by a clearly reported fallback.

Examples::

    vln-navigate
    vln-navigate --episode-id 17 --variant gt_lookahead --out outputs/nav17
    vln-navigate --episodes my.json.gz --house my_house.glb --policy runs/p/policy.pt
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hnr_taichi.files import atomic_write_json
from vln_policy.agent import VARIANTS, EpisodeResult
from vln_policy.cli.common import (
    DEFAULT_EPISODES,
    DEFAULT_GROUND_TRUTH,
    DEFAULT_HOUSES,
    add_model_arguments,
    load_setup,
)

__all__ = ["main", "build_parser", "draw_map", "draw_cloud"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vln-navigate", description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=Path, default=DEFAULT_EPISODES, help="R2R-CE episode file")
    p.add_argument(
        "--ground-truth",
        type=Path,
        default=None,
        help="dense ground-truth file for nDTW (default: <episodes>_gt.json.gz when present)",
    )
    p.add_argument("--episode-id", default=None, help="episode id (default: the first one)")
    p.add_argument(
        "--houses-dir", type=Path, default=DEFAULT_HOUSES, help="folder of house specs / meshes"
    )
    p.add_argument(
        "--house",
        type=Path,
        default=None,
        help="house mesh (.glb, any trimesh format) or house spec (.json) to use instead of "
        "the episode's scene",
    )
    p.add_argument(
        "--variant",
        choices=("auto", *VARIANTS),
        default="auto",
        help="candidate representation (auto: the shipped policy's variant)",
    )
    add_model_arguments(p)
    p.add_argument("--out", type=Path, default=Path("outputs/navigate"), help="output folder")
    p.add_argument("--no-cloud", action="store_true", help="skip the feature cloud picture")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def _load_world(args, episode):
    from hnr_taichi.world import World, load_house_spec
    from vln_policy.episodes.generator import world_for_scene

    if args.house is None:
        return world_for_scene(episode.scene_id, args.houses_dir)
    if not args.house.is_file():
        raise FileNotFoundError(f"--house: expected an existing mesh or spec, got {args.house}")
    if args.house.suffix == ".json":
        return World.from_spec(load_house_spec(args.house), name=args.house.stem)
    return World.from_file(args.house)


def draw_map(world, result: EpisodeResult, episode, path: Path) -> Path:
    """Top-down map: path (red), candidates (orange), lookahead nodes (purple), visited
    decision points (black), goal (magenta, ring = success radius) and the reference path
    (dashed grey)."""
    from PIL import ImageDraw

    from hnr_taichi.world.visualize import top_down_map

    ppm = 40.0
    cands = [s.candidates for s in result.steps if len(s.candidates)]
    cand = np.concatenate(cands) if cands else None
    img = top_down_map(world, path=result.trajectory, candidates=cand, pixels_per_metre=ppm)
    draw = ImageDraw.Draw(img, "RGBA")
    grid = world.occupancy
    h_px = img.size[1]

    def px(p):
        q = (np.asarray(p, float)[..., :2] - grid.origin) * ppm
        return [(float(a), float(h_px - b)) for a, b in np.atleast_2d(q)]

    ref = episode.reference_path_array if len(episode.reference_path) else None
    if ref is not None and len(ref) > 1:
        draw.line(px(ref), fill=(90, 90, 90, 160), width=2)
    for s in result.steps:
        for x, y in px(s.lookahead) if len(s.lookahead) else []:
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=(150, 60, 200, 220))
        x, y = px(s.position)[0]
        draw.rectangle([x - 3, y - 3, x + 3, y + 3], fill=(0, 0, 0, 255))
    gx, gy = px(episode.goal_position)[0]
    r = 3.0 * ppm
    draw.ellipse([gx - r, gy - r, gx + r, gy + r], outline=(200, 0, 160, 255), width=2)
    draw.ellipse([gx - 6, gy - 6, gx + 6, gy + 6], fill=(200, 0, 160, 255))
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path


def draw_cloud(cloud_npz: Path, path: Path, floor_z: float, trajectory: np.ndarray) -> Path:
    """open3d offscreen PNG of a saved feature cloud (PCA colours, ceiling cut) with the path.

    Runs in a child process: open3d's offscreen renderer can crash (SIGSEGV) in a process that
    already holds open3d raycasting scenes and Taichi/LLVM state; a child keeps the command
    alive and reports the failure.
    """
    import subprocess

    t = np.asarray(trajectory, float).reshape(-1, 3)
    if len(t) > 1:  # a zero-length line crashes open3d's renderer: drop repeated points
        t = t[np.r_[True, np.linalg.norm(np.diff(t, axis=0), axis=1) > 1e-6]]
    traj = path.with_suffix(".trajectory.npy")
    np.save(traj, t)
    code = (
        "import sys, numpy as np\n"
        "from hnr_taichi.feature_cloud import FeatureCloud\n"
        "from hnr_taichi.world.visualize import path_to_open3d, render_scene_png\n"
        "cloud = FeatureCloud.load(sys.argv[1]); zmax = float(sys.argv[3])\n"
        "pc = cloud.to_open3d('pca')\n"
        "keep = np.nonzero(np.asarray(pc.points)[:, 2] < zmax)[0]\n"
        "geoms = [pc.select_by_index(keep.tolist())]\n"
        "t = np.load(sys.argv[4])\n"
        "if len(t) > 1: geoms.append(path_to_open3d(t + [0, 0, 0.1]))\n"
        "render_scene_png(geoms, sys.argv[2], 800, 600, point_size=6.0)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(cloud_npz), str(path), str(floor_z + 2.0), str(traj)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    traj.unlink(missing_ok=True)
    if proc.returncode != 0 or not path.is_file():
        tail = (proc.stderr or "").strip().splitlines()[-3:]
        raise RuntimeError(
            f"open3d offscreen rendering failed (exit code {proc.returncode}): {' | '.join(tail)}"
        )
    return path


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    t_start = time.perf_counter()
    try:
        return _run(args, t_start)
    except (ValueError, FileNotFoundError, TypeError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"vln-navigate: error: {msg}", file=sys.stderr)
        return 2


def _run(args, t_start: float) -> int:
    import hnr_taichi
    from vln_policy.agent import LookaheadAgent
    from vln_policy.env import EnvConfig, VLNEnv
    from vln_policy.episodes import read_episodes, read_ground_truth

    hnr_taichi.init()
    episodes = read_episodes(args.episodes)
    if args.episode_id is None:
        episode = next(iter(episodes))
    else:
        episode = episodes.get(args.episode_id)
    gt_path = args.ground_truth
    if gt_path is None:
        cand = args.episodes.with_name(args.episodes.name.replace(".json.gz", "_gt.json.gz"))
        gt_path = cand if cand.is_file() and cand != args.episodes else None
        if gt_path is None and args.episodes == DEFAULT_EPISODES:
            gt_path = DEFAULT_GROUND_TRUTH
    gt = None
    if gt_path is not None and Path(gt_path).is_file():
        gts = read_ground_truth(gt_path)
        gt = gts.get(episode.episode_id) if episode.episode_id in gts else None
    variant = args.variant
    if variant == "auto":
        variant = _auto_variant(args.policy)
    setup = load_setup(
        variant,
        args.policy,
        args.waypoints,
        args.hnr,
        args.clip,
        args.waypoint_source,
        args.max_decisions,
        args.candidate_only,
        args.seed,
    )
    for note in setup.notes:
        print(note)
    world = _load_world(args, episode)
    env = VLNEnv(world, episode, EnvConfig(resolution=112), ground_truth=gt)
    agent = LookaheadAgent(setup.models, setup.config, keep_cloud=not args.no_cloud)
    t_load = time.perf_counter() - t_start
    print(f"episode {episode.episode_id} in {world.name} ({variant}): {episode.instruction_text}")
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=setup.config.max_decisions, desc="navigating", unit="step")

    def progress(step: int, n_active: int) -> None:
        if bar is not None:
            bar.update(1)

    result = agent.run([env], progress=progress)[0]
    if bar is not None:
        bar.close()
    m = result.metrics
    if hasattr(m, "as_dict"):
        vals = m.as_dict()
        print(
            "metrics: "
            + "  ".join(
                f"{k.upper()} {v:.2f}" if k in ("tl", "ne") else f"{k.upper()} {100 * v:.1f}"
                for k, v in vals.items()
            )
        )
    else:
        vals = {}
        print(f"episode failed: {m.reason}")
    args.out.mkdir(parents=True, exist_ok=True)
    map_png = draw_map(world, result, episode, args.out / f"map_{episode.episode_id}.png")
    print(f"wrote {map_png}")
    cloud_png = None
    if not args.no_cloud:
        if result.cloud is None or len(result.cloud) == 0:
            print("feature cloud picture skipped: the cloud is empty", file=sys.stderr)
        else:
            npz = result.cloud.save(args.out / f"cloud_{episode.episode_id}.npz")
            try:
                cloud_png = draw_cloud(
                    npz,
                    args.out / f"cloud_{episode.episode_id}.png",
                    world.floor_z,
                    result.trajectory,
                )
                print(f"wrote {cloud_png} ({len(result.cloud)} features)")
            except (RuntimeError, OSError) as exc:
                print(f"feature cloud picture skipped: {exc}", file=sys.stderr)
    wall = time.perf_counter() - t_start
    summary = {
        "episode_id": episode.episode_id,
        "scene_id": episode.scene_id,
        "variant": variant,
        "metrics": vals,
        "n_decisions": len(result.steps),
        "n_actions": result.n_actions,
        "seconds_per_step": result.seconds_per_step,
        "load_seconds": t_load,
        "wall_seconds": wall,
        "notes": setup.notes,
        "map_png": str(map_png),
        "cloud_png": str(cloud_png) if cloud_png else None,
    }
    atomic_write_json(args.out / f"navigate_{episode.episode_id}.json", summary, indent=2)
    print(
        f"{len(result.steps)} decisions, {result.n_actions} actions, "
        f"{result.seconds_per_step:.2f} s per step; loading {t_load:.1f} s, total {wall:.1f} s"
    )
    return 0


def _auto_variant(policy: Path | None) -> str:
    """The variant the given policy was trained for; without one, the method's own variant
    (HNR lookahead) when its policy is shipped, else single-view."""
    from vln_policy.cli.common import default_policy_path
    from vln_policy.train import load_policy_checkpoint

    path = policy
    if path is None:
        path = next(
            (p for p in map(default_policy_path, ("hnr_lookahead", "single_view")) if p.is_file()),
            None,
        )
    if path is not None and Path(path).is_file():
        _, meta = load_policy_checkpoint(path)
        return meta.get("agent", {}).get("variant", "single_view")
    return "single_view"


if __name__ == "__main__":
    raise SystemExit(main())
