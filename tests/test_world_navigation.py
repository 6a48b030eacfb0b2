"""Occupancy grid, geodesic distances, shortest paths and the continuous agent."""

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from hnr_taichi.world import Action, Agent, OccupancyGrid, World, mesh_data_from_trimesh


def _room_with_wall() -> trimesh.Trimesh:
    """A 6 x 4 m room (floor at 0) with a 0.2 m thick wall at x = 3 from y = 0 to y = 3,
    leaving a 1 m gap at the top; plus a low 0.5 m box at (1, 1) (an obstacle) and a table
    1.6 m high (taller than the agent: free below)."""
    floor = trimesh.Trimesh([[0, 0, 0], [6, 0, 0], [6, 4, 0], [0, 4, 0]], [[0, 1, 2], [0, 2, 3]])
    outer = trimesh.creation.box(extents=(6, 4, 2.5))
    outer.apply_translation((3, 2, 1.25))
    outer.invert()
    wall = trimesh.creation.box(extents=(0.2, 3, 2.5))
    wall.apply_translation((3, 1.5, 1.25))
    box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    box.apply_translation((1, 1, 0.25))
    high = trimesh.creation.box(extents=(0.6, 0.6, 0.05))
    high.apply_translation((1, 3, 1.6))
    return trimesh.util.concatenate([floor, outer, wall, box, high])


@pytest.fixture(scope="module")
def grid() -> OccupancyGrid:
    return OccupancyGrid.from_mesh(mesh_data_from_trimesh(_room_with_wall()))


def test_occupancy_obstacles_and_radius(grid):
    assert grid.floor_z == pytest.approx(0.0, abs=1e-6)
    assert grid.cell_size == 0.05
    assert grid.is_navigable([0.5, 0.5])
    assert not grid.is_navigable([1.0, 1.0])  # inside the low box
    assert not grid.is_navigable([3.0, 1.0])  # inside the wall
    assert not grid.is_navigable([2.85, 1.0])  # 5 cm from the wall: closer than the radius
    assert grid.is_navigable([2.75, 1.0])  # 15 cm from the wall
    assert grid.is_navigable([1.0, 3.0])  # under the 1.6 m high table
    assert not grid.is_navigable([-1.0, 1.0])  # outside the house
    assert not grid.is_navigable([np.nan, 1.0])
    # area: room minus the wall and box, each grown by the agent radius
    expected = (5.8 * 3.8) - (0.4 * 3.1) - (0.7 * 0.7)
    assert grid.area == pytest.approx(expected, rel=0.04)


def test_geodesic_distance_around_wall(grid):
    a, b = np.array([2.0, 0.5, 0.0]), np.array([4.0, 0.5, 0.0])
    # the shortest way goes around the wall's end at (3, 3) with the agent radius of clearance
    corner = np.array([3.0, 3.0 + 0.1 + 0.1])
    lower = np.linalg.norm(corner - a[:2]) + np.linalg.norm(b[:2] - corner)
    d = grid.geodesic_distance(a, b)
    assert lower - 0.1 < d < lower * 1.03
    path = grid.shortest_path(a, b)
    np.testing.assert_allclose(path[0, :2], a[:2])
    np.testing.assert_allclose(path[-1, :2], b[:2])
    assert path[:, 1].max() > 3.1  # goes around the wall
    # every segment of the polyline is navigable
    for p, q in zip(path[:-1], path[1:], strict=True):
        assert grid.segment_navigable(p, q)
    # straight line when visible
    assert grid.geodesic_distance([4.0, 0.5], [5.0, 2.5]) == pytest.approx(math.hypot(1, 2), 1e-6)


def test_distance_field_consistent(grid):
    field = grid.distance_field([2.0, 0.5])
    assert field.shape == grid.shape
    assert np.isinf(field[~grid.navigable]).all()
    ij = grid.cell_of(np.array([4.0, 0.5]))
    # 16-neighbour Dijkstra: within ~3 % of the string-pulled length
    d = grid.geodesic_distance([2.0, 0.5], [4.0, 0.5])
    assert d <= field[ij[0], ij[1]] + 0.05 <= d * 1.04 + 0.1


def test_unreachable_and_bad_points():
    floor = trimesh.Trimesh([[0, 0, 0], [6, 0, 0], [6, 2, 0], [0, 2, 0]], [[0, 1, 2], [0, 2, 3]])
    wall = trimesh.creation.box(extents=(0.3, 2.0, 2.0))
    wall.apply_translation((3, 1, 1))
    g = OccupancyGrid.from_mesh(
        mesh_data_from_trimesh(trimesh.util.concatenate([floor, wall])), component_point=[1.0, 1.0]
    )
    assert g.is_navigable([1.0, 1.0]) and not g.is_navigable([5.0, 1.0])  # other side dropped
    with pytest.raises(ValueError, match="goal"):
        g.shortest_path([1.0, 1.0], [5.0, 1.0])
    with pytest.raises(ValueError, match="start"):
        g.shortest_path([np.nan, 1.0], [1.5, 1.0])
    with pytest.raises(ValueError, match="cell_size"):
        OccupancyGrid.from_mesh(mesh_data_from_trimesh(floor), cell_size=0.0)


def test_agent_actions(grid):
    agent = Agent(grid, [0.5, 0.5, 0.0], heading=0.0)
    r = agent.step(Action.FORWARD)
    np.testing.assert_allclose(agent.position[:2], [0.75, 0.5], atol=1e-9)
    assert not r.collided
    agent.step(Action.TURN_LEFT)
    assert agent.heading == pytest.approx(math.radians(15))
    agent.step(Action.TURN_RIGHT)
    agent.step(Action.TURN_RIGHT)
    assert agent.heading == pytest.approx(-math.radians(15))
    assert agent.step(Action.STOP).stopped
    with pytest.raises(ValueError, match="STOP"):
        agent.step(Action.FORWARD)
    with pytest.raises(ValueError, match="action"):
        Agent(grid, [0.5, 0.5]).step(7)
    with pytest.raises(ValueError, match="position"):
        Agent(grid, [1.0, 1.0])  # inside the box


def test_agent_slides_along_wall(grid):
    # facing the wall at x = 3 at 45 deg: the step is deflected along +y, not stopped
    start = np.array([2.8, 1.0])
    agent = Agent(grid, start, heading=math.radians(45))
    r = agent.step(Action.FORWARD)
    assert r.collided
    moved = agent.position[:2] - start
    assert moved[1] > 0.15  # slid along the wall
    assert agent.position[0] < 2.9 - 1e-9 + 0.05  # did not enter the wall's clearance
    assert grid.is_navigable(agent.position)
    # head-on into the wall: blocked, no sliding sideways
    agent = Agent(grid, [2.8, 1.0], heading=0.0)
    agent.step(Action.FORWARD)
    assert abs(agent.position[1] - 1.0) < 0.03 and agent.position[0] < 2.9


@settings(max_examples=20, deadline=None)
@given(
    st.lists(
        st.sampled_from([Action.FORWARD, Action.FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT]),
        min_size=10,
        max_size=60,
    ),
    st.floats(-math.pi, math.pi),
)
def test_agent_never_leaves_navigable_region(grid, actions, heading):
    agent = Agent(grid, [2.0, 2.0], heading=heading)
    for a in actions:
        before = agent.position
        r = agent.step(a)
        assert grid.is_navigable(r.state.position)
        assert np.linalg.norm(agent.position - before) <= 0.25 + 1e-9  # sliding never adds


def test_world_agent_in_generated_house():
    world = World.from_seed(2, 3)
    rng = np.random.default_rng(0)
    start = world.sample_navigable_point(rng)[0]
    agent = Agent(world.occupancy, start, heading=float(rng.uniform(-math.pi, math.pi)))
    for _ in range(40):
        agent.step(Action.FORWARD)
        assert world.is_navigable(agent.position)


def test_huge_mesh_refused():
    plane = trimesh.Trimesh([[0, 0, 0], [500, 0, 0], [500, 500, 0]], [[0, 1, 2]])
    with pytest.raises(ValueError, match="cell_size"):
        OccupancyGrid.from_mesh(mesh_data_from_trimesh(plane))


def _polyline_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1).sum())


def test_path_tree_gives_paths_as_short_as_per_start_dijkstra(grid):
    goal = np.array([4.0, 0.5, 0.0])
    tree = grid.path_tree(goal)
    rng = np.random.default_rng(0)
    for start in grid.sample_navigable(rng, 20):
        direct = grid.shortest_path(start, goal)
        reused = grid.shortest_path(start, goal, tree)
        np.testing.assert_allclose(reused[0, :2], start[:2])
        np.testing.assert_allclose(reused[-1, :2], goal[:2])
        for p, q in zip(reused[:-1], reused[1:], strict=True):
            assert grid.segment_navigable(p, q)
        # ties may pick other cells; the string-pulled lengths agree to a cell or so
        assert _polyline_length(reused) == pytest.approx(_polyline_length(direct), abs=0.1)
    with pytest.raises(ValueError, match="tree"):
        grid.shortest_path([2.0, 0.5, 0.0], [5.0, 2.5, 0.0], tree)


def _two_islands() -> OccupancyGrid:
    """A 6 x 2 m floor cut in two by a wall at x = 3, both sides navigable (from_mesh keeps
    one component; this grid keeps both)."""
    floor = trimesh.Trimesh([[0, 0, 0], [6, 0, 0], [6, 2, 0], [0, 2, 0]], [[0, 1, 2], [0, 2, 3]])
    wall = trimesh.creation.box(extents=(0.3, 2.0, 2.0))
    wall.apply_translation((3, 1, 1))
    g = OccupancyGrid.from_mesh(mesh_data_from_trimesh(trimesh.util.concatenate([floor, wall])))
    ij = np.stack(np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij"), -1)
    xy = g.cell_centre(ij.reshape(-1, 2)).reshape(*g.shape, 2)
    x, y = xy[..., 0], xy[..., 1]
    nav = g.free & (np.abs(x - 3.0) > 0.5) & (x > 0.3) & (x < 5.7) & (y > 0.3) & (y < 1.7)
    return OccupancyGrid(g.origin, g.cell_size, g.floor_z, g.free, nav)


@pytest.fixture(scope="module")
def islands() -> OccupancyGrid:
    return _two_islands()


def test_components_tell_the_two_sides_of_a_wall_apart(islands):
    g = islands
    left, right = g.component_of([1.0, 1.0]), g.component_of([5.0, 1.0, 0.0])
    assert left >= 0 and right >= 0 and left != right
    assert g.component_of([1.5, 0.8]) == left
    labels = g.component_of(np.array([[1.0, 1.0], [5.0, 1.0], [3.0, 1.0], [np.nan, 1.0]]))
    assert labels.tolist() == [left, right, -1, -1]  # the wall and NaN are not navigable
    assert math.isinf(g.geodesic_distance([1.0, 1.0], [5.0, 1.0]))
    with pytest.raises(ValueError, match="points"):
        g.component_of(np.zeros((2, 4)))


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(0.0, 6.0), min_size=2, max_size=2),
    st.lists(st.floats(0.0, 2.0), min_size=2, max_size=2),
)
def test_same_component_exactly_when_the_geodesic_distance_is_finite(islands, xs, ys):
    g = islands
    a, b = np.array([xs[0], ys[0]]), np.array([xs[1], ys[1]])
    la, lb = g.component_of(a), g.component_of(b)
    assert (la >= 0) == bool(g.is_navigable(a)) and (lb >= 0) == bool(g.is_navigable(b))
    if la >= 0 and lb >= 0:
        assert (la == lb) == math.isfinite(g.geodesic_distance(a, b))
