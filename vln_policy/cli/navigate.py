"""``vln-navigate``: run one VLN episode with the lookahead policy and draw it.

On the shipped default (the first val_unseen episode in assets/episodes, the checkpoints in
assets/) it runs the episode with a progress bar over its decisions (out of the decision
budget), prints TL, NE, OSR, SR, SPL, nDTW, SDTW, and writes a top-down map PNG (start, goal
and success radius, reference path, agent path, decision points, candidates, lookahead nodes,
with a legend and the instruction) and an open3d PNG of the episode's feature cloud. With
``--panels DIR`` it also writes one picture per decision (observed panorama, the candidates'
real and predicted views side by side, the policy's probabilities, the map so far). A missing
checkpoint is named, with the command that creates it, and replaced by a clearly reported
fallback.

Examples::

    vln-navigate
    vln-navigate --episode-id 17 --variant gt_lookahead --out outputs/nav17
    vln-navigate --variant hnr_lookahead --panels outputs/panels
    vln-navigate --episodes my.json.gz --house my_house.glb --policy runs/p/policy.pt
    vln-navigate --episodes my.json.gz --scenes-dir my_meshes/ --up y
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_json
from vln_policy.agent import EpisodeResult
from vln_policy.cli.common import Flag, FolderOrNone, ModelOptions, Variant
from vln_policy.cli.progress import DecisionProgress, end_reason
from vln_policy.cli.scenes import References, SceneOptions, find_ground_truth

__all__ = ["NavigateConfig", "main", "navigate", "draw_map", "draw_cloud"]

PROG = "vln-navigate"


@dataclass(frozen=True)
class NavigateConfig(ModelOptions, SceneOptions):
    """Run one VLN episode with the lookahead policy and draw it.

    Prints TL, NE, OSR, SR, SPL, nDTW, SDTW and writes OUT/map_<id>.png (top-down map),
    OUT/cloud_<id>.png (the episode's feature cloud) and OUT/navigate_<id>.json. A missing
    checkpoint is named, with the command that creates it, and replaced by a reported fallback.
    """

    episode_id: str | None = None  # episode id (None: the first one)
    house: Path | None = None  # house mesh (.glb, ...) or spec (.json) to use instead of the scene
    variant: Literal["auto", Variant] = "auto"  # candidate representation (auto: the policy's)
    out: Path = Path("outputs/navigate")  # output folder
    no_cloud: Flag = False  # skip the feature cloud picture
    panels: FolderOrNone = None  # also a picture per decision, in DIR/episode_<id>/
    quiet: Flag = False  # no progress bar
    verbose: Annotated[Flag, tyro.conf.arg(aliases=("-v",))] = False  # debug logging

    def __post_init__(self) -> None:
        SceneOptions.__post_init__(self)
        ModelOptions.__post_init__(self)
        if self.episode_id is not None and not str(self.episode_id).strip():
            raise ValueError(f"--episode-id: expected an episode id, got {self.episode_id!r}")


def _load_world(cfg: NavigateConfig, episode):
    from hnr_taichi.world import World, load_house_spec
    from vln_policy.episodes.generator import world_for_scene

    if cfg.house is None:
        return world_for_scene(episode.scene_id, cfg.houses_dir, cfg.scenes_dir, cfg.up_axis)
    if not cfg.house.is_file():
        raise FileNotFoundError(f"--house: expected an existing mesh or spec, got {cfg.house}")
    if cfg.house.suffix == ".json":
        return World.from_spec(load_house_spec(cfg.house), name=cfg.house.stem)
    return World.from_file(cfg.house, up=cfg.up_axis)


def draw_map(
    world,
    result: EpisodeResult,
    episode,
    path: Path,
    success_distance: float = 3.0,
    variant: str | None = None,
    max_decisions: int | None = None,
) -> Path:
    """Top-down map PNG (matplotlib, `vln_policy.plots.episode_map_figure`): start, goal and
    success radius, reference path, agent path, numbered decision points, candidates and
    lookahead nodes, with a legend, labels placed without overlap and the instruction."""
    from hnr_taichi.plots import save_figure
    from vln_policy.plots import episode_map_figure

    fig = episode_map_figure(
        world, episode, result, success_distance, variant=variant, max_decisions=max_decisions
    )
    return save_figure(fig, path)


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
    """``vln-navigate`` (``--help`` lists the options); returns the exit status: 0, 2 for a
    bad command line, 1 for an input that cannot be used (a missing episode or file, a
    checkpoint of another model), each with one line on stderr."""
    return run_command(PROG, NavigateConfig, navigate, argv)


def navigate(cfg: NavigateConfig) -> int:
    """Run and draw the episode of ``cfg`` (the module docstring); returns 0."""
    logging.basicConfig(
        level=logging.DEBUG if cfg.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    return _run(cfg, time.perf_counter())


def _run(cfg: NavigateConfig, t_start: float) -> int:
    import hnr_taichi
    from vln_policy.agent import LookaheadAgent
    from vln_policy.env import EnvConfig, VLNEnv
    from vln_policy.episodes import read_episodes, read_ground_truth

    hnr_taichi.init()
    episodes = read_episodes(cfg.episodes)
    if cfg.episode_id is None:
        episode = next(iter(episodes))
    else:
        episode = episodes.get(cfg.episode_id)
    gt_path = find_ground_truth(cfg.episodes, cfg.ground_truth)
    refs = References(read_ground_truth(gt_path) if gt_path is not None else None)
    variant = cfg.variant
    if variant == "auto":
        variant = _auto_variant(cfg.policy)
    setup = cfg.load(variant)
    for note in setup.notes:
        print(note)
    world = _load_world(cfg, episode)
    gt = refs.get(episode, world)
    if refs.n_built:
        print(refs.note(gt_path, cfg.episodes))
    env = VLNEnv(world, episode, EnvConfig(resolution=112), ground_truth=gt)
    agent = LookaheadAgent(setup.models, setup.config, keep_cloud=not cfg.no_cloud)
    t_load = time.perf_counter() - t_start
    print(f"episode {episode.episode_id} in {world.name} ({variant}): {episode.instruction_text}")
    budget = setup.config.max_decisions
    bar = DecisionProgress(budget, enabled=not cfg.quiet)
    panels = None
    if cfg.panels is not None:
        from vln_policy.panels import DecisionPanels

        panels = DecisionPanels(
            cfg.panels, setup.models, variant, success_distance=env.config.success_distance
        )

    def progress(decision: int, n_active: int) -> None:
        bar.update(decision, n_active, actions=len(env.actions))

    result = agent.run([env], progress=progress, on_decision=panels)[0]
    bar.close(len(result.steps), end_reason(result.steps, budget))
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
    cfg.out.mkdir(parents=True, exist_ok=True)
    map_png = draw_map(
        world,
        result,
        episode,
        cfg.out / f"map_{episode.episode_id}.png",
        env.config.success_distance,
        variant,
        budget,
    )
    print(f"wrote {map_png}")
    if panels is not None:
        print(f"wrote {len(panels.written)} decision panels to {cfg.panels}")
    cloud_png = None
    if not cfg.no_cloud:
        if result.cloud is None or len(result.cloud) == 0:
            print("feature cloud picture skipped: the cloud is empty", file=sys.stderr)
        else:
            npz = result.cloud.save(cfg.out / f"cloud_{episode.episode_id}.npz")
            try:
                cloud_png = draw_cloud(
                    npz,
                    cfg.out / f"cloud_{episode.episode_id}.png",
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
        "panels": [str(p) for p in panels.written] if panels is not None else [],
    }
    atomic_write_json(cfg.out / f"navigate_{episode.episode_id}.json", summary, indent=2)
    print(
        f"{len(result.steps)} decisions, {result.n_actions} actions, "
        f"{result.seconds_per_step:.2f} s per step; loading {t_load:.1f} s, total {wall:.1f} s"
    )
    return 0


def _auto_variant(policy: Path | None) -> str:
    """The variant the given policy was trained for; without one, the method's own variant
    (HNR lookahead) when its policy is shipped, else single-view."""
    from vln_policy.checkpoints import load_policy_checkpoint
    from vln_policy.cli.common import default_policy_path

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
