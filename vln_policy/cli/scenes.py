"""Scenes and nDTW references for the vln command lines: episode files from elsewhere.

- `SceneOptions`: the options of vln-navigate and vln-eval that say where the episodes, their
  ground truth and their scenes are (``--episodes``, ``--ground-truth``, ``--houses-dir``,
  ``--scenes-dir``, ``--up``).
- ``--scenes-dir DIR``: the scenes named in an episode file are mesh files in DIR (.glb, .gltf,
  .obj, .ply; `vln_policy.episodes.generator.scene_mesh_path`), loaded with ``--up``.
- The dense ground-truth file of ``X.json.gz`` is ``--ground-truth`` or ``X_gt.json.gz`` beside
  it; episodes without a record get the reference VLN-CE's ground truth is built from
  (`vln_policy.episodes.reference.reference_ground_truth`), never the sparse reference path.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hnr_taichi.world.up_axis import parse_up
from vln_policy.cli.common import DEFAULT_EPISODES, DEFAULT_HOUSES, FolderOrNone
from vln_policy.episodes.r2r import Episode, GroundTruth, GroundTruthSet

__all__ = [
    "References",
    "SceneOptions",
    "SceneWorlds",
    "find_ground_truth",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneOptions:
    """Where the episodes, their dense ground truth and their scenes are: the options shared by
    vln-navigate and vln-eval (flat flags of the commands that inherit it).

    Without ``--ground-truth``, the nDTW reference is ``<episodes>_gt.json.gz`` beside the
    episode file when present; episodes without a record get the geodesic path through their
    reference points at the agent's forward step. ``--scenes-dir`` replaces ``--houses-dir``:
    scene meshes named by the episodes' scene_id (``<scene>.glb`` or ``<scene>/<scene>.glb``,
    also .gltf, .obj, .ply), loaded with ``--up``.
    """

    episodes: Path = DEFAULT_EPISODES  # R2R-CE episode file
    ground_truth: Path | None = None  # dense ground truth for nDTW (None: <episodes>_gt.json.gz)
    houses_dir: Path = DEFAULT_HOUSES  # folder of house specs / meshes
    scenes_dir: FolderOrNone = None  # folder of scene meshes by scene_id, instead of --houses-dir
    up: str = "auto"  # up axis of the scene meshes: auto, z, y, x, -z, -y, -x or 9 numbers (R)

    def __post_init__(self) -> None:
        parse_up(self.up)  # ValueError naming --up and what it expects

    @property
    def up_axis(self) -> str | np.ndarray:
        """``up`` as `World.from_file` takes it: an axis name or a rotation ``[3, 3]``."""
        return parse_up(self.up)


def find_ground_truth(episodes: Path, given: Path | None) -> Path | None:
    """The dense ground-truth file of an episode file: ``given``, else ``<name>_gt.json.gz``
    beside it when that exists, else None.

    Raises:
        FileNotFoundError: ``given`` does not exist (naming ``--ground-truth``).
    """
    if given is not None:
        if not Path(given).is_file():
            raise FileNotFoundError(
                f"--ground-truth: expected an existing ground-truth file, got {str(given)!r}"
            )
        return Path(given)
    name = episodes.name
    stem = name.removesuffix(".json.gz") if name.endswith(".json.gz") else Path(name).stem
    cand = episodes.with_name(f"{stem}_gt.json.gz")
    return cand if cand.is_file() and cand != episodes else None


class SceneWorlds:
    """The worlds of an episode file's scenes, loaded once each (failures too).

    Args:
        houses_dir: folder of house specs / generated meshes (used without ``scenes_dir``).
        scenes_dir: folder of mesh files named by scene id.
        up: the up axis of the meshes in ``scenes_dir`` (``World.from_file``).
        episodes_file: named in errors.
    """

    def __init__(
        self,
        houses_dir: Path | None,
        scenes_dir: Path | None = None,
        up: Any = "auto",
        episodes_file: Path | str | None = None,
    ):
        if scenes_dir is not None and not Path(scenes_dir).is_dir():
            raise FileNotFoundError(
                f"--scenes-dir: expected an existing folder of meshes, got {str(scenes_dir)!r}"
            )
        self.houses_dir = houses_dir
        self.scenes_dir = scenes_dir
        self.up = up
        self.episodes_file = episodes_file
        self._worlds: dict[str, Any] = {}
        self._errors: dict[str, str] = {}

    def get(self, scene_id: str) -> Any:
        """The world of ``scene_id``.

        Raises:
            ValueError: the scene cannot be found or loaded; the message names the scene, the
                folder or mesh file, and the episode file.
        """
        from vln_policy.episodes.generator import world_for_scene

        if scene_id in self._errors:
            raise ValueError(self._errors[scene_id])
        if scene_id not in self._worlds:
            try:
                self._worlds[scene_id] = world_for_scene(
                    scene_id, self.houses_dir, self.scenes_dir, self.up
                )
            except (ValueError, FileNotFoundError) as exc:
                where = f" (episode file {str(self.episodes_file)!r})" if self.episodes_file else ""
                self._errors[scene_id] = f"scene {scene_id!r}{where}: {exc}"
                raise ValueError(self._errors[scene_id]) from exc
        return self._worlds[scene_id]


class References:
    """nDTW references: the ground-truth file's records, else built (and cached per path).

    Args:
        ground_truth: the records of the dense ground-truth file (None: every reference is
            built).
        forward_step, turn_angle_deg: the evaluated agent's action sizes.
    """

    def __init__(
        self,
        ground_truth: GroundTruthSet | None,
        forward_step: float = 0.25,
        turn_angle_deg: float = 15.0,
    ):
        self.ground_truth = ground_truth
        self.forward_step = float(forward_step)
        self.turn_angle_deg = float(turn_angle_deg)
        self._built: dict[tuple, GroundTruth] = {}
        self.n_built = 0

    def get(self, episode: Episode, world: Any) -> GroundTruth:
        """The episode's reference (its id is the episode's).

        Raises:
            ValueError: naming the episode and the world's file, when its start is not
                navigable.
        """
        from vln_policy.episodes.reference import reference_ground_truth

        gts = self.ground_truth
        if gts is not None and episode.episode_id in gts:
            return gts.get(episode.episode_id)
        key = (
            episode.scene_id,
            episode.start_position,
            episode.start_yaw,
            episode.reference_path,
            episode.goal.position,
        )
        rec = self._built.get(key)
        if rec is None:
            rec = reference_ground_truth(
                world,
                episode,
                forward_step=self.forward_step,
                turn_angle_deg=self.turn_angle_deg,
            )
            self._built[key] = rec
        self.n_built += 1
        return GroundTruth(episode.episode_id, rec.locations, rec.forward_steps, rec.actions)

    def note(self, path: Path | None, episodes_file: Path) -> str:
        """What the references are, for the run's notes."""
        if path is not None:
            return (
                f"nDTW reference: {path} (episodes without a record there: the geodesic path "
                "through their reference points at the agent's forward step)"
            )
        return (
            f"nDTW reference: no ground-truth file for {episodes_file} (--ground-truth, or "
            f"{episodes_file.name.removesuffix('.json.gz')}_gt.json.gz beside it): built from each "
            f"episode's reference path as VLN-CE builds its ground truth (the agent walking the "
            f"shortest path through the reference points, a location every {self.forward_step:g} "
            "m FORWARD)"
        )
