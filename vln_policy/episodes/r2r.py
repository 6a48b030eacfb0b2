"""Reader and writer of R2R-CE-format episode and ground-truth files.

Episode file (gzip JSON)::

    {"episodes": [
        {"episode_id": 1, "trajectory_id": 4, "scene_id": "mp3d/X/X.glb",
         "start_position": [x, y, z], "start_rotation": [qx, qy, qz, qw],
         "goals": [{"position": [x, y, z], "radius": 3.0}],
         "instruction": {"instruction_text": "...", "instruction_tokens": [...]},
         "reference_path": [[x, y, z], ...],
         "info": {"geodesic_distance": 9.8}}, ...],
     "instruction_vocab": {...},
     "frame": "world"}                      # written by this project; absent in R2R-CE

Ground-truth file (gzip JSON)::

    {"1": {"locations": [[x, y, z], ...], "forward_steps": 30, "actions": [1, 1, 2, ..., 0]},
     ..., "frame": "world"}                 # "frame" is a reserved key mapping to a string

Real R2R-CE files are in the Habitat frame (y up); `Episode` and `GroundTruth` are always in
the world frame (z up, yaw counter-clockwise from +x). All conversion goes through
`vln_policy.episodes.habitat_frame`. Writes are atomic (temporary file + ``os.replace``).
"""

from __future__ import annotations

import gzip
import json
import logging
import os
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hnr_taichi import checks
from hnr_taichi.files import atomic_open
from vln_policy.episodes import habitat_frame as hf

logger = logging.getLogger(__name__)

Frame = Literal["habitat", "world"]
FRAMES: tuple[str, ...] = ("habitat", "world")

MAX_INSTRUCTION_WORDS = 200
"""Instructions longer than this many whitespace-separated words are rejected."""

DEFAULT_GOAL_RADIUS = 3.0
"""Goal radius used when a file gives none (R2R-CE success distance)."""

ACTIONS = {"STOP": 0, "MOVE_FORWARD": 1, "TURN_LEFT": 2, "TURN_RIGHT": 3}
"""Habitat / VLN-CE discrete action ids used in ground-truth files."""

Point = tuple[float, float, float]


class EpisodeFileError(ValueError):
    """A file that cannot be read as an R2R-CE episode or ground-truth file."""


class EpisodeFileNotFoundError(EpisodeFileError, FileNotFoundError):
    """The episode or ground-truth file does not exist."""


# --------------------------------------------------------------------------------------------
# Records (world frame)
# --------------------------------------------------------------------------------------------


def _point(name: str, value: object) -> Point:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite coordinates [x, y, z], got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _points(name: str, value: object, min_points: int = 1) -> tuple[Point, ...]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < min_points:
        raise ValueError(
            f"{name}: expected shape [n_points >= {min_points}, 3], got {tuple(arr.shape)}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, got non-finite values")
    return tuple((float(x), float(y), float(z)) for x, y, z in arr)


def _episode_id(value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise TypeError(f"episode_id: expected int or str, got {type(value).__name__}")
    s = str(value)
    if not s:
        raise ValueError("episode_id: expected a non-empty id, got ''")
    return s


def _id_to_json(episode_id: str) -> int | str:
    """R2R-CE stores numeric ids as JSON integers; keep other ids as strings."""
    if episode_id.isdigit() and str(int(episode_id)) == episode_id:
        return int(episode_id)
    return episode_id


@dataclass(frozen=True)
class Goal:
    """A navigation goal (world frame)."""

    position: Point  # goal position [x, y, z] in metres
    radius: float = DEFAULT_GOAL_RADIUS  # success radius in metres

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _point("position", self.position))
        radius = checks.number("radius", self.radius, wrong_type=ValueError)
        if radius <= 0:
            raise ValueError(f"radius: expected > 0, got {self.radius}")
        object.__setattr__(self, "radius", radius)


@dataclass(frozen=True)
class Episode:
    """One R2R-CE episode in the world frame (z up, metres, yaw counter-clockwise from +x)."""

    episode_id: str  # unique id within its file
    trajectory_id: int  # id of the R2R path (shared by the instructions of one path)
    scene_id: str  # scene / house identifier (e.g. a mesh path)
    start_position: Point  # agent start [x, y, z] in metres, on the floor
    start_yaw: float  # start heading in radians, counter-clockwise from +x, in [-pi, pi)
    goals: tuple[Goal, ...]  # at least one goal; the first is the episode's goal
    instruction_text: str  # natural-language instruction (1..200 words)
    instruction_tokens: tuple[int, ...] = ()  # token ids (vocabulary of the file), may be empty
    reference_path: tuple[Point, ...] = ()  # reference path nodes [n_nodes, 3]
    geodesic_distance: float | None = None  # start-goal geodesic distance in metres, if known

    def __post_init__(self) -> None:
        object.__setattr__(self, "episode_id", _episode_id(self.episode_id))
        eid = self.episode_id
        trajectory_id = checks.integer(f"episode {eid}: trajectory_id", self.trajectory_id)
        object.__setattr__(self, "trajectory_id", trajectory_id)
        checks.text(f"episode {eid}: scene_id", self.scene_id, wrong_type=ValueError)
        start = _point(f"episode {eid}: start_position", self.start_position)
        object.__setattr__(self, "start_position", start)
        checks.number(
            f"episode {eid}: start_yaw",
            self.start_yaw,
            what="a finite angle",
            wrong_type=ValueError,
        )
        object.__setattr__(self, "start_yaw", float(hf.wrap_angle(self.start_yaw)))
        goals = tuple(self.goals)
        if not goals or not all(isinstance(g, Goal) for g in goals):
            raise ValueError(f"episode {eid}: goals: expected one or more Goal, got {goals!r}")
        object.__setattr__(self, "goals", goals)
        checks.text(f"episode {eid}: instruction_text", self.instruction_text, empty=True)
        n_words = len(self.instruction_text.split())
        if n_words == 0:
            raise ValueError(
                f"episode {eid}: instruction_text: expected 1 to "
                f"{MAX_INSTRUCTION_WORDS} words, got an empty instruction"
            )
        if n_words > MAX_INSTRUCTION_WORDS:
            raise ValueError(
                f"episode {eid}: instruction_text: expected at most "
                f"{MAX_INSTRUCTION_WORDS} words, got {n_words}"
            )
        tokens = tuple(self.instruction_tokens)
        if not all(isinstance(t, int) and not isinstance(t, bool) and t >= 0 for t in tokens):
            raise ValueError(f"episode {eid}: instruction_tokens: expected ints >= 0")
        object.__setattr__(self, "instruction_tokens", tokens)
        ref = self.reference_path
        ref = _points(f"episode {eid}: reference_path", ref, 1) if len(ref) else ()
        object.__setattr__(self, "reference_path", ref)
        g = self.geodesic_distance
        if g is not None:
            g = checks.number(
                f"episode {eid}: geodesic_distance",
                g,
                minimum=0,
                finite=False,
                what="a number >= 0 or None",
                wrong_type=ValueError,
            )
            object.__setattr__(self, "geodesic_distance", g)

    @property
    def goal(self) -> Goal:
        """The episode's (first) goal."""
        return self.goals[0]

    @property
    def goal_position(self) -> np.ndarray:
        """Goal position ``[3]`` (float64)."""
        return np.array(self.goals[0].position)

    @property
    def start_position_array(self) -> np.ndarray:
        """Start position ``[3]`` (float64)."""
        return np.array(self.start_position)

    @property
    def reference_path_array(self) -> np.ndarray:
        """Reference path ``[n_nodes, 3]`` (float64; ``[0, 3]`` when empty)."""
        return np.array(self.reference_path, dtype=np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class GroundTruth:
    """Dense ground-truth trajectory of one episode (world frame)."""

    episode_id: str  # id of the episode it belongs to
    locations: tuple[Point, ...]  # dense positions [n_locations, 3] (every 0.25 m)
    forward_steps: int  # number of MOVE_FORWARD actions
    actions: tuple[int, ...]  # action ids (0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT)

    def __post_init__(self) -> None:
        object.__setattr__(self, "episode_id", _episode_id(self.episode_id))
        eid = self.episode_id
        object.__setattr__(
            self, "locations", _points(f"episode {eid}: locations", self.locations, 1)
        )
        fs = checks.integer(
            f"episode {eid}: forward_steps", self.forward_steps, minimum=0, wrong_type=ValueError
        )
        object.__setattr__(self, "forward_steps", fs)
        actions = tuple(self.actions)
        valid = set(ACTIONS.values())
        bad = [a for a in actions if isinstance(a, bool) or a not in valid]
        if bad:
            raise ValueError(
                f"episode {eid}: actions: expected ids in {sorted(valid)}, got {bad[:5]!r}"
            )
        object.__setattr__(self, "actions", tuple(int(a) for a in actions))

    @property
    def locations_array(self) -> np.ndarray:
        """Dense locations ``[n_locations, 3]`` (float64)."""
        return np.array(self.locations, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Collections
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeSet:
    """The episodes of one file, in file order, with lookup by id."""

    episodes: tuple[Episode, ...]  # episodes in file order
    instruction_vocab: dict[str, Any] = field(default_factory=dict)  # the file's vocabulary
    source: str = "<memory>"  # path it was read from (for error messages)
    rejected: tuple[tuple[str, str], ...] = ()  # (episode_id, reason) skipped when not strict

    def __post_init__(self) -> None:
        episodes = tuple(self.episodes)
        object.__setattr__(self, "episodes", episodes)
        index: dict[str, int] = {}
        for k, ep in enumerate(episodes):
            if not isinstance(ep, Episode):
                raise TypeError(f"episodes[{k}]: expected Episode, got {type(ep).__name__}")
            if ep.episode_id in index:
                raise ValueError(f"{self.source}: duplicate episode_id {ep.episode_id!r}")
            index[ep.episode_id] = k
        object.__setattr__(self, "_index", index)

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def __contains__(self, episode_id: object) -> bool:
        return str(episode_id) in self._index  # type: ignore[attr-defined]

    @property
    def ids(self) -> tuple[str, ...]:
        """Episode ids in file order."""
        return tuple(ep.episode_id for ep in self.episodes)

    def get(self, episode_id: int | str) -> Episode:
        """The episode with this id.

        Raises:
            KeyError: naming the file and the missing id.
        """
        k = self._index.get(str(episode_id))  # type: ignore[attr-defined]
        if k is None:
            raise KeyError(
                f"{self.source}: no episode with episode_id {str(episode_id)!r} "
                f"({len(self.episodes)} episodes in the file)"
            )
        return self.episodes[k]

    __getitem__ = get


@dataclass(frozen=True)
class GroundTruthSet:
    """Ground-truth records of one file, keyed by episode id."""

    records: dict[str, GroundTruth]  # episode_id -> record
    source: str = "<memory>"  # path it was read from

    def __len__(self) -> int:
        return len(self.records)

    def __contains__(self, episode_id: object) -> bool:
        return str(episode_id) in self.records

    def get(self, episode_id: int | str) -> GroundTruth:
        """The ground truth of this episode; KeyError naming the file and the id if absent."""
        rec = self.records.get(str(episode_id))
        if rec is None:
            raise KeyError(f"{self.source}: no ground truth for episode_id {str(episode_id)!r}")
        return rec

    __getitem__ = get


# --------------------------------------------------------------------------------------------
# File I/O helpers
# --------------------------------------------------------------------------------------------


def _check_frame(frame: object, name: str = "frame") -> str:
    return str(checks.one_of(name, frame, FRAMES))


def _read_gzip_json(path: str | os.PathLike[str]) -> Any:
    p = Path(path)
    if not p.is_file():
        raise EpisodeFileNotFoundError(2, f"{p}: no such file", str(p))
    try:
        with gzip.open(p, "rt", encoding="utf-8") as fh:
            return json.load(fh)
    except (gzip.BadGzipFile, EOFError, zlib.error) as e:
        raise EpisodeFileError(f"{p}: not a valid gzip file ({e})") from e
    except UnicodeDecodeError as e:
        raise EpisodeFileError(f"{p}: not UTF-8 JSON ({e})") from e
    except json.JSONDecodeError as e:
        raise EpisodeFileError(f"{p}: invalid JSON ({e})") from e
    except RecursionError as e:
        raise EpisodeFileError(f"{p}: JSON nested too deeply to read ({e})") from None


def _write_gzip_json_atomic(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as gzip JSON atomically (hnr_taichi.files.atomic_open)."""
    with atomic_open(path, "wb") as raw:
        with gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as gz:
            gz.write(json.dumps(obj, separators=(",", ":")).encode("utf-8"))
    return Path(path)


def _require(record: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(record, Mapping):
        raise ValueError(f"{where}: expected a JSON object, got {type(record).__name__}")
    if key not in record:
        raise ValueError(f"{where}: missing key {key!r}")
    return record[key]


def _resolve_frame(recorded: object, frame: str | None, source: Path) -> str:
    if recorded is not None:
        recorded = _check_frame(recorded, f"{source}: 'frame'")
    if frame is None:
        return str(recorded) if recorded is not None else "habitat"
    frame = _check_frame(frame)
    if recorded is not None and recorded != frame:
        raise EpisodeFileError(
            f"{source}: file records frame {recorded!r} but frame={frame!r} was requested"
        )
    return frame


def _to_world_points(points: object, frame: str, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 3)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected [x, y, z] points, got shape {tuple(arr.shape)}")
    return hf.habitat_to_world_position(arr) if frame == "habitat" else arr


def _from_world_points(points: np.ndarray, frame: str) -> list[list[float]]:
    arr = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = hf.world_to_habitat_position(arr) if frame == "habitat" else arr
    return out.tolist()


# --------------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------------


def episode_from_json(record: Mapping[str, Any], frame: Frame = "habitat") -> Episode:
    """Build an `Episode` (world frame) from one R2R-CE JSON episode object.

    Raises:
        ValueError / TypeError: missing keys or invalid values, naming the episode.
    """
    frame = _check_frame(frame)  # type: ignore[assignment]
    raw_id = _require(record, "episode_id", "episode")
    eid = _episode_id(raw_id)
    where = f"episode {eid}"
    try:
        start = _to_world_points(_require(record, "start_position", where), frame, "start_position")
        rot = _require(record, "start_rotation", where)
        if frame == "habitat":
            yaw = hf.habitat_quaternion_to_world_yaw(rot)
        else:
            yaw = hf.world_quaternion_to_yaw(rot)
        goals_json = _require(record, "goals", where)
        if not isinstance(goals_json, list) or not goals_json:
            raise ValueError("goals: expected a non-empty list")
        goals = []
        for k, g in enumerate(goals_json):
            pos = _to_world_points(_require(g, "position", f"goals[{k}]"), frame, "position")
            radius = g.get("radius")
            goals.append(Goal(tuple(pos[0]), DEFAULT_GOAL_RADIUS if radius is None else radius))
        instr = _require(record, "instruction", where)
        text = _require(instr, "instruction_text", "instruction")
        tokens = instr.get("instruction_tokens") or ()
        ref = _to_world_points(record.get("reference_path") or [], frame, "reference_path")
        info = record.get("info") or {}
        if not isinstance(info, Mapping):
            raise ValueError(f"info: expected a JSON object, got {type(info).__name__}")
        return Episode(
            episode_id=eid,
            trajectory_id=_require(record, "trajectory_id", where),
            scene_id=_require(record, "scene_id", where),
            start_position=tuple(start[0]),
            start_yaw=yaw,
            goals=tuple(goals),
            instruction_text=text,
            instruction_tokens=tuple(tokens),
            reference_path=tuple(map(tuple, ref)),
            geodesic_distance=info.get("geodesic_distance"),
        )
    except (ValueError, TypeError, OverflowError) as e:
        msg = str(e)
        if not msg.startswith(where):
            msg = f"{where}: {msg}"
        # OverflowError: a JSON integer too large for a float (10**400)
        raise (ValueError if isinstance(e, OverflowError) else type(e))(msg) from e


def episode_to_json(episode: Episode, frame: Frame = "world") -> dict[str, Any]:
    """One R2R-CE JSON episode object from an `Episode`, in the requested frame."""
    frame = _check_frame(frame)  # type: ignore[assignment]
    if frame == "habitat":
        rot = hf.world_yaw_to_habitat_quaternion(episode.start_yaw)
    else:
        rot = hf.yaw_to_world_quaternion(episode.start_yaw)
    return {
        "episode_id": _id_to_json(episode.episode_id),
        "trajectory_id": episode.trajectory_id,
        "scene_id": episode.scene_id,
        "start_position": _from_world_points(np.array(episode.start_position), frame)[0],
        "start_rotation": rot.tolist(),
        "goals": [
            {"position": _from_world_points(np.array(g.position), frame)[0], "radius": g.radius}
            for g in episode.goals
        ],
        "instruction": {
            "instruction_text": episode.instruction_text,
            "instruction_tokens": list(episode.instruction_tokens),
        },
        "reference_path": _from_world_points(episode.reference_path_array, frame),
        "info": {"geodesic_distance": episode.geodesic_distance},
    }


def read_episodes(
    path: str | os.PathLike[str], frame: Frame | None = None, strict: bool = True
) -> EpisodeSet:
    """Read an R2R-CE episode file (gzip JSON) into world-frame `Episode` records.

    Args:
        path: the ``.json.gz`` file.
        frame: the file's coordinate frame. None: the frame recorded in the file's top-level
            ``"frame"`` key, else ``"habitat"`` (real R2R-CE files). A value that contradicts
            the recorded frame is an error.
        strict: True: the first bad episode raises. False: bad episodes are logged, skipped
            and listed in ``EpisodeSet.rejected`` as ``(episode_id, reason)``.

    Raises:
        EpisodeFileNotFoundError: the file does not exist (a ValueError and FileNotFoundError).
        EpisodeFileError: bad gzip, bad JSON, missing top-level keys, a bad episode (strict),
            duplicate ids; the message names the file and the episode.
    """
    p = Path(path)
    data = _read_gzip_json(p)
    if not isinstance(data, dict):
        raise EpisodeFileError(
            f"{p}: expected a JSON object at top level, got {type(data).__name__}"
        )
    if "episodes" not in data:
        raise EpisodeFileError(f"{p}: missing top-level key 'episodes'")
    if not isinstance(data["episodes"], list):
        raise EpisodeFileError(
            f"{p}: 'episodes': expected a list, got {type(data['episodes']).__name__}"
        )
    use_frame = _resolve_frame(data.get("frame"), frame, p)
    vocab = data.get("instruction_vocab") or {}
    if not isinstance(vocab, dict):
        raise EpisodeFileError(f"{p}: 'instruction_vocab': expected a JSON object")
    episodes: list[Episode] = []
    rejected: list[tuple[str, str]] = []
    for k, record in enumerate(data["episodes"]):
        try:
            episodes.append(episode_from_json(record, use_frame))  # type: ignore[arg-type]
        except (ValueError, TypeError) as e:
            eid = str(record.get("episode_id", f"#{k}")) if isinstance(record, dict) else f"#{k}"
            if strict:
                raise EpisodeFileError(f"{p}: episodes[{k}]: {e}") from e
            logger.warning("%s: skipping episode %s: %s", p, eid, e)
            rejected.append((eid, str(e)))
    try:
        result = EpisodeSet(tuple(episodes), vocab, str(p), tuple(rejected))
    except ValueError as e:
        raise EpisodeFileError(str(e)) from e
    logger.info("read %d episodes from %s (%s frame)", len(result), p, use_frame)
    return result


def write_episodes(
    path: str | os.PathLike[str],
    episodes: Iterable[Episode] | EpisodeSet,
    instruction_vocab: Mapping[str, Any] | None = None,
    frame: Frame = "world",
) -> Path:
    """Write episodes as an R2R-CE gzip JSON file, atomically.

    Args:
        path: destination (``.json.gz``); parent directories are created.
        episodes: world-frame episodes (or an `EpisodeSet`, whose vocabulary is used when
            ``instruction_vocab`` is None).
        instruction_vocab: the file's ``instruction_vocab`` object.
        frame: ``"world"`` (recorded in the file as ``"frame": "world"``) or ``"habitat"``
            (converted, recorded as ``"frame": "habitat"``).

    Returns:
        The path written.
    """
    frame = _check_frame(frame)  # type: ignore[assignment]
    if instruction_vocab is None and isinstance(episodes, EpisodeSet):
        instruction_vocab = episodes.instruction_vocab
    eps = list(episodes)
    EpisodeSet(tuple(eps))  # validates types and unique ids
    obj = {
        "episodes": [episode_to_json(ep, frame) for ep in eps],
        "instruction_vocab": dict(instruction_vocab or {}),
        "frame": frame,
    }
    out = _write_gzip_json_atomic(path, obj)
    logger.info("wrote %d episodes to %s (%s frame)", len(eps), out, frame)
    return out


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


def read_ground_truth(path: str | os.PathLike[str], frame: Frame | None = None) -> GroundTruthSet:
    """Read an R2R-CE ground-truth file: episode_id -> locations, forward_steps, actions.

    Args:
        path: the ``.json.gz`` file.
        frame: as in `read_episodes` (the reserved top-level key ``"frame"`` records it).

    Raises:
        EpisodeFileNotFoundError / EpisodeFileError: naming the file and the episode.
    """
    p = Path(path)
    data = _read_gzip_json(p)
    if not isinstance(data, dict):
        raise EpisodeFileError(
            f"{p}: expected a JSON object at top level, got {type(data).__name__}"
        )
    recorded = data.get("frame") if isinstance(data.get("frame"), str) else None
    use_frame = _resolve_frame(recorded, frame, p)
    records: dict[str, GroundTruth] = {}
    for key, rec in data.items():
        if key == "frame" and isinstance(rec, str):
            continue
        where = f"{p}: episode {key}"
        try:
            locs = _to_world_points(_require(rec, "locations", where), use_frame, "locations")
            records[str(key)] = GroundTruth(
                episode_id=str(key),
                locations=tuple(map(tuple, locs)),
                forward_steps=_require(rec, "forward_steps", where),
                actions=tuple(_require(rec, "actions", where)),
            )
        except (ValueError, TypeError, OverflowError) as e:  # Overflow: 10**400 as a float
            msg = str(e)
            raise EpisodeFileError(msg if msg.startswith(str(p)) else f"{where}: {msg}") from e
    logger.info("read ground truth of %d episodes from %s", len(records), p)
    return GroundTruthSet(records, str(p))


def write_ground_truth(
    path: str | os.PathLike[str],
    records: Iterable[GroundTruth] | GroundTruthSet | Sequence[GroundTruth],
    frame: Frame = "world",
) -> Path:
    """Write ground-truth records as an R2R-CE gzip JSON file, atomically."""
    frame = _check_frame(frame)  # type: ignore[assignment]
    recs = list(records.records.values()) if isinstance(records, GroundTruthSet) else list(records)
    obj: dict[str, Any] = {}
    for k, r in enumerate(recs):
        if not isinstance(r, GroundTruth):
            raise TypeError(f"records[{k}]: expected GroundTruth, got {type(r).__name__}")
        if r.episode_id in obj or r.episode_id == "frame":
            raise ValueError(f"records[{k}]: duplicate or reserved episode_id {r.episode_id!r}")
        obj[r.episode_id] = {
            "locations": _from_world_points(r.locations_array, frame),
            "forward_steps": r.forward_steps,
            "actions": list(r.actions),
        }
    obj["frame"] = frame
    out = _write_gzip_json_atomic(path, obj)
    logger.info("wrote ground truth of %d episodes to %s (%s frame)", len(recs), out, frame)
    return out
