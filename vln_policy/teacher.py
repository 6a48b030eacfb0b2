"""The teacher of imitation training: its targets and the losses against them.

- `teacher_targets`: the teacher's action at a decision: the candidate nearest the goal by
  geodesic distance, STOP within ``stop_distance`` of the goal (and, given ``success_distance``,
  inside the success radius when no candidate is nearer the goal than the agent);
- `nearest_candidate_target` / `soft_target_loss`: the soft target (cross-entropy of the
  path-branch scores against the candidate nearest the goal; the paper's best);
- `nearest_unvisited_target` / `hard_target_loss`: the hard target (node scores against the
  nearest unvisited node; the ablation).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from vln_policy.graph import NodeKind

__all__ = [
    "hard_target_loss",
    "nearest_candidate_target",
    "nearest_unvisited_target",
    "soft_target_loss",
    "teacher_targets",
]


def nearest_candidate_target(
    goal_distances: torch.Tensor,
    kinds: torch.Tensor,
    mask: torch.Tensor,
    stop: torch.Tensor | None = None,
    temperature: float | None = None,
) -> torch.Tensor:
    """Soft-target distribution over STOP and candidates ``[batch, 1 + n_nodes]``.

    With ``temperature=None`` it is one-hot on the candidate nearest the goal (the teacher's
    choice); with a temperature, ``softmax(-goal_distance / temperature)`` over candidates. A
    row with ``stop`` True (the teacher stops) is one-hot on column 0, and so is a row without
    any candidate.

    Args:
        goal_distances: ``[batch, n_nodes]`` geodesic distance of each node to the goal (m).
        kinds: ``[batch, n_nodes]`` `NodeKind` values.
        mask: ``[batch, n_nodes]`` bool, real nodes.
        stop: optional ``[batch]`` bool, rows where the target is STOP.
        temperature: optional metres.
    """
    if temperature is not None and not (temperature > 0):
        raise ValueError(f"temperature: expected None or a number > 0, got {temperature!r}")
    is_cand = (kinds.long() == int(NodeKind.CANDIDATE)) & mask.bool()
    d = torch.where(
        is_cand, goal_distances.float(), torch.full_like(goal_distances.float(), math.inf)
    )
    batch, n = d.shape
    target = torch.zeros(batch, 1 + n, device=d.device)
    has = is_cand.any(dim=1)
    if temperature is None:
        best = d.argmin(dim=1)
        target[torch.arange(batch, device=d.device), best + 1] = 1.0
    else:
        target[:, 1:] = torch.softmax(-d / temperature, dim=1).nan_to_num(0.0)
    to_stop = ~has if stop is None else (~has | stop.bool())
    target[to_stop] = 0.0
    target[to_stop, 0] = 1.0
    return target


def nearest_unvisited_target(
    goal_distances: torch.Tensor,
    kinds: torch.Tensor,
    mask: torch.Tensor,
    stop: torch.Tensor | None = None,
) -> torch.Tensor:
    """Hard target ``[batch]`` int64 in score columns: the unvisited node (candidate or
    lookahead) nearest the goal, as ``node + 1``; 0 (STOP) where ``stop`` or no such node."""
    unvisited = (kinds.long() != int(NodeKind.VISITED)) & mask.bool()
    d = torch.where(
        unvisited, goal_distances.float(), torch.full_like(goal_distances.float(), math.inf)
    )
    target = d.argmin(dim=1) + 1
    to_stop = ~unvisited.any(dim=1)
    if stop is not None:
        to_stop = to_stop | stop.bool()
    return torch.where(to_stop, torch.zeros_like(target), target)


def soft_target_loss(branch_logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of path-branch scores against a target distribution.

    Args:
        branch_logits: ``[batch, 1 + n_nodes]`` (`PolicyOutput.branch_logits`, ``-inf`` allowed
            where the target is 0).
        target: ``[batch, 1 + n_nodes]`` rows summing to 1 (`nearest_candidate_target`).

    Returns:
        Scalar mean over the batch (differentiable in ``branch_logits``).
    """
    if branch_logits.shape != target.shape:
        raise ValueError(
            f"target: expected shape {list(branch_logits.shape)}, got {list(target.shape)}"
        )
    logp = torch.log_softmax(branch_logits, dim=1)
    terms = torch.where(target > 0, target * logp, torch.zeros_like(logp))
    return -terms.sum(dim=1).mean()


def hard_target_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of node scores ``[batch, 1 + n_nodes]`` against target columns
    ``[batch]`` (`nearest_unvisited_target`; -100 = ignore). Scalar mean."""
    if target.shape != logits.shape[:1]:
        raise ValueError(f"target: expected shape [{logits.shape[0]}], got {list(target.shape)}")
    return F.cross_entropy(logits, target.long(), ignore_index=-100)


def teacher_targets(
    goal_distances: torch.Tensor,
    kinds: torch.Tensor,
    mask: torch.Tensor,
    agent_goal_distance: torch.Tensor,
    stop_distance: float = 1.5,
    success_distance: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The teacher's action and stop flag for a batch of maps.

    Args:
        goal_distances: ``[batch, n_nodes]`` geodesic node-to-goal distances (m, inf allowed).
        kinds: ``[batch, n_nodes]`` `NodeKind` values.
        mask: ``[batch, n_nodes]`` real nodes.
        agent_goal_distance: ``[batch]`` the agent's own geodesic distance to the goal.
        stop_distance: STOP when the agent is within this distance (m).
        success_distance: when given, also STOP within this distance (m) when no candidate is
            nearer the goal than the agent (moving could only leave the success radius).

    Returns:
        ``(action [batch] int64, stop [batch] bool)``: the score column of the candidate
        nearest the goal (``node + 1``), 0 = STOP (within ``stop_distance``, or no candidate).
    """
    stop = agent_goal_distance <= stop_distance
    if success_distance is not None:
        is_cand = (kinds.long() == int(NodeKind.CANDIDATE)) & mask.bool()
        nearest = torch.where(is_cand, goal_distances, torch.full_like(goal_distances, math.inf))
        nearest = nearest.min(dim=1).values if nearest.shape[1] else agent_goal_distance + 1
        no_closer = ~(nearest < agent_goal_distance)
        stop = stop | ((agent_goal_distance <= success_distance) & no_closer)
    target = nearest_candidate_target(goal_distances, kinds, mask, stop=stop)
    return target.argmax(dim=1), stop
