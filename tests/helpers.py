"""Helpers and constants shared by several test files (fixtures live in conftest.py).

The tiny navigation setting: a random tiny CLIP (64 px input, 2 x 2 grid, D = 512), the 3-room
shipped house, 56 px panoramas; fakes of the candidate representations; the tiny CLIP data,
HNR pretraining and policy training configurations; the vln-navigate / vln-eval arguments.

The imports of the heavier packages (the world, CLIP, the trainers) are inside the functions
that need them, so a test file that uses only the light helpers does not load them.
"""

from __future__ import annotations

import functools
import math
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from hnr_taichi.clip import ClipEncoder
    from hnr_taichi.clip.train import DataConfig
    from hnr_taichi.world import World
    from vln_policy.env import EnvConfig
    from vln_policy.episodes.r2r import Episode
    from vln_policy.model import PolicyModel
    from vln_policy.representations import CandidateQuery, RenderedPanoramas
    from vln_policy.train import PolicyTrainConfig

ASSETS = Path(__file__).resolve().parents[1] / "assets"
HOUSE = "house_s0_r3"
DEG = math.pi / 180

# ----------------------------------------------------------------------------- navigation


def tiny_clip_config() -> dict:
    from hnr_taichi.clip import synthetic_clip_config

    cfg = synthetic_clip_config()
    cfg["vision_cfg"].update(image_size=64, patch_size=32, width=32, layers=1, head_width=16)
    cfg["text_cfg"].update(width=32, heads=1, layers=1)
    return cfg


def tiny_clip() -> ClipEncoder:
    from hnr_taichi.clip import ClipEncoder, random_clip

    return ClipEncoder(random_clip(tiny_clip_config(), seed=0))


def tiny_policy(clip: ClipEncoder, seed: int = 0) -> PolicyModel:
    from vln_policy.model import PolicyConfig, PolicyModel

    torch.manual_seed(seed)
    cfg = PolicyConfig(
        hidden_size=32,
        n_layers=1,
        n_heads=2,
        ffn_size=32,
        instruction_layers=1,
        panorama_layers=1,
        text_dim=int(clip.text_width),
        view_dim=int(clip.embed_dim),
    )
    return PolicyModel(cfg).eval()


def tiny_world() -> World:
    from hnr_taichi.world import World, load_house_spec

    return World.from_spec(load_house_spec(ASSETS / "houses" / f"{HOUSE}.json"), name=HOUSE)


def tiny_episodes(world: World, n: int = 2, seed: int = 0) -> list[Episode]:
    """Episodes between random navigable points 3-8 m apart (geodesic)."""
    from vln_policy.episodes.r2r import Episode, Goal

    rng = np.random.default_rng(seed)
    out: list[Episode] = []
    while len(out) < n:
        a, b = world.sample_navigable_point(rng, 2)
        d = world.geodesic_distance(a, b)
        if not 3.0 <= d <= 8.0:
            continue
        out.append(
            Episode(
                episode_id=str(len(out)),
                trajectory_id=len(out),
                scene_id=HOUSE,
                start_position=tuple(a),
                start_yaw=float(rng.uniform(-math.pi, math.pi)),
                goals=(Goal(tuple(b), 3.0),),
                instruction_text="walk past the table and stop next to the red sofa",
                reference_path=(tuple(a), tuple(b)),
            )
        )
    return out


def save_tiny_models(root: Path) -> None:
    """A tiny random CLIP (``root/clip.pt``) and a single-view policy on it (``root/policy.pt``,
    occupancy waypoints), as the command-line tests load them."""
    import dataclasses

    from hnr_taichi.clip import ClipEncoder, random_clip, save_clip
    from vln_policy.agent import AgentConfig
    from vln_policy.model import save_policy

    loaded = random_clip(tiny_clip_config(), seed=0)
    save_clip(root / "clip.pt", loaded.model, loaded.config)
    agent = dataclasses.asdict(AgentConfig(variant="single_view", waypoint_source="occupancy"))
    meta = {"agent": agent, "clip": str(root / "clip.pt"), "iteration": 0}
    save_policy(root / "policy.pt", tiny_policy(ClipEncoder(loaded)), meta)


def copy_house(dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(ASSETS / "houses" / f"{HOUSE}.json", dst / f"{HOUSE}.json")
    return dst


@functools.cache
def _tiny_env() -> EnvConfig:
    from vln_policy.env import EnvConfig

    return EnvConfig(resolution=56, max_steps=200)


def __getattr__(name: str) -> Any:
    # ENV, the tiny environment settings (56 px, 200 steps), is built on first use: its
    # module loads the world, which the files of the light helpers do not need
    if name == "ENV":
        return _tiny_env()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------- representations

FAKE_DIM = 6  # the feature size of `candidate_query`'s views and `FakeRenderer`'s panoramas


def candidate_query(angles_deg=(0.0, 95.0, 350.0), dists=(2.0, 1.0, 3.0)) -> CandidateQuery:
    """An agent at (1, 2, 0.5) facing +y, view k's feature ``10 k + j``, candidates at the
    given angles (degrees, from the heading) and distances (m)."""
    from vln_policy.representations import CandidateQuery

    views = torch.arange(12.0)[:, None] * 10 + torch.arange(float(FAKE_DIM))[None]
    return CandidateQuery(
        agent_position=torch.tensor([1.0, 2.0, 0.5]),
        agent_heading=90 * DEG,
        view_features=views,
        candidate_angles=torch.tensor(angles_deg) * DEG,
        candidate_distances=torch.tensor(dists),
    )


class FakeRenderer:
    """View k of the panorama at pose i has feature 100 i + k; depth is constant."""

    def __init__(self) -> None:
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def __call__(self, positions: torch.Tensor, headings: torch.Tensor) -> RenderedPanoramas:
        from vln_policy.representations import RenderedPanoramas

        self.calls.append((positions.clone(), headings.clone()))
        n = positions.shape[0]
        feats = (100 * torch.arange(n)[:, None] + torch.arange(12)[None]).float()
        return RenderedPanoramas(
            feats[:, :, None].expand(n, 12, FAKE_DIM).clone(), torch.full((n, 12, 16, 16), 2.0)
        )


# ----------------------------------------------------------------------------- training

TINY_PRETRAIN = dict(  # `PretrainConfig` settings of the HNR pretraining tests
    clip="random",
    n_houses=1,
    n_rooms=2,
    nodes_per_house=10,
    n_candidates=2,
    n_regions=2,
    render_resolution=56,
    rgbd_resolution=8,
    rgb_stride=4,
    n_samples=24,
    steps=3,
    log_every=1,
    checkpoint_every=100,
    threads=1,
    lr=1e-3,
)


def tiny_pretrain_cfg(tmp_path: Path, name: str, **kw: Any) -> Any:
    """A `PretrainConfig` of the tiny pre-training tests, run in ``tmp_path / name``."""
    from hnr_taichi.pretrain import PretrainConfig

    return PretrainConfig(run_dir=str(tmp_path / name), **{**TINY_PRETRAIN, **kw})


def tiny_clip_data(cache_dir) -> DataConfig:
    """The CLIP training data of the CLIP training tests: one train and one held-out house."""
    from hnr_taichi.clip.train import DataConfig

    return DataConfig(
        cache_dir=str(cache_dir),
        n_train_houses=1,
        n_heldout_houses=1,
        min_rooms=2,
        max_rooms=2,
        views_per_house=4,
        resolution=56,
        min_object_pixels=20,
        store_size=32,
        houses_per_shard=1,
    )


def policy_train_config(files: dict, out: Path, iterations: int, **kw) -> PolicyTrainConfig:
    """A `PolicyTrainConfig` on the `policy_train_files` fixture, batch size 1."""
    from vln_policy.train import PolicyTrainConfig

    return PolicyTrainConfig(
        episodes=files["episodes"],
        houses_dir=files["houses"],
        out=str(out),
        clip=files["clip"],
        iterations=iterations,
        batch_size=1,
        **{**files["tiny"], **kw},
    )


# ----------------------------------------------------------------------------- command lines


def vln_cli_argv(files: dict) -> list[str]:
    """vln-navigate / vln-eval options on the `vln_cli_files` fixture: its episodes, houses and
    policy, missing waypoint and HNR checkpoints (the fallbacks), 2 decisions."""
    r = files["root"]
    return [
        "--episodes",
        str(r / "eps.json.gz"),
        "--houses-dir",
        str(files["houses"]),
        "--policy",
        str(r / "policy.pt"),
        "--waypoints",
        str(r / "missing_waypoints.pt"),
        "--hnr",
        str(r / "missing_hnr.pt"),
        "--max-decisions",
        "2",
    ]
