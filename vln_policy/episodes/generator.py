"""Synthetic VLN-CE episodes over procedural houses, built so that lookahead matters.

For each path the generator

1. picks a stop object and a navigable goal beside it, then a start whose geodesic distance to
   the goal is such that the path has 4-7 nodes about ``node_spacing`` (2 m) apart along the
   world's shortest path (geodesic length within [min_geodesic, max_geodesic], 4-20 m);
2. renders small object-id panoramas at every node, and the single view from each node toward
   the next one (what a policy without lookahead sees of a candidate);
3. classifies the heading change at each interior node (left / right / straight) and the start
   orientation (forward / left / right / around);
4. picks a landmark for the chosen turns (DESIGN.md, "Episodes that exercise lookahead"): an
   object near the turn node that is visible in the panorama there (and preferably from the
   node after the turn) but *not* in the single view from the previous node toward the turn
   node, i.e. beside or behind the candidate rather than straight along the view. Objects whose
   category appears elsewhere in the house (distractors) are named with colour and room;
   objects that cannot be told apart (same category and colour in the same room) are never
   landmarks;
5. writes three templated instructions (``assets/instruction_templates.json``) naming rooms,
   landmarks by colour and category, turns and the stop place;
6. follows the nodes with the continuous agent and the shortest-path controller
   (:func:`vln_policy.env.actions_to_target`) for dense ground truth: a location after every
   FORWARD (0.25 m apart) and the action list ending in STOP.

Everything is seeded: the same config and houses give the same episodes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import pickle
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hnr_taichi.files import atomic_write_bytes, read_json
from hnr_taichi.geometry import wrap_angle
from hnr_taichi.world import HouseObject, World, assets_dir, load_house_spec
from vln_policy.episodes.r2r import ACTIONS, Episode, Goal, GroundTruth
from vln_policy.episodes.reference import walk_reference

__all__ = [
    "MESH_SUFFIXES",
    "GeneratedPath",
    "GeneratedSplit",
    "GeneratorConfig",
    "InstructionTemplates",
    "generate_house_episodes",
    "generate_split",
    "house_name",
    "load_templates",
    "scene_mesh_path",
    "world_for_scene",
]

logger = logging.getLogger(__name__)

_SPLIT_CODES = {"train": 1, "val_seen": 2, "val_unseen": 3}


@dataclass(frozen=True)
class GeneratorConfig:
    """Settings of the synthetic episode generator."""

    seed: int = 0  # master seed; each (split, house) gets its own stream from it
    paths_per_house: int = 20  # reference paths generated per house
    instructions_per_path: int = 3  # instructions (episodes) per path, 1 to 3
    min_nodes: int = 4  # fewest reference path nodes
    max_nodes: int = 7  # most reference path nodes
    node_spacing: float = 2.0  # target spacing of nodes along the path (m)
    min_geodesic: float = 5.0  # shortest start-goal geodesic distance (m), >= 4
    max_geodesic: float = 13.0  # longest start-goal geodesic distance (m), <= 20
    goal_radius: float = 3.0  # success radius written into the goals (m)
    stop_distance: tuple[float, float] = (0.3, 0.8)  # goal clearance from the stop object (m)
    landmark_radius: float = 3.0  # a turn landmark lies within this distance of the node (m)
    turn_threshold_deg: float = 35.0  # heading changes above this are left / right turns
    max_turns: int = 2  # turns named per instruction
    visibility_resolution: int = 32  # pixels per side of the object-id visibility renders
    min_visible_pixels: int = 4  # pixels an object needs to count as visible in a render
    max_attempts: int = 40  # tries per path before the generator gives up on it
    gt_tolerance: float = 0.2  # the ground-truth walker reaches each node within this (m)
    hidden_targets: bool = False  # landmarks and the stop object hidden from the previous
    # node's full panorama (only lookahead at the next node shows them); False: the landmark is
    # only preferred absent from the single view toward the turn node (the shipped sets)
    templates: str | None = None  # template JSON path (None: assets/instruction_templates.json)

    def __post_init__(self) -> None:
        ints = ("seed", "paths_per_house", "instructions_per_path", "min_nodes", "max_nodes")
        ints += ("max_turns", "visibility_resolution", "min_visible_pixels", "max_attempts")
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int, got {v!r}")
        for name in ints[1:]:
            if getattr(self, name) < (0 if name == "max_turns" else 1):
                raise ValueError(f"{name}: expected a positive int, got {getattr(self, name)}")
        if not 1 <= self.instructions_per_path <= 3:
            raise ValueError(
                f"instructions_per_path: expected 1 to 3, got {self.instructions_per_path}"
            )
        if not 2 <= self.min_nodes <= self.max_nodes:
            raise ValueError(
                f"min_nodes, max_nodes: expected 2 <= min_nodes <= max_nodes, got "
                f"{self.min_nodes}, {self.max_nodes}"
            )
        for name in ("node_spacing", "goal_radius", "landmark_radius", "gt_tolerance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
        if not 4.0 <= self.min_geodesic < self.max_geodesic <= 20.0:
            raise ValueError(
                f"min_geodesic, max_geodesic: expected 4 <= min < max <= 20 m, got "
                f"{self.min_geodesic}, {self.max_geodesic}"
            )
        if not isinstance(self.hidden_targets, bool):
            raise TypeError(f"hidden_targets: expected a bool, got {self.hidden_targets!r}")
        lo, hi = self.stop_distance
        if not 0 < lo < hi:
            raise ValueError(f"stop_distance: expected 0 < low < high, got {self.stop_distance}")
        if not 0 < self.turn_threshold_deg < 90:
            raise ValueError(
                f"turn_threshold_deg: expected a value in (0, 90), got {self.turn_threshold_deg}"
            )


# --------------------------------------------------------------------------------------------
# Templates
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InstructionTemplates:
    """The template lists of ``assets/instruction_templates.json``."""

    data: dict[str, Any]  # the parsed JSON
    source: str = "<memory>"  # where it was read from

    _REQUIRED = (
        "start",
        "leave_room",
        "through_room",
        "turn",
        "turn_plain",
        "enter_room",
        "connector",
        "stop",
    )

    def __post_init__(self) -> None:
        for key in self._REQUIRED:
            if key not in self.data:
                raise ValueError(f"{self.source}: expected a template key {key!r}, missing")
        for key in ("start",):
            for sub in ("forward", "left", "right", "around"):
                if not self.data[key].get(sub):
                    raise ValueError(f"{self.source}: {key}.{sub}: expected a non-empty list")
        for key in ("turn", "turn_plain"):
            for sub in ("left", "right", "straight"):
                if not self.data[key].get(sub):
                    raise ValueError(f"{self.source}: {key}.{sub}: expected a non-empty list")

    def pick(self, key: str, variant: int, sub: str | None = None) -> str:
        items = self.data[key] if sub is None else self.data[key][sub]
        return str(items[variant % len(items)])


def load_templates(path: str | Path | None = None) -> InstructionTemplates:
    """Read the instruction templates (default ``assets/instruction_templates.json``)."""
    p = Path(path) if path is not None else assets_dir() / "instruction_templates.json"
    return InstructionTemplates(read_json(p, "templates", "template JSON file"), str(p))


# --------------------------------------------------------------------------------------------
# Houses
# --------------------------------------------------------------------------------------------


def house_name(seed: int, n_rooms: int) -> str:
    """The scene id of a generated house: ``house_s<seed>_r<n_rooms>``."""
    return f"house_s{int(seed)}_r{int(n_rooms)}"


_NAME = re.compile(r"house_s(-?\d+)_r(\d+)")


MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")
"""Mesh files a scenes folder may hold (any trimesh-readable format loads; these are looked up)."""


def scene_mesh_path(scene_id: str, scenes_dir: str | Path) -> Path:
    """The mesh file of ``scene_id`` in a folder of meshes.

    Tried in order: ``<scenes_dir>/<scene_id>`` (an R2R-CE id such as ``mp3d/X/X.glb``), its
    file name alone, then ``<stem><suffix>`` and ``<stem>/<stem><suffix>`` for each of
    :data:`MESH_SUFFIXES`.

    Raises:
        ValueError: the folder does not exist or holds no such file (naming both).
    """
    d = Path(scenes_dir)
    if not d.is_dir():
        raise ValueError(f"scenes_dir: expected an existing folder of meshes, got {str(d)!r}")
    name = Path(scene_id).name
    stem = name
    for suffix in (*MESH_SUFFIXES, ".json"):
        stem = stem.removesuffix(suffix)
    tried = [d / scene_id, d / name]
    for suffix in MESH_SUFFIXES:
        tried += [d / f"{stem}{suffix}", d / stem / f"{stem}{suffix}"]
    for path in tried:
        if path.is_file() and path.suffix.lower() != ".json":
            return path
    raise ValueError(
        f"scene_id {scene_id!r}: expected a mesh file {stem}.glb, .gltf, .obj or .ply in the "
        f"scenes folder {str(d)!r} (or {stem}/{stem}.glb there), found none"
    )


def world_for_scene(
    scene_id: str,
    houses_dir: str | Path | None = None,
    scenes_dir: str | Path | None = None,
    up: object = "auto",
) -> World:
    """The world of an episode's ``scene_id``.

    With ``scenes_dir``: the mesh file :func:`scene_mesh_path` finds there (a ``<stem>.json``
    house spec beside it is picked up), loaded with ``up`` (:meth:`World.from_file`).
    Otherwise looks for ``<houses_dir>/<stem>.json`` (a house spec, mesh rebuilt in memory) or
    ``<stem>.glb``; otherwise regenerates ``house_s<seed>_r<n>`` from its seed.

    Raises:
        ValueError: the scene cannot be found or parsed (the message names the scene id and
            the folder or file).
    """
    if scenes_dir is not None:
        return World.from_file(scene_mesh_path(scene_id, scenes_dir), up=up)
    stem = Path(scene_id).name
    for suffix in (".json", ".glb"):
        stem = stem.removesuffix(suffix)
    if houses_dir is not None:
        d = Path(houses_dir)
        if (d / f"{stem}.json").is_file():
            return World.from_spec(load_house_spec(d / f"{stem}.json"), name=stem)
        if (d / f"{stem}.glb").is_file():
            return World.from_file(d / f"{stem}.glb", up=up)
    m = _NAME.fullmatch(stem)
    if m is None:
        raise ValueError(
            f"scene_id: expected a house spec in {houses_dir} or a name 'house_s<seed>_r<n>', "
            f"got {scene_id!r} (a folder of mesh files: --scenes-dir)"
        )
    return World.from_seed(int(m.group(1)), n_rooms=int(m.group(2)), name=stem)


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeneratedPath:
    """One reference path and what the generator decided about it."""

    nodes: np.ndarray  # reference path nodes [n_nodes, 3]
    geodesic: float  # start-goal geodesic distance (m)
    start_yaw: float  # start heading (radians)
    turns: tuple[str, ...]  # per interior node: 'left' / 'right' / 'straight'
    events: tuple[int, ...]  # node index of each turn the instructions name, in path order
    start_turn: str  # 'forward' / 'left' / 'right' / 'around': start heading to first leg
    landmarks: tuple[int | None, ...]  # object id named at each chosen event (None: none)
    lookahead: tuple[bool, ...]  # per named landmark: absent from the previous node's view
    visible_after: tuple[bool, ...]  # per named landmark: visible from the node after the turn
    stop_in_last_view: bool  # the stop object shows in the view from the last node but one
    stop_in_last_panorama: bool  # ... anywhere in the full panorama of the last node but one
    landmark_in_previous_panorama: tuple[bool, ...]  # per named landmark: anywhere in the
    # full panorama of the node before its turn node
    distractors: int  # named objects (landmarks and stop) whose category occurs elsewhere
    stop_object: int  # object id of the stop place
    instructions: tuple[str, ...]  # the instructions
    ground_truth: tuple[np.ndarray, tuple[int, ...]]  # dense locations [n, 3], action ids


@dataclass
class GeneratedSplit:
    """Episodes and ground truth of one split, plus statistics."""

    episodes: list[Episode] = field(default_factory=list)
    ground_truth: list[GroundTruth] = field(default_factory=list)
    paths: list[GeneratedPath] = field(default_factory=list)
    failed_paths: int = 0  # paths given up after max_attempts

    def stats(self) -> dict[str, float]:
        """Counts and fractions that describe the split."""
        n_lm = sum(len(p.lookahead) for p in self.paths)
        n_la = sum(sum(p.lookahead) for p in self.paths)
        n_after = sum(sum(p.visible_after) for p in self.paths)
        n_stop = sum(p.stop_in_last_view for p in self.paths)
        n_stop_pano = sum(p.stop_in_last_panorama for p in self.paths)
        n_lm_pano = sum(sum(p.landmark_in_previous_panorama) for p in self.paths)
        n_named = n_lm + len(self.paths)
        n_dis = sum(p.distractors for p in self.paths)
        words = [len(e.instruction_text.split()) for e in self.episodes]
        geo = [p.geodesic for p in self.paths]
        return {
            "episodes": len(self.episodes),
            "paths": len(self.paths),
            "houses": len({e.scene_id for e in self.episodes}),
            "failed_paths": self.failed_paths,
            "landmarks": n_lm,
            "lookahead_landmark_fraction": n_la / n_lm if n_lm else 0.0,
            "landmark_visible_after_fraction": n_after / n_lm if n_lm else 0.0,
            "named_objects_with_distractor_fraction": n_dis / n_named if n_named else 0.0,
            "stop_object_in_last_view_fraction": n_stop / len(self.paths) if self.paths else 0.0,
            "stop_object_in_last_panorama_fraction": (
                n_stop_pano / len(self.paths) if self.paths else 0.0
            ),
            "landmark_in_previous_panorama_fraction": n_lm_pano / n_lm if n_lm else 0.0,
            "mean_words": float(np.mean(words)) if words else 0.0,
            "mean_geodesic_m": float(np.mean(geo)) if geo else 0.0,
            "mean_nodes": float(np.mean([len(p.nodes) for p in self.paths])) if geo else 0.0,
        }


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def _heading(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(float(b[1] - a[1]), float(b[0] - a[0]))


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    """``n`` points at equal arc length along a polyline ``[m, 3]`` (ends included)."""
    seg = np.linalg.norm(np.diff(poly[:, :2], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n)
    out = np.stack([np.interp(s, cum, poly[:, k]) for k in range(3)], axis=1)
    out[0], out[-1] = poly[0], poly[-1]
    return out


def _direction_word(angle: float, threshold: float, around: float = math.radians(145)) -> str:
    if abs(angle) >= around:
        return "around"
    if angle > threshold:
        return "left"
    if angle < -threshold:
        return "right"
    return "straight"


class _HouseIndex:
    """Per-house lookups: room names and how each object must be named."""

    def __init__(self, world: World):
        if world.spec is None:
            raise ValueError(
                f"world: expected a generated house with a spec (rooms, objects), got "
                f"{world.name!r} without one"
            )
        self.spec = world.spec
        self.objects: dict[int, HouseObject] = {o.id: o for o in world.spec.objects}
        self.room_type = {r.id: r.type for r in world.spec.rooms}
        cats = Counter(o.category for o in world.spec.objects)
        same = Counter((o.category, o.colour, o.room) for o in world.spec.objects)
        self.has_distractor = {o.id: cats[o.category] > 1 for o in world.spec.objects}
        self.ambiguous = {
            o.id: same[(o.category, o.colour, o.room)] > 1 for o in world.spec.objects
        }

    def phrase(self, obj_id: int, with_room: bool = False, named_room: str | None = None) -> str:
        """``the <colour> <category>`` (+ ``in the <room>`` for distractors or on request;
        left out when ``named_room``, the room the same phrase names, is the object's room)."""
        o = self.objects[obj_id]
        text = f"the {o.colour} {o.category}"
        if named_room is not None and named_room == self.room_type[o.room] and not with_room:
            return text
        if with_room or self.has_distractor[obj_id]:
            text += f" in the {self.room_type[o.room]}"
        return text


def _visible_counts(ids: np.ndarray) -> Counter:
    flat = ids.reshape(-1)
    flat = flat[flat >= 0]
    return Counter(flat.tolist())


# --------------------------------------------------------------------------------------------
# One path
# --------------------------------------------------------------------------------------------


def _sample_goal(
    world: World, index: _HouseIndex, rng: np.random.Generator, cfg: GeneratorConfig
) -> tuple[int, np.ndarray] | None:
    objs = [o for o in index.spec.objects if not index.ambiguous[o.id]]
    if not objs:
        return None
    o = objs[int(rng.integers(len(objs)))]
    lo, hi = cfg.stop_distance
    half = 0.5 * float(np.hypot(o.size[0], o.size[1]))
    for _ in range(12):
        ang = rng.uniform(-math.pi, math.pi)
        r = 0.5 * min(o.size[0], o.size[1]) + rng.uniform(lo, hi)
        r = min(r, half + hi)
        p = np.array([o.position[0] + r * math.cos(ang), o.position[1] + r * math.sin(ang), 0.0])
        p[2] = world.floor_z
        if bool(world.is_navigable(p[None])[0]) and int(world.room_at(p[None])[0]) == o.room:
            return o.id, p
    return None


def _sample_path(
    world: World, index: _HouseIndex, rng: np.random.Generator, cfg: GeneratorConfig
) -> tuple[int, np.ndarray, float] | None:
    """(stop object, nodes [n, 3], geodesic) or None."""
    got = _sample_goal(world, index, rng, cfg)
    if got is None:
        return None
    obj_id, goal = got
    grid = world.occupancy
    field_ = grid.distance_field(goal)
    starts = world.sample_navigable_point(rng, 64)
    ij = grid.cell_of(starts)
    d = field_[ij[:, 0], ij[:, 1]]
    goal_room = int(world.room_at(goal[None])[0])
    rooms = world.room_at(starts)
    ok = np.isfinite(d) & (d >= cfg.min_geodesic * 1.03) & (d <= cfg.max_geodesic)
    other = ok & (rooms != goal_room)
    pool = np.nonzero(other if other.any() else ok)[0]
    if len(pool) == 0:
        return None
    start = starts[int(pool[int(rng.integers(len(pool)))])]
    poly = world.shortest_path(start, goal)
    length = float(np.linalg.norm(np.diff(poly[:, :2], axis=0), axis=1).sum())
    if not cfg.min_geodesic <= length <= cfg.max_geodesic:
        return None
    n = int(np.clip(round(length / cfg.node_spacing) + 1, cfg.min_nodes, cfg.max_nodes))
    nodes = _resample(poly, n)
    if not world.is_navigable(nodes).all():
        return None
    return obj_id, nodes, length


def _walk(world: World, nodes: np.ndarray, yaw: float, tol: float) -> tuple[np.ndarray, list[int]]:
    """Dense ground truth: follow the nodes with the agent; locations after every FORWARD
    (`vln_policy.episodes.reference.walk_reference`, which also builds the nDTW reference of
    episode files that come without ground truth)."""
    return walk_reference(world, nodes, yaw, tol)


def _choose_landmark(
    k: int,
    nodes: np.ndarray,
    pano: list[Counter],
    toward: list[Counter],
    index: _HouseIndex,
    rng: np.random.Generator,
    cfg: GeneratorConfig,
    exclude: set[int],
) -> tuple[int | None, bool]:
    """Landmark for the event at interior node k: (object id or None, lookahead property)."""
    best: tuple[float, int, bool] | None = None
    for oid, n_pix in pano[k].items():
        if n_pix < cfg.min_visible_pixels or oid in exclude or oid not in index.objects:
            continue
        if index.ambiguous[oid]:
            continue
        o = index.objects[oid]
        dist = float(np.linalg.norm(np.asarray(o.position[:2]) - nodes[k, :2]))
        if dist > cfg.landmark_radius:
            continue
        in_view_before = toward[k - 1].get(oid, 0) >= cfg.min_visible_pixels
        if cfg.hidden_targets and pano[k - 1].get(oid, 0) > 0:
            continue  # seen from the node before: no lookahead needed to find it
        visible_after = pano[k + 1].get(oid, 0) >= cfg.min_visible_pixels
        score = (
            2.0 * (not in_view_before)
            + 1.0 * visible_after
            + 0.5 * index.has_distractor[oid]
            - 0.3 * dist
            + 0.01 * float(rng.random())
        )
        if best is None or score > best[0]:
            best = (score, oid, not in_view_before)
    if best is None:
        return None, False
    return best[1], best[2]


def _instructions(
    start_word: str,
    leaves_start_room: bool,
    start_room: str,
    events: list[tuple[str, int | None, str | None]],
    stop_object: int,
    index: _HouseIndex,
    templates: InstructionTemplates,
    variants: list[int],
) -> list[str]:
    out = []
    for v in variants:
        start = templates.pick("start", v, start_word)
        clause = templates.pick("leave_room" if leaves_start_room else "through_room", v)
        parts = [f"{start} {clause.format(room=start_room)}."]
        middle = []
        for j, (turn, lm, entered) in enumerate(events):
            if lm is None or j > 0:
                phrase = templates.pick("turn_plain", v + j, turn)
            else:
                landmark = index.phrase(lm, named_room=entered)
                phrase = templates.pick("turn", v + j, turn).format(landmark=landmark)
            if entered is not None:
                phrase += " " + templates.pick("enter_room", v + j).format(room=entered)
            middle.append(phrase)
        stop = templates.pick("stop", v).format(landmark=index.phrase(stop_object, True))
        if middle:
            conn = templates.pick("connector", v)
            body = f", {conn} ".join(middle) + f", and {stop}"
        else:
            body = stop
        parts.append(body[0].upper() + body[1:] + ".")
        out.append(" ".join(parts))
    return out


def _make_path(
    world: World,
    index: _HouseIndex,
    rng: np.random.Generator,
    cfg: GeneratorConfig,
    templates: InstructionTemplates,
) -> GeneratedPath | None:
    sampled = _sample_path(world, index, rng, cfg)
    if sampled is None:
        return None
    stop_object, nodes, length = sampled
    yaw = float(rng.uniform(-math.pi, math.pi))
    res = cfg.visibility_resolution
    pano = [_visible_counts(world.render_panorama(p, 0.0, resolution=res).object_id) for p in nodes]
    yaws = [_heading(nodes[k], nodes[k + 1]) for k in range(len(nodes) - 1)]
    views = world.render_views(nodes[:-1], yaws, resolution=res).object_id
    toward = [_visible_counts(v) for v in views]
    stop_in_last_panorama = pano[-2].get(stop_object, 0) > 0
    if cfg.hidden_targets and stop_in_last_panorama:
        return None  # the stop object would be seen before the last move
    thr = math.radians(cfg.turn_threshold_deg)
    turn_angles = [wrap_angle(yaws[k] - yaws[k - 1]) for k in range(1, len(nodes) - 1)]
    turns = [_direction_word(a, thr, math.pi + 1) for a in turn_angles]
    rooms = [int(r) for r in world.room_at(nodes)]
    # events: the sharpest turns (in path order), else one straight stretch in the middle
    order = sorted(
        (k for k in range(1, len(nodes) - 1) if turns[k - 1] != "straight"),
        key=lambda k: -abs(turn_angles[k - 1]),
    )[: cfg.max_turns]
    chosen = sorted(order) if order else ([len(nodes) // 2] if len(nodes) > 2 else [])
    events: list[tuple[str, int | None, str | None]] = []
    landmarks: list[int | None] = []
    lookahead: list[bool] = []
    after: list[bool] = []
    before_pano: list[bool] = []
    used = {stop_object}
    for j, k in enumerate(chosen):
        # only the first event is named by a landmark (keeps instructions near 25 words)
        lm, la = (None, False)
        if j == 0:
            lm, la = _choose_landmark(k, nodes, pano, toward, index, rng, cfg, used)
        if lm is not None:
            used.add(lm)
            lookahead.append(la)
            after.append(pano[k + 1].get(lm, 0) >= cfg.min_visible_pixels)
            before_pano.append(pano[k - 1].get(lm, 0) > 0)
        landmarks.append(lm)
        entered = None
        if rooms[k + 1] != rooms[k] and rooms[k + 1] >= 0:
            entered = index.room_type[rooms[k + 1]]
        events.append((turns[k - 1], lm, entered))
    first_dir = _heading(nodes[0], nodes[1])
    start_word = _direction_word(wrap_angle(first_dir - yaw), thr)
    if start_word == "straight":
        start_word = "forward"
    start_room = index.room_type.get(rooms[0], "room")
    leaves = rooms[1] != rooms[0] or rooms[min(2, len(rooms) - 1)] != rooms[0]
    offset = int(rng.integers(3))
    variants = [offset + v for v in range(cfg.instructions_per_path)]
    texts = _instructions(
        start_word, leaves, start_room, events, stop_object, index, templates, variants
    )
    locs, actions = _walk(world, nodes, yaw, cfg.gt_tolerance)
    if float(np.linalg.norm(locs[-1, :2] - nodes[-1, :2])) > 2 * cfg.gt_tolerance:
        logger.debug("path rejected: the ground-truth walker ended %s from the goal", locs[-1])
        return None
    return GeneratedPath(
        nodes=nodes,
        geodesic=length,
        start_yaw=yaw,
        turns=tuple(turns),
        events=tuple(chosen),
        start_turn=start_word,
        landmarks=tuple(landmarks),
        lookahead=tuple(lookahead),
        visible_after=tuple(after),
        stop_in_last_view=toward[-1].get(stop_object, 0) >= cfg.min_visible_pixels,
        stop_in_last_panorama=stop_in_last_panorama,
        landmark_in_previous_panorama=tuple(before_pano),
        distractors=sum(index.has_distractor[o] for o in used),
        stop_object=stop_object,
        instructions=tuple(texts),
        ground_truth=(locs, tuple(actions)),
    )


# --------------------------------------------------------------------------------------------
# Houses and splits
# --------------------------------------------------------------------------------------------


def generate_house_episodes(
    world: World,
    config: GeneratorConfig,
    split: str,
    house_key: int,
    templates: InstructionTemplates | None = None,
) -> list[GeneratedPath]:
    """``config.paths_per_house`` paths in one house (deterministic in config, split, key).

    Args:
        world: a generated house (with a spec).
        config: generator settings.
        split: 'train', 'val_seen' or 'val_unseen' (selects the random stream).
        house_key: the house's seed (part of the random stream).
        templates: instruction templates (default from ``config.templates``).
    """
    if split not in _SPLIT_CODES:
        raise ValueError(f"split: expected one of {sorted(_SPLIT_CODES)}, got {split!r}")
    templates = templates or load_templates(config.templates)
    index = _HouseIndex(world)
    rng = np.random.default_rng([config.seed, _SPLIT_CODES[split], int(house_key) & 0xFFFFFFFF])
    paths: list[GeneratedPath] = []
    attempts = 0
    budget = config.max_attempts * config.paths_per_house
    while len(paths) < config.paths_per_house and attempts < budget:
        attempts += 1
        p = _make_path(world, index, rng, config, templates)
        if p is not None:
            paths.append(p)
    if len(paths) < config.paths_per_house:
        logger.warning(
            "%s: %d of %d paths after %d attempts",
            world.name,
            len(paths),
            config.paths_per_house,
            attempts,
        )
    return paths


class _HouseCache:
    """One file per finished house: its paths, keyed by everything they depend on.

    The key is the SHA-256 of the generator config, the split, the house key, the house spec,
    the instruction templates and this module's source; the entry's own SHA-256 sits in a JSON
    sidecar written after it, so a torn or edited entry is detected and generated again.
    """

    def __init__(self, root: str | Path, config: GeneratorConfig, split: str) -> None:
        self.root = Path(root)
        templates = Path(config.templates) if config.templates else None
        self._base = {
            "config": json.dumps(asdict(config), sort_keys=True, default=str),
            "split": split,
            "templates": hashlib.sha256(
                (templates or assets_dir() / "instruction_templates.json").read_bytes()
            ).hexdigest(),
            "source": hashlib.sha256(Path(__file__).read_bytes()).hexdigest(),
        }

    def _digest(self, world: World, key: int) -> str:
        spec = world.spec.to_json() if world.spec is not None else ""
        blob = json.dumps({**self._base, "key": key, "spec": spec}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    def _files(self, world: World, key: int) -> tuple[Path, Path]:
        stem = f"{world.name}_k{key}"
        return self.root / f"{stem}.pkl", self.root / f"{stem}.json"

    def load(self, world: World, key: int) -> list[GeneratedPath] | None:
        data, meta = self._files(world, key)
        if not meta.is_file():
            return None
        try:
            info = json.loads(meta.read_text())
            blob = data.read_bytes()
        except (OSError, ValueError):
            info, blob = {}, b""
        if info.get("inputs") != self._digest(world, key):
            logger.warning("house cache %s: made from other inputs, generating again", data)
            return None
        if info.get("sha256") != hashlib.sha256(blob).hexdigest():
            logger.warning("house cache %s: contents changed (checksum), generating again", data)
            return None
        return pickle.loads(blob)

    def store(self, world: World, key: int, paths: list[GeneratedPath]) -> None:
        data, meta = self._files(world, key)
        blob = pickle.dumps(paths, protocol=pickle.HIGHEST_PROTOCOL)
        atomic_write_bytes(data, blob)
        info = {"inputs": self._digest(world, key), "sha256": hashlib.sha256(blob).hexdigest()}
        atomic_write_bytes(meta, (json.dumps(info) + "\n").encode())


def _house_worker(
    spec: Any, name: str, config: GeneratorConfig, split: str, key: int
) -> list[GeneratedPath]:
    """One house's paths in a worker process (one thread: the workers share the cores)."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    world = World.from_spec(spec, name=name)
    return generate_house_episodes(world, config, split, key)


def generate_split(
    worlds: list[World],
    config: GeneratorConfig,
    split: str,
    house_keys: list[int] | None = None,
    progress: Any = None,
    workers: int = 1,
    cache_dir: str | Path | None = None,
) -> GeneratedSplit:
    """Episodes of one split over ``worlds`` (scene ids are the worlds' names).

    Episode ids are consecutive integers from 1 (as strings); the instructions of one path
    share a trajectory id. ``house_keys`` (default: each spec's seed) select the random
    streams; ``progress(world_name, n_paths)`` is called after each house when given.
    ``workers > 1`` generates the houses in that many processes (each house's paths depend
    only on the config, the split and its key, so the split is the same for any count).
    ``cache_dir`` keeps each house's paths as it finishes (a killed run resumes from the houses
    it had; an entry made from other inputs or whose bytes changed is generated again).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
    templates = load_templates(config.templates)
    keys = house_keys or [int(w.spec.seed or 0) if w.spec else 0 for w in worlds]
    if len(keys) != len(worlds):
        raise ValueError(f"house_keys: expected {len(worlds)} keys, got {len(keys)}")
    for w in worlds:
        if w.spec is None:
            raise ValueError(f"worlds: expected generated houses with a spec, got {w.name!r}")
    out = GeneratedSplit()
    cache = _HouseCache(cache_dir, config, split) if cache_dir is not None else None
    per_house: list[list[GeneratedPath] | None] = [
        cache.load(w, key) if cache is not None else None
        for w, key in zip(worlds, keys, strict=True)
    ]
    todo = [h for h, paths in enumerate(per_house) if paths is None]
    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(
            min(workers, len(todo)), mp_context=mp.get_context("spawn")
        ) as pool:
            futures = {
                pool.submit(
                    _house_worker, worlds[h].spec, worlds[h].name, config, split, keys[h]
                ): h
                for h in todo
            }
            for fut in as_completed(futures):
                h = futures[fut]
                per_house[h] = fut.result()
                if cache is not None:
                    cache.store(worlds[h], keys[h], per_house[h])
    else:
        for h in todo:
            per_house[h] = generate_house_episodes(worlds[h], config, split, keys[h], templates)
            if cache is not None:
                cache.store(worlds[h], keys[h], per_house[h])
    for h, world in enumerate(worlds):
        paths = per_house[h]
        assert paths is not None
        out.failed_paths += config.paths_per_house - len(paths)
        for p in paths:
            out.paths.append(p)
            traj = len(out.paths)
            locs, actions = p.ground_truth
            for text in p.instructions:
                eid = str(len(out.episodes) + 1)
                out.episodes.append(
                    Episode(
                        episode_id=eid,
                        trajectory_id=traj,
                        scene_id=world.name,
                        start_position=tuple(p.nodes[0]),
                        start_yaw=p.start_yaw,
                        goals=(Goal(tuple(p.nodes[-1]), config.goal_radius),),
                        instruction_text=text,
                        reference_path=tuple(map(tuple, p.nodes)),
                        geodesic_distance=p.geodesic,
                    )
                )
                out.ground_truth.append(
                    GroundTruth(
                        episode_id=eid,
                        locations=tuple(map(tuple, locs)),
                        forward_steps=sum(a == ACTIONS["MOVE_FORWARD"] for a in actions),
                        actions=actions,
                    )
                )
        if progress is not None:
            progress(world.name, len(paths))
    logger.info("split %s: %s", split, out.stats())
    return out
