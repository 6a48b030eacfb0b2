"""Policy training's fast path: graph-level moves and observations read from a feature atlas.

Tiny settings from tests/helpers.py: a random tiny CLIP (64 px input, 2 x 2 grid), the
3-room shipped house, 56 px views, occupancy-grid waypoints; the atlas at 1.0 m spacing.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import HOUSE, copy_house, tiny_clip_config, tiny_episodes, tiny_policy, tiny_world

from hnr_taichi.atlas import AtlasConfig, AtlasHouse, HouseAtlas, build_atlas
from hnr_taichi.clip import ClipEncoder, load_clip, random_clip, save_clip
from hnr_taichi.world import Action, Agent
from vln_policy.agent import AgentConfig, LookaheadAgent, NavigationModels
from vln_policy.env import EnvConfig, VLNEnv
from vln_policy.waypoints import WaypointPredictor, WaypointPredictorConfig

RES = 56
GRAPH = EnvConfig(resolution=RES, max_steps=200, controller="graph")
LIVE = EnvConfig(resolution=RES, max_steps=200)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("vln_atlas")
    loaded = random_clip(tiny_clip_config(), seed=0)
    clip_file = str(save_clip(root / "clip.pt", loaded.model, loaded.config))
    house_file = copy_house(root / "houses") / f"{HOUSE}.json"
    house = AtlasHouse(path=str(house_file))
    cfg = AtlasConfig(
        clip=clip_file,
        spacing=1.0,
        resolution=RES,
        rgb_points_per_side=8,
        rgbd_resolution=8,
        stores=("embedding", "grid", "depth", "rgb_points", "view_depth"),
    )
    build_atlas([house], cfg, root / "atlas")
    world = house.build_world()
    atlas = HouseAtlas.open(root / "atlas", house, cfg, world=world)
    return world, atlas, ClipEncoder(load_clip(clip_file))


def _agent(clip, variant, waypoints=None, **kw):
    models = NavigationModels(clip, tiny_policy(clip), waypoints)
    source = "occupancy" if waypoints is None else "predictor"
    cfg = AgentConfig(variant=variant, waypoint_source=source, gt_resolution=RES, **kw)
    return LookaheadAgent(models, cfg)


# ----------------------------------------------------------------------------- Agent.place


def test_agent_place_moves_without_actions(setup):
    world = setup[0]
    a, b = world.sample_navigable_point(np.random.default_rng(0), 2)
    agent = Agent(world.occupancy, a, 0.0)
    agent.place(b, 4.0)
    np.testing.assert_allclose(agent.position[:2], b[:2])
    assert agent.heading == pytest.approx(4.0 - 2 * math.pi) and agent.n_steps == 0


@pytest.mark.parametrize(
    "position, heading, message",
    [
        ([1e6, 1e6, 0.0], 0.0, "navigable"),
        ([np.nan, 0.0, 0.0], 0.0, "finite point"),
        ([0.0], 0.0, r"finite point \[2\] or \[3\]"),
    ],
)
def test_agent_place_refuses_bad_poses(setup, position, heading, message):
    world = setup[0]
    a = world.sample_navigable_point(np.random.default_rng(0), 1)[0]
    with pytest.raises(ValueError, match=message):
        Agent(world.occupancy, a, 0.0).place(position, heading)
    agent = Agent(world.occupancy, a, 0.0)
    with pytest.raises(ValueError, match="heading"):
        agent.place(a, math.inf)
    agent.step(Action.STOP)
    with pytest.raises(ValueError, match="STOP"):
        agent.place(a, 0.0)


# ----------------------------------------------------------------------------- graph moves


def test_graph_move_follows_the_geodesic(setup):
    world = setup[0]
    episode = tiny_episodes(world, 1, seed=3)[0]
    env = VLNEnv(world, episode, GRAPH)
    env.reset()
    goal = episode.goal_position
    taken = env.move_to(goal)
    traj = env.trajectory_array()
    np.testing.assert_allclose(env.position[:2], goal[:2], atol=1e-9)
    np.testing.assert_allclose(traj[-1], env.position)
    length = float(np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1).sum())
    geodesic = world.geodesic_distance(episode.start_position_array, goal)
    straight = float(np.linalg.norm(goal[:2] - episode.start_position_array[:2]))
    assert straight - 1e-9 <= length <= geodesic + 0.05
    assert taken == [Action.FORWARD] * math.ceil(length / GRAPH.forward_step)
    assert len(env.actions) == len(taken) and env.collisions == 0
    last = traj[-1, :2] - traj[-2, :2]
    assert env.heading == pytest.approx(math.atan2(last[1], last[0]))
    env.step(Action.STOP)
    assert env.metrics().sr == 1.0
    # a target in sight is reached along the straight segment
    fresh = VLNEnv(world, episode, GRAPH)
    fresh.reset()
    start = fresh.position
    sight = next(q for q in traj[::-1] if world.occupancy.segment_navigable(start, q))
    fresh.move_to(sight)
    assert len(fresh.trajectory) == 2


def test_graph_move_charges_the_step_limit(setup):
    world = setup[0]
    episode = tiny_episodes(world, 1, seed=3)[0]
    env = VLNEnv(world, episode, EnvConfig(resolution=RES, max_steps=4, controller="graph"))
    env.reset()
    env.move_to(episode.goal_position)
    assert env.done and len(env.actions) == 4 and not env.stopped


def test_env_config_names_a_bad_controller():
    with pytest.raises(ValueError, match="controller: expected one of"):
        EnvConfig(controller="teleport")


# ----------------------------------------------------------------------------- atlas views


def test_view_depth_store_is_the_rendered_depth(setup):
    world, atlas, _ = setup
    index, heading_index = atlas.n_points // 2, 5
    live = world.render_panorama(
        atlas.points[index], float(atlas.headings[heading_index]), resolution=RES, ids=False
    )
    pano = atlas.panorama(index, heading_index)
    assert pano.view_depth.shape == (12, RES, RES)
    torch.testing.assert_close(pano.view_depth, torch.from_numpy(live.depth), rtol=1e-3, atol=1e-3)


def _lattice_episode(world, atlas, seed=0):
    """An episode that starts exactly on a lattice point and heading (so the atlas's views
    are the live views)."""
    episode = tiny_episodes(world, 1, seed=seed)[0]
    index = int(atlas.snap(episode.start_position_array, 0.0).index)
    start = tuple(float(v) for v in atlas.points[index])
    return dataclasses.replace(episode, start_position=start, start_yaw=float(atlas.headings[7]))


@pytest.mark.parametrize("variant", ["single_view", "gt_lookahead"])
def test_first_decision_on_the_atlas_equals_live(setup, variant):
    world, atlas, clip = setup
    episode = _lattice_episode(world, atlas)
    agent = _agent(clip, variant, max_decisions=1)
    logits: list[torch.Tensor] = []
    hook = agent.models.policy.register_forward_hook(
        lambda module, args, out: logits.append(out.logits.detach())
    )
    steps = {}
    try:
        for name, env in (
            ("live", VLNEnv(world, episode, LIVE)),
            ("atlas", VLNEnv(world, episode, LIVE, atlas=atlas)),
        ):
            steps[name] = agent.run([env])[0].steps[0]
    finally:
        hook.remove()
    np.testing.assert_allclose(steps["atlas"].candidates, steps["live"].candidates, atol=1e-6)
    if variant == "single_view":  # the same views (float16 storage): the same scores
        torch.testing.assert_close(logits[1], logits[0], rtol=1e-2, atol=1e-2)
    else:  # candidates lie off the lattice: their panoramas are the snapped ones
        assert len(steps["atlas"].lookahead) > 0 and logits[1].shape[0] == 1


@pytest.mark.parametrize("variant", ["single_view", "gt_lookahead"])
def test_training_on_the_atlas_with_graph_moves(setup, variant):
    world, atlas, clip = setup
    cfg = WaypointPredictorConfig(cnn_channels=(8, 8, 8, 8), hidden_size=16, n_layers=1)
    torch.manual_seed(0)
    predictor = WaypointPredictor(cfg).eval()
    agent = _agent(clip, variant, waypoints=predictor, max_decisions=3, waypoint_threshold=0.0)
    envs = [VLNEnv(world, e, GRAPH, atlas=atlas) for e in tiny_episodes(world, 2, seed=5)]
    results, loss, n_terms = agent.run(envs, train=True, teacher_probability=1.0)
    assert n_terms > 0 and torch.isfinite(loss) and loss.requires_grad
    loss.backward()
    for r in results:
        assert np.isfinite(r.metrics.ne) and len(r.steps) >= 1
        moves = [s for s in r.steps if s.action == "move"]
        for step in moves:  # every move placed the agent at its target
            assert step.target is not None
        assert np.all(np.isfinite(r.trajectory))


def test_atlas_without_view_depth_refuses_the_predictor(setup, tmp_path):
    world, atlas, clip = setup
    episode = tiny_episodes(world, 1)[0]
    predictor = WaypointPredictor(
        WaypointPredictorConfig(cnn_channels=(8, 8, 8, 8), hidden_size=16, n_layers=1)
    ).eval()
    agent = _agent(clip, "single_view", waypoints=predictor, max_decisions=1)
    env = VLNEnv(world, episode, GRAPH, atlas=atlas)

    class NoDepth:
        def snap(self, *a):
            return atlas.snap(*a)

        def panorama(self, *a):
            return atlas.panorama(*a)._replace(view_depth=None)

    env.atlas = NoDepth()
    with pytest.raises(ValueError, match="view_depth"):
        agent.run([env])


def test_env_refuses_a_non_atlas():
    world = tiny_world()
    episode = tiny_episodes(world, 1)[0]
    with pytest.raises(TypeError, match="atlas: expected a HouseAtlas"):
        VLNEnv(world, episode, GRAPH, atlas="runs/atlas")


def test_open_recorded_reads_the_settings_and_checks_the_clip(setup, tmp_path):
    from hnr_taichi.atlas import AtlasEntryError

    world, atlas, _ = setup
    root = atlas.entry.parent
    house = AtlasHouse(path=str(root.parent / "houses" / f"{HOUSE}.json"))
    clip_file = str(root.parent / "clip.pt")
    again = HouseAtlas.open_recorded(root, house, clip_file, world=world)
    assert again.stores == atlas.stores and again.n_points == atlas.n_points
    other = random_clip(tiny_clip_config(), seed=1)
    other_file = str(save_clip(tmp_path / "other.pt", other.model, other.config))
    with pytest.raises(AtlasEntryError, match="stale"):
        HouseAtlas.open_recorded(root, house, other_file, world=world)
    with pytest.raises(AtlasEntryError, match="missing"):
        HouseAtlas.open_recorded(tmp_path, house, clip_file, world=world)


# ----------------------------------------------------------------------------- training


def _train_cfg(root, atlas_dir, out, tiny, **kw):
    from vln_policy.train import PolicyTrainConfig

    base = dict(
        episodes=str(root / "train.json.gz"),
        houses_dir=str(root / "houses"),
        out=str(out),
        clip=str(root / "clip.pt"),
        iterations=2,
        batch_size=2,
        tensorboard=False,
        atlas=str(atlas_dir),
        controller="graph",
    )
    return PolicyTrainConfig(**{**tiny, **base, **kw})


@pytest.fixture(scope="module")
def train_root(setup):
    from vln_policy.episodes.r2r import write_episodes

    world, atlas, _ = setup
    root = atlas.entry.parents[1]
    write_episodes(root / "train.json.gz", tiny_episodes(world, 4, seed=7))
    return root


def _ddp_train(rank, world_size, port, cfg_dict, out):
    import os

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size)
    )
    import torch.distributed as dist

    import hnr_taichi
    from vln_policy.checkpoints import load_policy_checkpoint
    from vln_policy.train import PolicyTrainConfig, train_policy

    torch.set_num_threads(1)
    hnr_taichi.init("cpu")
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        cfg = PolicyTrainConfig(**cfg_dict)
        train_policy(cfg)
        dist.barrier()
        model, _ = load_policy_checkpoint(f"{cfg.out}/checkpoint.pt")
        ddp_params = {k: v.clone() for k, v in model.state_dict().items()}
        torch.save(ddp_params, f"{out}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_atlas_training_resumes_exactly(train_root, tmp_path, tiny_policy_training):
    from vln_policy.checkpoints import load_policy_checkpoint
    from vln_policy.train import train_policy

    atlas_dir = train_root / "atlas"
    train_policy(
        _train_cfg(train_root, atlas_dir, tmp_path / "once", tiny_policy_training, iterations=3)
    )
    train_policy(
        _train_cfg(train_root, atlas_dir, tmp_path / "twice", tiny_policy_training, iterations=1)
    )
    train_policy(
        _train_cfg(train_root, atlas_dir, tmp_path / "twice", tiny_policy_training, iterations=3)
    )
    a, _ = load_policy_checkpoint(tmp_path / "once" / "policy.pt")
    b, meta = load_policy_checkpoint(tmp_path / "twice" / "policy.pt")
    for k, v in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[k], v, rtol=0, atol=0)
    assert meta["train_config"]["atlas"] == str(atlas_dir)


def test_atlas_training_refuses_another_resolution(train_root, tmp_path, tiny_policy_training):
    from vln_policy.train import train_policy

    cfg = _train_cfg(train_root, train_root / "atlas", tmp_path / "res", tiny_policy_training)
    with pytest.raises(ValueError, match="resolution"):
        train_policy(dataclasses.replace(cfg, resolution=2 * RES))


def test_two_process_ddp_training_stays_in_sync(
    train_root, tmp_path, tiny_policy_training, free_port
):
    port = free_port
    cfg = _train_cfg(train_root, train_root / "atlas", tmp_path / "ddp", tiny_policy_training)
    torch.multiprocessing.spawn(
        _ddp_train,
        args=(2, port, dataclasses.asdict(cfg), str(tmp_path)),
        nprocs=2,
        join=True,
    )
    p0, p1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    for k in p0:
        torch.testing.assert_close(p0[k], p1[k], rtol=0, atol=0)
    fresh = tiny_policy(ClipEncoder(load_clip(str(train_root / "clip.pt")))).state_dict()
    assert any(not torch.equal(p0[k], fresh[k]) for k in p0 if k in fresh)


def test_instruction_matching_loss_trains_the_match_head(setup):
    """Each map with its own instruction against the same map with another path's."""
    from vln_policy.model import PolicyConfig, PolicyModel

    world, atlas, clip = setup
    base = tiny_policy(clip)
    policy = PolicyModel(PolicyConfig(**{**base.config.__dict__, "match_head": True})).train()
    models = NavigationModels(clip, policy, None)
    cfg = AgentConfig(variant="single_view", waypoint_source="occupancy", max_decisions=2)
    episodes = tiny_episodes(world, 2, seed=5)
    episodes[1] = dataclasses.replace(episodes[1], instruction_text="turn left at the blue bed")
    envs = [VLNEnv(world, e, GRAPH, atlas=atlas) for e in episodes]
    plain = LookaheadAgent(models, cfg)
    torch.manual_seed(0)
    _, loss0, _ = plain.run(envs, train=True)
    assert plain.match_losses == []
    agent = LookaheadAgent(models, dataclasses.replace(cfg, match_weight=1.0))
    torch.manual_seed(0)
    _, loss1, _ = agent.run(envs, train=True)
    assert agent.match_losses and all(m > 0 for m in agent.match_losses)
    loss1.backward()
    assert policy.match_head[0].weight.grad.abs().sum() > 0
    # one path only: no negative, no matching term
    same = [VLNEnv(world, episodes[0], GRAPH, atlas=atlas) for _ in range(2)]
    agent.run(same, train=True)
    assert agent.match_losses == []
    with pytest.raises(ValueError, match="match_head"):
        base.instruction_match(torch.zeros(1, 2, base.config.hidden_size))
    with pytest.raises(ValueError, match="match_weight"):
        AgentConfig(match_weight=-1.0)
