import os

import pytest
import torch
from hypothesis import HealthCheck, settings

os.environ.setdefault("HNR_TAICHI_ARCH", "cpu")

settings.register_profile(
    "ci",
    max_examples=25,
    deadline=None,
    derandomize=True,  # the same examples every run: CI is not flaky
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu():
    import hnr_taichi

    torch.set_num_threads(min(2, torch.get_num_threads()))
    hnr_taichi.init("cpu")
    yield


@pytest.fixture(scope="module")
def pretrain_encoder():
    """The random-weight CLIP encoder of the HNR pre-training tests."""
    from hnr_taichi.pretrain import build_clip_encoder

    return build_clip_encoder("random", seed=0)


@pytest.fixture
def free_port() -> int:
    """A free TCP port on 127.0.0.1 (the rendezvous of a two-process DDP test)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def tiny_policy_training() -> dict:
    """The `PolicyTrainConfig` settings of the policy-training tests: a tiny model, 56 px
    views, 2 decisions, a fixed teacher mix, a checkpoint every iteration, no progress bar."""
    return dict(
        max_decisions=2,
        resolution=56,
        hidden_size=32,
        n_layers=1,
        n_heads=2,
        ffn_size=32,
        teacher_start=0.5,
        teacher_end=0.5,
        checkpoint_every=1,
        progress=False,
    )


@pytest.fixture(scope="module")
def vln_cli_files(tmp_path_factory) -> dict:
    """The files of the vln-navigate / vln-eval tests (see `helpers.vln_cli_argv`): two tiny
    episodes and one whose start lies outside the house ("broken"), the shipped 3-room house,
    a random tiny CLIP, a tiny single-view policy and a random waypoint predictor."""
    import dataclasses

    from helpers import copy_house, save_tiny_models, tiny_episodes, tiny_world

    from vln_policy.episodes.r2r import write_episodes
    from vln_policy.waypoints import WaypointPredictor, save_waypoint_predictor

    root = tmp_path_factory.mktemp("vln_cli")
    world = tiny_world()
    eps = tiny_episodes(world, 2, seed=2)
    lo, _ = world.mesh.bounds
    broken = dataclasses.replace(
        eps[0], episode_id="broken", start_position=(float(lo[0]), float(lo[1]), 0.0)
    )
    write_episodes(root / "eps.json.gz", [*eps, broken])
    houses = copy_house(root / "houses")
    save_tiny_models(root)
    save_waypoint_predictor(root / "waypoints.pt", WaypointPredictor())
    return {"root": root, "houses": houses, "ids": [e.episode_id for e in eps]}


@pytest.fixture(scope="module")
def policy_train_files(tmp_path_factory, tiny_policy_training) -> dict:
    """The inputs of the policy-training tests (see `helpers.policy_train_config`): three tiny
    episodes, the shipped 3-room house, a random tiny CLIP, the `tiny_policy_training` settings."""
    from helpers import copy_house, tiny_clip_config, tiny_episodes, tiny_world

    from hnr_taichi.clip import random_clip, save_clip
    from vln_policy.episodes.r2r import write_episodes

    root = tmp_path_factory.mktemp("vln_train")
    world = tiny_world()
    eps = tiny_episodes(world, 3, seed=1)
    write_episodes(root / "train.json.gz", eps)
    houses = copy_house(root / "houses")
    clip = random_clip(tiny_clip_config(), seed=0)
    save_clip(root / "clip.pt", clip.model, clip.config)
    return {
        "episodes": str(root / "train.json.gz"),
        "houses": str(houses),
        "clip": str(root / "clip.pt"),
        "tiny": tiny_policy_training,
    }
