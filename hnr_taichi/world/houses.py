"""Procedural multi-room houses: spec generation, validation, mesh building, .glb + .json I/O.

A house is a rectangle split into 2-8 axis-aligned rooms (binary space partition), walls
(0.1 m thick, 2.6 m high) with 0.9 m doorways along a random spanning tree of adjacent rooms
(plus a few extra doors), per-room floor, wall and ceiling colours, and furniture from the
catalog placed without overlap, inside its room, clear of every doorway, and such that all
doorways stay connected for the agent. The same seed gives the same house on any machine:
all randomness comes from one ``numpy.random.default_rng(seed)`` and every number written to the
spec is rounded to millimetres.

The pieces live in their own modules, re-exported here: :mod:`hnr_taichi.world.house_spec` (the
spec dataclasses and constants), :mod:`hnr_taichi.world.house_layout` (generation and
validation) and :mod:`hnr_taichi.world.house_mesh` (the mesh). This module holds the files and
the cache (:func:`save_house`, :func:`load_house_spec`, :func:`cached_house`).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from hnr_taichi.world.catalog import Catalog
from hnr_taichi.world.house_layout import _door_zone as _door_zone
from hnr_taichi.world.house_layout import _wall_pieces as _wall_pieces
from hnr_taichi.world.house_layout import generate_house, validate_spec
from hnr_taichi.world.house_mesh import build_house_mesh, face_rooms
from hnr_taichi.world.house_spec import CEILING_COLOUR as CEILING_COLOUR
from hnr_taichi.world.house_spec import DOOR_CLEARANCE as DOOR_CLEARANCE
from hnr_taichi.world.house_spec import DOOR_HEIGHT as DOOR_HEIGHT
from hnr_taichi.world.house_spec import DOOR_WIDTH as DOOR_WIDTH
from hnr_taichi.world.house_spec import EXTERIOR_COLOUR as EXTERIOR_COLOUR
from hnr_taichi.world.house_spec import (
    MESH_VERSION,
    SPEC_VERSION,
    Door,
    HouseObject,
    HouseSpec,
    Room,
    point_in_polygon,
)
from hnr_taichi.world.house_spec import MIN_ROOM_SIDE as MIN_ROOM_SIDE
from hnr_taichi.world.house_spec import WALL_HEIGHT as WALL_HEIGHT
from hnr_taichi.world.house_spec import WALL_THICKNESS as WALL_THICKNESS
from hnr_taichi.world.house_spec import _polys_overlap as _polys_overlap

from ..files import atomic_write_bytes, atomic_write_json, file_sha256, read_json

__all__ = [
    "Door",
    "HouseObject",
    "HouseSpec",
    "Room",
    "build_house_mesh",
    "cached_house",
    "face_rooms",
    "generate_house",
    "load_house_spec",
    "point_in_polygon",
    "save_house",
    "validate_spec",
]

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- I/O


def save_house(
    spec: HouseSpec, path: str | Path, catalog: Catalog | None = None
) -> tuple[Path, Path]:
    """Write ``<path>.glb`` and ``<path>.json`` (``path`` without or with either suffix)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".glb", ".json") else p
    glb, js = stem.with_suffix(".glb"), stem.with_suffix(".json")
    scene = build_house_mesh(spec, catalog)
    atomic_write_bytes(glb, scene.export(file_type="glb"))
    atomic_write_bytes(js, spec.to_json().encode())
    return glb, js


def load_house_spec(path: str | Path) -> HouseSpec:
    """Read a house spec JSON file."""
    return HouseSpec.from_dict(read_json(path, "path", "house spec .json"))


def default_cache_dir() -> Path:
    """Cache folder for houses: ``$HNR_CACHE/houses`` or ``~/.cache/hnr_taichi/houses``."""
    base = os.environ.get("HNR_CACHE")
    return Path(base) / "houses" if base else Path.home() / ".cache" / "hnr_taichi" / "houses"


def cached_house(
    seed: int, n_rooms: int = 4, cache_dir: str | Path | None = None, catalog: Catalog | None = None
) -> tuple[Path, Path]:
    """``(glb, json)`` paths of a generated house, generating and caching it on first use.

    A cache entry is ``<stem>.glb``, ``<stem>.json`` and ``<stem>.sha256`` (the SHA-256 of the
    other two, written last; every file is written atomically). An entry with a missing file,
    a digest that does not match (a truncated or corrupted file) or a spec of another house is
    rebuilt, with a warning, so a damaged cache never reaches the renderer.
    """
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    stem = d / f"house_s{int(seed)}_r{int(n_rooms)}_v{SPEC_VERSION}m{MESH_VERSION}"
    glb, js, digests = (stem.with_suffix(s) for s in (".glb", ".json", ".sha256"))
    if glb.exists() or js.exists() or digests.exists():
        problem = _cache_problem(glb, js, digests, int(seed), int(n_rooms))
        if problem is None:
            return glb, js
        logger.warning("house cache entry %s: %s; rebuilding it", stem, problem)
    spec = generate_house(seed, n_rooms, catalog)
    glb, js = save_house(spec, stem, catalog)
    atomic_write_json(digests, {"glb": file_sha256(glb), "json": file_sha256(js)}, indent=1)
    return glb, js


def _cache_problem(glb: Path, js: Path, digests: Path, seed: int, n_rooms: int) -> str | None:
    """Why a cached house cannot be used, or None when it is intact."""
    for p in (glb, js, digests):
        if not p.is_file():
            return f"{p.name} is missing"
    try:
        expected = json.loads(digests.read_text())
        if not isinstance(expected, dict):
            raise ValueError("not a JSON object")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return f"{digests.name} is unreadable ({exc})"
    for key, p in (("glb", glb), ("json", js)):
        if expected.get(key) != file_sha256(p):
            return f"{p.name} does not match its SHA-256 in {digests.name} (truncated or corrupted)"
    try:
        spec = json.loads(js.read_text())
    except (UnicodeDecodeError, ValueError) as exc:
        return f"{js.name} is not valid JSON ({exc})"
    if (
        not isinstance(spec, dict)
        or spec.get("seed") != seed
        or len(spec.get("rooms", ())) != n_rooms
    ):
        return f"{js.name} is not the spec of house seed {seed} with {n_rooms} rooms"
    if spec.get("mesh_version", 1) != MESH_VERSION:
        return f"{js.name} records mesh version {spec.get('mesh_version', 1)}, not {MESH_VERSION}"
    return None
