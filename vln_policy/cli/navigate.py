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

This module holds the command line (`NavigateConfig`, `main`, `navigate`); the pictures are
`vln_policy.plots.draw_map` and `vln_policy.plots.draw_cloud` (re-exported here), the models
come from `vln_policy.checkpoints.load_setup`.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_json
from vln_policy.checkpoints import auto_variant
from vln_policy.cli.common import Flag, FolderOrNone, ModelOptions, Variant
from vln_policy.cli.progress import DecisionProgress, end_reason
from vln_policy.cli.scenes import References, SceneOptions, find_ground_truth
from vln_policy.plots import draw_cloud, draw_map

_auto_variant = auto_variant  # its name here before it moved to vln_policy.checkpoints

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
        variant = auto_variant(cfg.policy)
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


if __name__ == "__main__":
    raise SystemExit(main())
