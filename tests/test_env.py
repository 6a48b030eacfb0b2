"""VLNEnv: reset / step / STOP / step limit, collisions, the controller, ground-truth metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hnr_taichi.world import Action, World
from vln_policy.env import EnvConfig, VLNEnv, actions_to_target
from vln_policy.episodes.generator import GeneratorConfig, generate_split, house_name
from vln_policy.episodes.r2r import Episode, Goal

SEED, ROOMS = 1000, 5


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_seed(SEED, n_rooms=ROOMS, name=house_name(SEED, ROOMS))


@pytest.fixture(scope="module")
def split(world):
    cfg = GeneratorConfig(seed=7, paths_per_house=2, instructions_per_path=1)
    return generate_split([world], cfg, "val_unseen")


def _episode(world: World, start, goal, eid: str = "1", yaw: float = 0.0) -> Episode:
    return Episode(
        episode_id=eid,
        trajectory_id=1,
        scene_id=world.name,
        start_position=tuple(start),
        start_yaw=yaw,
        goals=(Goal(tuple(goal)),),
        instruction_text="walk to the goal",
    )


def _far_pair(world: World, rng: np.random.Generator, lo: float = 3.0):
    while True:
        a, b = world.sample_navigable_point(rng, 2)
        d = world.geodesic_distance(a, b)
        if lo <= d < math.inf:
            return a, b


def test_reset_observation_follows_conventions(world, split):
    ep = split.episodes[0]
    env = VLNEnv(world, ep, EnvConfig(resolution=32))
    obs = env.reset()
    assert obs.rgb.shape == (12, 32, 32, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth.shape == (12, 32, 32) and obs.depth.dtype == np.float32
    assert 0.0 <= float(obs.depth.min()) and float(obs.depth.max()) <= 10.0
    np.testing.assert_allclose(obs.position, ep.start_position_array, atol=1e-9)
    assert obs.heading == pytest.approx(ep.start_yaw)
    assert obs.instruction == ep.instruction_text and obs.step == 0
    # view 0 is the world's panorama at the agent heading
    ref = world.render_panorama(obs.position, obs.heading, resolution=32, ids=False)
    np.testing.assert_array_equal(obs.rgb, ref.rgb)


def test_step_turn_forward_and_stop(world):
    rng = np.random.default_rng(0)
    a, b = _far_pair(world, rng)
    env = VLNEnv(world, _episode(world, a, b), EnvConfig(render=False))
    obs = env.reset()
    assert obs.rgb is None
    obs, done, info = env.step(Action.TURN_LEFT)
    assert not done and obs.heading == pytest.approx(math.radians(15.0))
    assert info["n_steps"] == 1
    obs, done, _ = env.step(Action.STOP)
    assert done and env.stopped
    with pytest.raises(ValueError, match="is over"):
        env.step(Action.FORWARD)


def test_step_limit_ends_unstopped(world):
    rng = np.random.default_rng(1)
    a, b = _far_pair(world, rng)
    env = VLNEnv(world, _episode(world, a, b), EnvConfig(render=False, max_steps=3))
    env.reset()
    dones = [env.step(Action.TURN_RIGHT)[1] for _ in range(3)]
    assert dones == [False, False, True]
    assert not env.stopped
    m = env.metrics()
    assert m.sr == 0.0


def test_collisions_never_leave_navigable_region(world):
    rng = np.random.default_rng(2)
    a, b = _far_pair(world, rng)
    env = VLNEnv(world, _episode(world, a, b), EnvConfig(render=False, max_steps=400))
    env.reset()
    acts = rng.choice([Action.FORWARD, Action.FORWARD, Action.FORWARD, Action.TURN_LEFT], 300)
    for act in acts:
        env.step(act)
    traj = env.trajectory_array()
    assert env.collisions > 0  # 300 mostly-forward steps do hit walls
    assert world.is_navigable(traj).all()


def test_bad_episode_errors_name_the_episode(world):
    rng = np.random.default_rng(3)
    a, b = _far_pair(world, rng)
    outside = np.array([-50.0, -50.0, 0.0])
    with pytest.raises(ValueError, match="episode 42: start_position"):
        VLNEnv(world, _episode(world, outside, b, eid="42"))
    with pytest.raises(ValueError, match="episode 43: goal"):
        VLNEnv(world, _episode(world, a, [-40.0, -40.0, 0.0], eid="43"))
    with pytest.raises(ValueError, match="max_steps"):
        EnvConfig(max_steps=0)


def test_unreachable_goal_names_the_episode(world, monkeypatch):
    rng = np.random.default_rng(6)
    a, b = _far_pair(world, rng)
    monkeypatch.setattr(world, "geodesic_distance", lambda s, g: math.inf)
    with pytest.raises(ValueError, match="episode 44: goal: expected a goal reachable"):
        VLNEnv(world, _episode(world, a, b, eid="44"))


def test_controller_reaches_target_along_shortest_path(world):
    rng = np.random.default_rng(4)
    a, b = _far_pair(world, rng, lo=4.0)
    env = VLNEnv(world, _episode(world, a, b), EnvConfig(render=False))
    env.reset()
    taken = env.move_to(b)
    assert taken and Action.STOP not in taken
    assert np.linalg.norm(env.position[:2] - b[:2]) <= 0.2
    tl = float(np.linalg.norm(np.diff(env.trajectory_array(), axis=0), axis=1).sum())
    assert tl <= 1.15 * world.geodesic_distance(a, b) + 0.5
    _, done, info = env.step(Action.STOP)
    assert done and info["metrics"].sr == 1.0 and info["metrics"].spl > 0.85


def test_actions_to_target_on_bare_agent(world):
    from hnr_taichi.world import Agent

    rng = np.random.default_rng(5)
    a, b = _far_pair(world, rng)
    agent = Agent(world.occupancy, a, 1.0)
    acts = actions_to_target(agent, world, b)
    assert set(acts) <= {Action.FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT}
    assert np.linalg.norm(agent.position[:2] - b[:2]) <= 0.2


def test_following_ground_truth_gives_perfect_metrics(world, split):
    for ep, gt in zip(split.episodes, split.ground_truth, strict=True):
        env = VLNEnv(world, ep, EnvConfig(render=False), ground_truth=gt)
        env.reset()
        done, info = False, {}
        for a in gt.actions:
            _, done, info = env.step(a)
        assert done and env.stopped
        m = info["metrics"]
        assert m.sr == 1.0 and m.osr == 1.0
        assert m.spl > 0.9
        assert m.ndtw > 0.99
        np.testing.assert_allclose(env.trajectory_array()[-1], gt.locations_array[-1], atol=1e-9)


def _detour_pair(world: World, rng: np.random.Generator):
    """Two points under 2.5 m apart in a straight line whose geodesic, through a door, is over
    3.5 m: the metrics must read the geodesic, not the straight line."""
    for _ in range(20000):
        a, b = world.sample_navigable_point(rng, 2)
        line = float(np.linalg.norm(a[:2] - b[:2]))
        if line < 2.5:
            geo = world.geodesic_distance(a, b)
            if 3.5 < geo < math.inf:
                return a, b, line, geo
    raise AssertionError("no pair with a detour in the test house")


def test_metrics_use_the_geodesic_not_the_straight_line(world):
    """NE, SR and OSR of an agent that stops at once 2.5 m (straight line) but over 3.5 m (by
    the geodesic) from the goal: a failure. SPL of one that walks around: near 1 against the
    geodesic, well under 1 against the straight line."""
    rng = np.random.default_rng(11)
    a, b, line, geo = _detour_pair(world, rng)
    env = VLNEnv(world, _episode(world, a, b), EnvConfig(render=False))
    env.reset()
    _, done, info = env.step(Action.STOP)
    m = info["metrics"]
    assert done and m.ne == pytest.approx(geo) and m.ne > line + 1.0
    assert m.sr == 0.0 and m.osr == 0.0 and m.spl == 0.0

    env = VLNEnv(world, _episode(world, a, b, eid="2"), EnvConfig(render=False))
    env.reset()
    env.move_to(b)
    _, done, info = env.step(Action.STOP)
    m = info["metrics"]
    assert done and m.sr == 1.0 and m.ne < 0.5
    assert m.spl == pytest.approx(geo / max(geo, m.tl)) and m.spl > 0.75
    assert line / m.tl < 0.7  # what a straight-line SPL would have given
