"""Swapped instructions: every episode given another path's instruction from the same house.

The control that measures instruction use (DESIGN.md, "Statistics"): a policy that follows
its instruction must do worse when each episode keeps its start, goal and reference path but
is told the way to somewhere else. The donor rule:

- the donor is an episode of another *path* of the same house (scene_id): never the
  episode's own path, whose paraphrases describe the same route;
- the donor path's goals all lie more than ``min_goal_distance`` (4 m by default) from every
  goal of the episode's path, measured as the straight-line (Euclidean) distance. The
  geodesic distance is never shorter than the straight line, so every accepted donor is also
  that far away along the floor; and the rule needs only the episode file, not the houses;
- the donor path is drawn at random among the eligible paths of the house, from a generator
  seeded by ``(seed, scene_id, trajectory_id)``: the same file and seed give the same mapping
  in every process, shard and subset of the episodes (a path's choice does not depend on the
  other houses or on which episodes are evaluated);
- the paraphrases of a path take the paraphrases of its one donor path, in file order
  (episode i of the path gets donor episode ``i mod n_donor``), so the swapped path is the
  same route with one other path's instruction set;
- a path with no eligible donor (a house with one path, or only near goals) is listed in
  ``skipped`` with the reason, never silently dropped.

Example (the shipped val_unseen set)::

    >>> episodes = read_episodes("assets/episodes/val_unseen.json.gz")
    >>> swap = swap_instructions(episodes, SwapConfig(seed=0))
    >>> swap.donors["1"], swap.donors["2"]  # path 1's paraphrases read path 12's
    ('34', '35')
    >>> episode = swapped_episode(episodes.get("1"), episodes.get(swap.donors["1"]))
"""

from __future__ import annotations

import dataclasses
import logging
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hnr_taichi import checks
from vln_policy.episodes.r2r import Episode

__all__ = [
    "DEFAULT_MIN_GOAL_DISTANCE",
    "InstructionSwap",
    "SwapConfig",
    "path_key",
    "swap_instructions",
    "swapped_episode",
]

logger = logging.getLogger(__name__)

DEFAULT_MIN_GOAL_DISTANCE = 4.0
"""Metres (straight line) a donor's goal must lie beyond the episode's own goal."""

PathKey = tuple[str, int]


def path_key(episode: Episode) -> PathKey:
    """The path an episode follows: ``(scene_id, trajectory_id)``.

    R2R trajectory ids are unique over the whole dataset, but the pair stays right for files
    whose ids restart in every house.
    """
    return (episode.scene_id, episode.trajectory_id)


@dataclass(frozen=True)
class SwapConfig:
    """How donors are chosen (see the module docstring)."""

    seed: int = 0  # seed of the donor draw (with scene_id and trajectory_id)
    min_goal_distance: float = DEFAULT_MIN_GOAL_DISTANCE  # m, straight line, donor goal beyond

    def __post_init__(self) -> None:
        seed = checks.integer("seed", self.seed, minimum=0, wrong_type=ValueError)
        object.__setattr__(self, "seed", seed)
        d = checks.number(
            "min_goal_distance",
            self.min_goal_distance,
            minimum=0,
            what="a finite number >= 0 (m)",
            wrong_type=ValueError,
        )
        object.__setattr__(self, "min_goal_distance", d)


@dataclass(frozen=True)
class InstructionSwap:
    """The donor of every episode that has one, and why the others have none."""

    config: SwapConfig  # the rule's settings
    donors: dict[str, str] = field(default_factory=dict)  # episode_id -> donor episode_id
    skipped: dict[str, str] = field(default_factory=dict)  # episode_id -> why no donor

    def restricted(self, episode_ids: Iterable[str]) -> InstructionSwap:
        """The same mapping for these episodes only (e.g. one shard's)."""
        ids = [str(e) for e in episode_ids]
        return InstructionSwap(
            self.config,
            {e: self.donors[e] for e in ids if e in self.donors},
            {e: self.skipped[e] for e in ids if e in self.skipped},
        )

    def as_dict(self) -> dict[str, Any]:
        """A JSON-serialisable record of the rule and the mapping."""
        return {
            "seed": self.config.seed,
            "min_goal_distance_m": self.config.min_goal_distance,
            "distance": "euclidean",
            "rule": "donor: an episode of another path (scene_id, trajectory_id) of the same "
            f"house whose goals all lie more than {self.config.min_goal_distance:g} m "
            "(straight line, a lower bound of the geodesic) from every goal of the episode's "
            "path; one donor path per path, drawn with seed (seed, scene_id, trajectory_id); "
            "paraphrase i takes the donor path's paraphrase i mod n",
            "donors": dict(self.donors),
            "skipped": dict(self.skipped),
        }


def _path_seed(seed: int, key: PathKey) -> np.random.Generator:
    scene, traj = key
    tag = zlib.crc32(f"{scene}\x00{traj}".encode())  # stable across processes (no hash())
    return np.random.default_rng(np.random.SeedSequence([seed, tag]))


def _goals(episodes: list[Episode]) -> np.ndarray:
    return np.array([ep.goal.position for ep in episodes], dtype=np.float64)  # [n, 3]


def swap_instructions(
    episodes: Iterable[Episode], config: SwapConfig | None = None
) -> InstructionSwap:
    """Choose a donor episode for every episode (see the module docstring for the rule).

    Args:
        episodes: all episodes of a file (an `EpisodeSet` or any iterable of `Episode`); the
            donors come from these, so pass the whole file even when only a subset is run.
        config: the rule's settings (default `SwapConfig()`).

    Returns:
        `InstructionSwap`: ``donors`` (episode_id -> donor episode_id, always of another path
        of the same house) and ``skipped`` (episode_id -> reason) covering every episode.
    """
    config = SwapConfig() if config is None else config
    if not isinstance(config, SwapConfig):
        raise TypeError(f"config: expected SwapConfig, got {type(config).__name__}")
    by_path: dict[PathKey, list[Episode]] = {}
    for k, ep in enumerate(episodes):
        if not isinstance(ep, Episode):
            raise TypeError(f"episodes[{k}]: expected Episode, got {type(ep).__name__}")
        by_path.setdefault(path_key(ep), []).append(ep)
    by_house: dict[str, list[PathKey]] = {}
    for key in by_path:
        by_house.setdefault(key[0], []).append(key)
    goals = {key: _goals(eps) for key, eps in by_path.items()}
    donors: dict[str, str] = {}
    skipped: dict[str, str] = {}
    for key, eps in by_path.items():
        scene, traj = key
        others = sorted(k for k in by_house[scene] if k != key)
        if not others:
            reason = (
                f"no donor instruction: house {scene!r} has no other path than trajectory {traj}"
            )
            skipped.update({ep.episode_id: reason for ep in eps})
            continue
        g = goals[key]
        eligible = []
        for other in others:
            gap = np.linalg.norm(g[:, None, :] - goals[other][None, :, :], axis=-1).min()
            if gap > config.min_goal_distance:
                eligible.append(other)
        if not eligible:
            reason = (
                f"no donor instruction: none of the {len(others)} other paths of house "
                f"{scene!r} has its goal more than {config.min_goal_distance:g} m (straight "
                f"line) from the goal of trajectory {traj}"
            )
            skipped.update({ep.episode_id: reason for ep in eps})
            continue
        donor_path = eligible[int(_path_seed(config.seed, key).integers(len(eligible)))]
        donor_eps = by_path[donor_path]
        for i, ep in enumerate(eps):
            donors[ep.episode_id] = donor_eps[i % len(donor_eps)].episode_id
    if skipped:
        logger.info("%d episodes have no donor instruction", len(skipped))
    return InstructionSwap(config, donors, skipped)


def swapped_episode(episode: Episode, donor: Episode) -> Episode:
    """``episode`` with the instruction (text and tokens) of ``donor``; start, goal, reference
    path and ids stay the episode's own."""
    if not isinstance(episode, Episode) or not isinstance(donor, Episode):
        raise TypeError(
            f"episode, donor: expected Episode, got {type(episode).__name__}, "
            f"{type(donor).__name__}"
        )
    if path_key(donor) == path_key(episode):
        raise ValueError(
            f"donor: expected an episode of another path than {path_key(episode)}, got episode "
            f"{donor.episode_id} of the same path"
        )
    return dataclasses.replace(
        episode,
        instruction_text=donor.instruction_text,
        instruction_tokens=donor.instruction_tokens,
    )
