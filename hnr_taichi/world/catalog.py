"""The furniture catalog (``assets/catalog.json``): categories, colours and room types."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from hnr_taichi.assets import assets_dir
from hnr_taichi.files import read_json
from hnr_taichi.world.furniture import FURNITURE_SHAPES

__all__ = ["ROOM_TYPES", "Catalog", "Category", "load_catalog"]

logger = logging.getLogger(__name__)

ROOM_TYPES: tuple[str, ...] = (
    "living room",
    "kitchen",
    "bedroom",
    "bathroom",
    "office",
    "dining room",
    "hallway",
)
SHAPES: tuple[str, ...] = FURNITURE_SHAPES


@dataclass(frozen=True)
class Category:
    """One furniture category.

    Attributes:
        name: e.g. ``"bed"``.
        shape: mesh builder name (one of ``SHAPES``).
        colours: colour names it may have (keys of :attr:`Catalog.colours`).
        size_min, size_max: ``(depth, width, height)`` range in metres; depth is along the
            direction the object faces.
        rooms: room types it may be placed in.
        placement: ``"wall"`` (back against a wall) or ``"free"``.
    """

    name: str
    shape: str
    colours: tuple[str, ...]
    size_min: tuple[float, float, float]
    size_max: tuple[float, float, float]
    rooms: tuple[str, ...]
    placement: str


@dataclass(frozen=True)
class Catalog:
    """Categories by name, colours by name (RGB uint8) and per-room-type floor/wall colours."""

    categories: dict[str, Category]
    colours: dict[str, tuple[int, int, int]]
    room_types: dict[str, dict[str, list[list[int]]]]

    def for_room(self, room_type: str) -> list[Category]:
        """Categories allowed in a room type, in catalog order."""
        return [c for c in self.categories.values() if room_type in c.rooms]

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "catalog") -> Catalog:
        """Parse and validate a catalog dictionary (the JSON file's content)."""
        try:
            colours = {str(k): tuple(int(x) for x in v) for k, v in data["colours"].items()}
            room_types = dict(data["room_types"])
            raw = list(data["categories"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{source}: expected keys 'colours', 'room_types', 'categories', got error {exc}"
            ) from exc
        for rt in room_types:
            if rt not in ROOM_TYPES:
                raise ValueError(f"{source}: room type {rt!r} is not one of {ROOM_TYPES}")
        cats: dict[str, Category] = {}
        for entry in raw:
            try:
                c = Category(
                    name=str(entry["name"]),
                    shape=str(entry["shape"]),
                    colours=tuple(str(x) for x in entry["colours"]),
                    size_min=tuple(float(x) for x in entry["size_min"]),  # type: ignore[arg-type]
                    size_max=tuple(float(x) for x in entry["size_max"]),  # type: ignore[arg-type]
                    rooms=tuple(str(x) for x in entry["rooms"]),
                    placement=str(entry.get("placement", "wall")),
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{source}: bad category entry {entry!r}: {exc}") from exc
            where = f"{source}: category {c.name!r}"
            if c.shape not in SHAPES:
                raise ValueError(f"{where}: shape expected one of {SHAPES}, got {c.shape!r}")
            if c.placement not in ("wall", "free"):
                raise ValueError(
                    f"{where}: placement expected 'wall' or 'free', got {c.placement!r}"
                )
            if len(c.size_min) != 3 or len(c.size_max) != 3:
                raise ValueError(f"{where}: sizes expected 3 numbers each")
            if any(a <= 0 or a > b for a, b in zip(c.size_min, c.size_max, strict=True)):
                raise ValueError(
                    f"{where}: expected 0 < size_min <= size_max, got {c.size_min}, {c.size_max}"
                )
            for col in c.colours:
                if col not in colours:
                    raise ValueError(f"{where}: colour {col!r} is not in the catalog's colours")
            for r in c.rooms:
                if r not in ROOM_TYPES:
                    raise ValueError(f"{where}: room type {r!r} is not one of {ROOM_TYPES}")
            if c.name in cats:
                raise ValueError(f"{where}: duplicate category name")
            cats[c.name] = c
        return cls(categories=cats, colours=colours, room_types=room_types)


@lru_cache(maxsize=8)
def _load_cached(path: str) -> Catalog:
    data = read_json(path, "path", "catalog JSON file")
    cat = Catalog.from_dict(data, source=path)
    logger.debug("catalog %s: %d categories", path, len(cat.categories))
    return cat


def load_catalog(path: str | Path | None = None) -> Catalog:
    """Load the furniture catalog (default: ``assets/catalog.json``)."""
    return _load_cached(str(Path(path) if path is not None else assets_dir() / "catalog.json"))
