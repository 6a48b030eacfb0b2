"""Dense nDTW references for episodes that come without a ground-truth file.

nDTW compares the agent's positions, one after every action, with a reference sampled the same
way. A sparse ``reference_path`` (4-7 nodes) against a dense trajectory makes DTW grow with
every agent step while the normalisation counts only the few nodes, so nDTW collapses toward 0.
VLN-CE's ground truth is the geodesic path through the reference points walked by the agent at
its own forward step; :func:`reference_ground_truth` builds it the same way, and it is the very
construction the synthetic generator uses for the shipped ``*_gt.json.gz`` files
(:func:`walk_reference`): the continuous agent starts at the first node with the episode's
heading and follows the shortest path to each next node with the low-level controller
(`vln_policy.env.actions_to_target`), recording its position after every FORWARD.

Example::

    gt = reference_ground_truth(world, episode)   # GroundTruth, locations [n, 3]
    env = VLNEnv(world, episode, ground_truth=gt)
"""

from __future__ import annotations

import logging
import math

import numpy as np

from hnr_taichi.world import Action, Agent, World
from vln_policy.episodes.r2r import ACTIONS, Episode, GroundTruth

__all__ = ["REFERENCE_TOLERANCE", "reference_ground_truth", "walk_reference"]

logger = logging.getLogger(__name__)

REFERENCE_TOLERANCE = 0.2
"""Metres: the walker takes a node as reached within this distance (the generator's
``GeneratorConfig.gt_tolerance``)."""


def walk_reference(
    world: World,
    nodes: np.ndarray,
    start_yaw: float,
    tolerance: float = REFERENCE_TOLERANCE,
    forward_step: float = 0.25,
    turn_angle_deg: float = 15.0,
    skip_unreachable: bool = False,
) -> tuple[np.ndarray, list[int]]:
    """Walk the agent through ``nodes`` ``[n_nodes, 3]``: dense locations and the actions.

    The agent starts at ``nodes[0]`` facing ``start_yaw`` and drives to each next node along
    the world's shortest path. Returns the locations ``[1 + n_forward, 3]`` (the start, then
    one after every FORWARD) and the action ids, ending in STOP.

    Args:
        world: the world the nodes lie in.
        nodes: reference points; the first is the start (it must be navigable).
        start_yaw: start heading in radians.
        tolerance: a node counts as reached within this many metres.
        forward_step, turn_angle_deg: the agent's action sizes.
        skip_unreachable: False: a node off the navigable region or unreachable raises.
            True: it is skipped (logged) and the walk goes on to the next one.

    Raises:
        ValueError: the start is not navigable, or (``skip_unreachable`` False) a node
            cannot be reached.
    """
    from vln_policy.env import actions_to_target  # env imports this package's r2r module

    pts = np.asarray(nodes, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("nodes: expected at least one reference point, got none")
    agent = Agent(
        world.occupancy,
        pts[0],
        start_yaw,
        forward_step=forward_step,
        turn_angle_deg=turn_angle_deg,
    )
    locs = [agent.position]
    actions: list[int] = []
    for k, target in enumerate(pts[1:], start=1):
        trace: list[np.ndarray] = []
        try:
            taken = actions_to_target(agent, world, target, tolerance=tolerance, trace=trace)
        except ValueError as exc:
            if not skip_unreachable:
                raise
            logger.warning("reference: skipping node %d %s: %s", k, target.tolist(), exc)
            continue
        for a, pos in zip(taken, trace, strict=True):
            actions.append(int(a))
            if a == Action.FORWARD:
                locs.append(pos)
    actions.append(int(Action.STOP))
    return np.asarray(locs), actions


def reference_ground_truth(
    world: World,
    episode: Episode,
    tolerance: float = REFERENCE_TOLERANCE,
    forward_step: float = 0.25,
    turn_angle_deg: float = 15.0,
) -> GroundTruth:
    """The dense ground truth of ``episode``, built as VLN-CE (and the generator) build it.

    The nodes are the episode's ``reference_path`` (the start is put first when the path does
    not begin there; start and goal when the path is empty). Nodes that are off the navigable
    region or unreachable are skipped with a warning; the walk always ends with the goal.

    Args:
        world: the episode's world.
        episode: start pose, goal and reference path (world frame).
        tolerance: metres within which a node counts as reached.
        forward_step, turn_angle_deg: the evaluated agent's action sizes (nDTW compares
            positions sampled at the same step).

    Raises:
        ValueError: naming the episode, when its start is not navigable.
    """
    start = episode.start_position_array
    ref = episode.reference_path_array
    if len(ref) == 0:
        ref = np.stack([start, episode.goal_position])
    elif float(np.linalg.norm(ref[0] - start)) > 1e-6:
        ref = np.concatenate([start[None], ref])
    if float(np.linalg.norm(ref[-1, :2] - episode.goal_position[:2])) > tolerance:
        ref = np.concatenate([ref, episode.goal_position[None]])
    if not bool(world.is_navigable(start[None])[0]):
        raise ValueError(
            f"episode {episode.episode_id}: start_position: expected a navigable point in "
            f"{world.source or world.name}, got {start.tolist()}"
        )
    try:
        locs, actions = walk_reference(
            world,
            ref,
            episode.start_yaw,
            tolerance,
            forward_step,
            turn_angle_deg,
            skip_unreachable=True,
        )
    except ValueError as exc:
        raise ValueError(f"episode {episode.episode_id}: reference: {exc}") from exc
    end = float(np.linalg.norm(locs[-1, :2] - ref[-1, :2]))
    if end > 2 * tolerance and math.isfinite(end):
        logger.warning(
            "episode %s: the reference walker ended %.2f m from the last reference point",
            episode.episode_id,
            end,
        )
    return GroundTruth(
        episode_id=episode.episode_id,
        locations=tuple(map(tuple, locs)),
        forward_steps=sum(a == ACTIONS["MOVE_FORWARD"] for a in actions),
        actions=tuple(actions),
    )
