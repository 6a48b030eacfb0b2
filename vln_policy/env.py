"""A continuous VLN-CE environment over a synthetic (or any) :class:`~hnr_taichi.world.World`.

The agent is :class:`hnr_taichi.world.Agent` (radius 0.1 m, FORWARD 0.25 m, TURN 15 deg, STOP,
sliding collisions; it never leaves the navigable region). Observations follow DESIGN.md: a
12-view RGB-D panorama at the agent's floor point, view k looking at ``heading + k * 30 deg``
(counter-clockwise), cameras 1.25 m above the floor, HFOV 90 deg, depth in metres.

High-level (ETPNav-style) controllers move the agent with :meth:`VLNEnv.move_to`, which turns
and steps with low-level actions toward a target point along the world's shortest path and
returns the actions it took; :func:`actions_to_target` is the same controller on a bare agent
(the episode generator uses it for dense ground truth).

Graph-level moves (``EnvConfig(controller="graph")``, policy training): ``move_to`` puts the
agent at the target along the world's shortest path in one go (the straight segment when it
stays navigable; the trajectory gets the path's vertices, the heading is the direction of the
path's last segment) and charges
``ceil(length / forward_step)`` FORWARD actions to the step limit; no collision can happen.
Evaluation always runs the low-level controller.

Observations from a feature atlas (``VLNEnv(..., atlas=HouseAtlas)``, policy training only):
the pose is snapped to the atlas lattice and ``Observation.views`` holds the stored views of
the snapped panorama (CLIP embeddings, grid features, depth); ``rgb`` is None and ``depth`` is
the stored full-resolution depth when the atlas has it. Nothing is rendered.

Example::

    world = World.from_seed(0, n_rooms=4)
    env = VLNEnv(world, episode, EnvConfig(resolution=64))
    obs = env.reset()
    env.move_to(episode.goal_position)
    obs, done, info = env.step(Action.STOP)
    info["metrics"].sr  # 1.0
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hnr_taichi import checks
from hnr_taichi.geometry import wrap_angle
from hnr_taichi.world import Action, Agent, World
from vln_policy import metrics as vm
from vln_policy.episodes.r2r import Episode, GroundTruth

__all__ = [
    "EnvConfig",
    "Observation",
    "VLNEnv",
    "actions_to_target",
    "controller_action",
]

logger = logging.getLogger(__name__)

CONTROLLERS = ("actions", "graph")


@dataclass(frozen=True)
class EnvConfig:
    """Settings of :class:`VLNEnv`."""

    max_steps: int = 500  # action limit per episode; reaching it ends the episode unstopped
    resolution: int = 224  # side in pixels of each square panorama view
    render: bool = True  # render the panorama in observations (False: pose and text only)
    forward_step: float = 0.25  # metres per FORWARD
    turn_angle_deg: float = 15.0  # degrees per TURN_LEFT / TURN_RIGHT
    success_distance: float = vm.SUCCESS_DISTANCE  # success radius d_s in metres
    controller_tolerance: float = 0.2  # move_to stops within this distance of the target (m)
    controller_max_actions: int = 400  # move_to gives up after this many actions
    controller: str = "actions"  # move_to: "actions" (low-level controller) or "graph" (placed)

    def __post_init__(self) -> None:
        for name in ("max_steps", "resolution", "controller_max_actions"):
            v = checks.integer(name, getattr(self, name), minimum=1, wrong_type=ValueError)
            object.__setattr__(self, name, v)
        for name in ("forward_step", "turn_angle_deg", "success_distance"):
            checks.number(name, getattr(self, name), above=0, wrong_type=ValueError)
        checks.flag("render", self.render)
        checks.one_of("controller", self.controller, CONTROLLERS)
        checks.number(
            "controller_tolerance", self.controller_tolerance, above=0, wrong_type=ValueError
        )


@dataclass(frozen=True)
class Observation:
    """What the agent sees after reset or an action.

    Attributes:
        rgb: ``[12, H, W, 3]`` uint8 panorama (None when the config does not render).
        depth: ``[12, H, W]`` float32 z-depth in metres, 0 = no return (None when not rendered).
        position: ``[3]`` float64 agent floor point (world frame).
        heading: agent heading in radians, counter-clockwise from +x, in [-pi, pi).
        instruction: the episode's instruction text.
        step: actions taken so far.
        views: the atlas views of the snapped panorama (`hnr_taichi.atlas.AtlasViews`; None
            without an atlas).
        snap: where the pose was snapped (`hnr_taichi.atlas.Snap`; None without an atlas).
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    position: np.ndarray
    heading: float
    instruction: str
    step: int
    views: Any = None
    snap: Any = None


def controller_action(
    world: World,
    position: np.ndarray,
    heading: float,
    target: np.ndarray,
    turn_angle: float = math.radians(15.0),
    tolerance: float = 0.2,
    cache: dict[str, Any] | None = None,
    memo: dict[str, Any] | None = None,
) -> Action | None:
    """One low-level action toward ``target`` along the world's shortest path.

    Turns (by ``turn_angle`` radians) toward the next vertex of ``world.shortest_path``
    until the heading is within half a turn of it, then moves FORWARD. Returns None when the
    agent is already within ``tolerance`` metres (2-D) of the target.

    ``cache``: a dict kept across the actions toward one target; it holds the target's
    shortest-path tree (one Dijkstra per target instead of one per action).
    ``memo`` (without ``cache``): a dict kept across the actions toward one target; it holds
    the last position's shortest path, reused while the position does not change (turns), so
    the actions are those of one Dijkstra per action, with one per position.

    Raises:
        ValueError: the target is not reachable from ``position``.
    """
    p = np.asarray(position, float)
    t = np.asarray(target, float)
    if float(np.linalg.norm(t[:2] - p[:2])) <= tolerance:
        return None
    tree = None
    if cache is not None:
        tree = cache.get("tree")
        if tree is None:
            tree = cache["tree"] = world.occupancy.path_tree(t)
        path = world.shortest_path(p, t, tree)
    elif memo is not None:
        # a turn leaves the position as it was: its path is the previous action's, exactly
        key = (p.tobytes(), t.tobytes())
        if memo.get("key") != key:
            memo["key"], memo["path"] = key, world.shortest_path(p, t)
        path = memo["path"]
    else:
        path = world.shortest_path(p, t)
    wp = t
    for q in path[1:]:
        if float(np.linalg.norm(q[:2] - p[:2])) > 1e-3:
            wp = q
            break
    desired = math.atan2(wp[1] - p[1], wp[0] - p[0])
    err = wrap_angle(desired - heading)
    if abs(err) > 0.5 * turn_angle + 1e-6:
        return Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT
    return Action.FORWARD


def _drive(
    world: World,
    pose: Callable[[], tuple[np.ndarray, float]],
    apply: Callable[[Action], bool],
    target: np.ndarray,
    turn_angle: float,
    tolerance: float,
    max_actions: int,
    reuse_tree: bool = False,
) -> list[Action]:
    """The controller loop shared by `actions_to_target` and `VLNEnv.move_to`.

    ``reuse_tree``: plan on one shortest-path tree rooted at the target (one Dijkstra per
    target, `VLNEnv.move_to`) instead of a Dijkstra from the agent after every action
    (`actions_to_target`, which writes the ground truth). Both follow shortest paths; they
    break ties between equally short grid paths differently.

    ``pose()`` gives (position, heading); ``apply(action)`` steps and returns True when the
    caller must stop (episode over). A FORWARD that makes no progress (against a wall at a
    quantised heading) is retried once a turn to either side; then the controller gives up.
    """
    taken: list[Action] = []
    recovery: list[Action] = []
    failures = 0
    cache: dict[str, Any] | None = {} if reuse_tree else None
    memo: dict[str, Any] = {}
    while len(taken) < max_actions:
        p, h = pose()
        if recovery:
            a = recovery.pop(0)
        else:
            a = controller_action(world, p, h, target, turn_angle, tolerance, cache, memo)
        if a is None:
            return taken
        taken.append(a)
        if apply(a):
            return taken
        if a == Action.FORWARD:
            q, _ = pose()
            if float(np.linalg.norm(q[:2] - p[:2])) < 1e-3:
                failures += 1
                if failures == 1:
                    recovery = [Action.TURN_LEFT, Action.FORWARD]
                elif failures == 2:
                    recovery = [Action.TURN_RIGHT, Action.TURN_RIGHT, Action.FORWARD]
                else:
                    logger.warning("controller: stuck at %s on the way to %s", q, target)
                    return taken
            elif not recovery:
                failures = 0
    logger.warning("controller: gave up after %d actions short of %s", max_actions, target)
    return taken


def actions_to_target(
    agent: Agent,
    world: World,
    target: Any,
    tolerance: float = 0.2,
    max_actions: int = 400,
    trace: list[np.ndarray] | None = None,
) -> list[Action]:
    """Drive ``agent`` to ``target`` ``[3]`` with low-level actions; returns the actions taken.

    The agent is stepped in place; when ``trace`` is given, the position ``[3]`` after every
    action is appended to it. Stops once within ``tolerance`` m of the target, after
    ``max_actions`` actions, or when stuck against a wall (both logged as warnings).
    """
    t = np.asarray(target, float).reshape(-1)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ValueError(f"target: expected a finite point [3], got {t.tolist()}")

    def apply(a: Action) -> bool:
        agent.step(a)
        if trace is not None:
            trace.append(agent.position)
        return False

    return _drive(
        world,
        lambda: (agent.position, agent.heading),
        apply,
        t,
        agent.turn_angle,
        tolerance,
        max_actions,
    )


class VLNEnv:
    """One VLN-CE episode in a world.

    Args:
        world: the world the episode is in (its geodesic distance scores the episode).
        episode: start pose, goal, instruction and reference path (world frame).
        config: environment settings.
        ground_truth: optional dense ground truth; its locations are the nDTW reference
            (otherwise the episode's reference path, or start and goal).
        atlas: a `hnr_taichi.atlas.HouseAtlas` of the world: observations are read from it
            (snapped to its lattice) instead of rendered (training only).

    Raises:
        ValueError: naming the episode, when its start is not navigable or its goal cannot be
            reached from the start.
    """

    def __init__(
        self,
        world: World,
        episode: Episode,
        config: EnvConfig | None = None,
        ground_truth: GroundTruth | None = None,
        atlas: Any = None,
    ):
        if not isinstance(world, World):
            raise TypeError(f"world: expected a World, got {type(world).__name__}")
        if not isinstance(episode, Episode):
            raise TypeError(f"episode: expected an Episode, got {type(episode).__name__}")
        config = EnvConfig() if config is None else config
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config: expected an EnvConfig, got {type(config).__name__}")
        if ground_truth is not None and ground_truth.episode_id != episode.episode_id:
            raise ValueError(
                f"ground_truth: expected the record of episode {episode.episode_id!r}, "
                f"got {ground_truth.episode_id!r}"
            )
        if atlas is not None and not callable(getattr(atlas, "snap", None)):
            raise TypeError(f"atlas: expected a HouseAtlas, got {type(atlas).__name__}")
        self.world = world
        self.episode = episode
        self.config = config
        self.ground_truth = ground_truth
        self.atlas = atlas
        eid = episode.episode_id
        start = episode.start_position_array
        if not bool(world.is_navigable(start[None])[0]):
            raise ValueError(
                f"episode {eid}: start_position: expected a navigable point in "
                f"{world.name}, got {start.tolist()}"
            )
        try:
            self.shortest_length = float(world.geodesic_distance(start, episode.goal_position))
        except ValueError as exc:
            raise ValueError(f"episode {eid}: goal: {exc}") from exc
        if not math.isfinite(self.shortest_length):
            raise ValueError(
                f"episode {eid}: goal: expected a goal reachable from the start in "
                f"{world.name}, got unreachable {episode.goal_position.tolist()}"
            )
        self._goal_field: np.ndarray | None = None
        self.agent: Agent | None = None
        self.trajectory: list[np.ndarray] = []
        self.actions: list[Action] = []
        self.done = False
        self.stopped = False
        self.collisions = 0

    # ------------------------------------------------------------------ episode control
    def reset(self) -> Observation:
        """Put the agent at the episode's start pose; returns the first observation."""
        self.agent = Agent(
            self.world.occupancy,
            self.episode.start_position_array,
            self.episode.start_yaw,
            forward_step=self.config.forward_step,
            turn_angle_deg=self.config.turn_angle_deg,
        )
        self.trajectory = [self.agent.position]
        self.actions = []
        self.done = False
        self.stopped = False
        self.collisions = 0
        return self.observe()

    def _require_running(self) -> Agent:
        if self.agent is None:
            raise RuntimeError(f"episode {self.episode.episode_id}: call reset() first")
        if self.done:
            raise ValueError(
                f"action: episode {self.episode.episode_id} is over "
                f"({'stopped' if self.stopped else 'step limit reached'}); call reset()"
            )
        return self.agent

    def _apply(self, action: Action | int) -> bool:
        """Apply one action without rendering; returns True when the episode ended."""
        agent = self._require_running()
        result = agent.step(action)
        a = Action(int(action))
        self.actions.append(a)
        self.trajectory.append(agent.position)
        self.collisions += int(result.collided)
        if result.stopped:
            self.stopped = True
            self.done = True
        elif len(self.actions) >= self.config.max_steps:
            self.done = True
            logger.info(
                "episode %s: step limit %d reached", self.episode.episode_id, len(self.actions)
            )
        return self.done

    def step(self, action: Action | int) -> tuple[Observation, bool, dict[str, Any]]:
        """Apply one action.

        Returns:
            ``(observation, done, info)``; info has ``collided`` (this action), ``n_steps`` and,
            when done, ``metrics`` (`EpisodeMetrics` or `EpisodeFailure`).

        Raises:
            ValueError: an unknown action, or the episode is over.
        """
        n_coll = self.collisions
        done = self._apply(action)
        info: dict[str, Any] = {
            "collided": self.collisions > n_coll,
            "n_steps": len(self.actions),
        }
        if done:
            info["metrics"] = self.metrics()
        return self.observe(), done, info

    def move_to(
        self, target: Any, tolerance: float | None = None, max_actions: int | None = None
    ) -> list[Action]:
        """Walk toward ``target`` ``[3]`` along the shortest path with low-level actions.

        Stops within ``tolerance`` m (config default), after ``max_actions`` actions, or when
        the step limit ends the episode. Never calls STOP. Returns the actions taken.
        """
        agent = self._require_running()
        t = np.asarray(target, float).reshape(-1)
        if t.shape != (3,) or not np.isfinite(t).all():
            raise ValueError(f"target: expected a finite point [3], got {t.tolist()}")
        tol = self.config.controller_tolerance if tolerance is None else float(tolerance)
        limit = self.config.controller_max_actions if max_actions is None else int(max_actions)
        if self.config.controller == "graph":
            return self._place(agent, t, tol)
        return _drive(
            self.world,
            lambda: (agent.position, agent.heading),
            self._apply,
            t,
            agent.turn_angle,
            tol,
            limit,
            reuse_tree=True,
        )

    teleport = move_to  # ETPNav's "teleport" to a graph node, executed with low-level actions

    def _place(self, agent: Agent, target: np.ndarray, tolerance: float) -> list[Action]:
        """The graph-level move (see the module docstring)."""
        p = agent.position
        if float(np.linalg.norm(target[:2] - p[:2])) <= tolerance:
            return []
        if self.world.occupancy.segment_navigable(p, target):  # in sight: the straight line
            pts = np.stack([p, target])
        else:
            path = np.asarray(self.world.shortest_path(p, target), float).reshape(-1, 3)
            pts = np.concatenate([p[None], path[1:], target[None]])
        seg = np.diff(pts[:, :2], axis=0)
        length = np.linalg.norm(seg, axis=1)
        moving = np.nonzero(length > 1e-6)[0]
        if len(moving) == 0:
            return []
        last = seg[moving[-1]]
        heading = math.atan2(float(last[1]), float(last[0]))
        agent.place(target, heading)
        n_forward = max(1, math.ceil(float(length.sum()) / self.config.forward_step - 1e-9))
        n_forward = min(n_forward, self.config.max_steps - len(self.actions))
        self.trajectory.extend(q.copy() for q in pts[1:][length > 1e-6])
        self.trajectory[-1] = agent.position
        taken = [Action.FORWARD] * n_forward
        self.actions.extend(taken)
        if len(self.actions) >= self.config.max_steps:
            self.done = True
            logger.info(
                "episode %s: step limit %d reached", self.episode.episode_id, len(self.actions)
            )
        return taken

    # ------------------------------------------------------------------ observation / metrics
    def observe(self) -> Observation:
        """The observation at the agent's current pose (renders when the config says so)."""
        if self.agent is None:
            raise RuntimeError(f"episode {self.episode.episode_id}: call reset() first")
        pos = self.agent.position
        rgb = depth = None
        if self.atlas is not None:
            snap = self.atlas.snap(pos, self.agent.heading)
            views = self.atlas.panorama(snap.index, snap.heading_index)
            if views.view_depth is not None:
                depth = views.view_depth.numpy()
            return Observation(
                None,
                depth,
                pos,
                self.agent.heading,
                self.episode.instruction_text,
                len(self.actions),
                views,
                snap,
            )
        if self.config.render:
            r = self.world.render_panorama(
                pos, self.agent.heading, resolution=self.config.resolution, ids=False
            )
            rgb, depth = r.rgb, r.depth
        return Observation(
            rgb, depth, pos, self.agent.heading, self.episode.instruction_text, len(self.actions)
        )

    @property
    def position(self) -> np.ndarray:
        """``[3]`` current agent floor point."""
        if self.agent is None:
            raise RuntimeError(f"episode {self.episode.episode_id}: call reset() first")
        return self.agent.position

    @property
    def heading(self) -> float:
        if self.agent is None:
            raise RuntimeError(f"episode {self.episode.episode_id}: call reset() first")
        return self.agent.heading

    def trajectory_array(self) -> np.ndarray:
        """Positions ``[n_actions + 1, 3]`` after every action (start first)."""
        return np.asarray(self.trajectory, float).reshape(-1, 3)

    def _goal_distances(self, path: np.ndarray) -> np.ndarray:
        grid = self.world.occupancy
        if self._goal_field is None:
            self._goal_field = grid.distance_field(self.episode.goal_position)
        ij = grid.cell_of(path)
        nx, ny = grid.shape
        ij = np.clip(ij, 0, [nx - 1, ny - 1])
        return self._goal_field[ij[:, 0], ij[:, 1]].astype(float)

    def metrics(self) -> vm.EpisodeMetrics | vm.EpisodeFailure:
        """TL, NE, OSR, SR, SPL, nDTW, SDTW of the trajectory so far (see `vln_policy.metrics`).

        The stop-goal distance is the world's exact geodesic distance; the per-step distances
        used for OSR come from the goal's grid distance field.
        """
        traj = self.trajectory_array()
        keep = np.ones(len(traj), bool)
        keep[1:] = np.linalg.norm(np.diff(traj, axis=0), axis=1) > 1e-9
        path = traj[keep]
        if self.ground_truth is not None:
            reference = self.ground_truth.locations_array
        elif len(self.episode.reference_path):
            reference = self.episode.reference_path_array
        else:
            reference = np.stack([self.episode.start_position_array, self.episode.goal_position])
        goal = self.episode.goal_position
        d_goal = self._goal_distances(path)
        d_goal[-1] = float(self.world.geodesic_distance(path[-1], goal))
        return vm.episode_metrics(
            self.episode.episode_id,
            path,
            reference,
            goal,
            self.world.geodesic_distance,
            stopped=self.stopped,
            shortest_length=self.shortest_length,
            success_distance=self.config.success_distance,
            goal_distances=d_goal,
        )
