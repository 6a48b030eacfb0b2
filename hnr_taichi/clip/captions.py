"""Captions of the synthetic CLIP's training samples, from per-pixel object and room ids.

Holds the caption templates (:data:`OBJECT_TEMPLATES`, :data:`REGION_TEMPLATES`,
:data:`VIEW_TEMPLATES` and the fallbacks for regions and views that show no object),
:class:`ObjectInfo` (what a caption says about one object) and the captioning of object crops
(:func:`caption_object`), grid-cell regions (:func:`caption_region`) and whole views
(:func:`caption_view`), with :func:`main_object`. Used by :mod:`hnr_taichi.clip.dataset`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "EMPTY_VIEW_TEMPLATES",
    "OBJECT_TEMPLATES",
    "ObjectInfo",
    "REGION_TEMPLATES",
    "STRUCTURE_TEMPLATES",
    "VIEW_TEMPLATES",
    "caption_object",
    "caption_region",
    "caption_view",
    "main_object",
    "object_phrase",
]

# "{obj}" is an object phrase with its article ("a blue sofa"), "{thing}" the same without the
# colour ("a sofa"), "{room}" the room type ("living room").
OBJECT_TEMPLATES: tuple[str, ...] = (
    "{obj}",
    "a photo of {thing}",
    "a photo of {obj}",
    "{obj} in the {room}",
    "{thing} in the {room}",
    "{thing}",
)
REGION_TEMPLATES: tuple[str, ...] = (
    "part of {obj}",
    "{obj}",
    "a close-up of {thing} in the {room}",
)
STRUCTURE_TEMPLATES: tuple[str, ...] = ("part of the {room}", "a piece of the {room}")
# "{objects}" is "a red refrigerator and a white dining table".
VIEW_TEMPLATES: tuple[str, ...] = (
    "a view of {room_a} with {objects}",
    "{room_a} with {objects}",
    "{objects} in the {room}",
)
EMPTY_VIEW_TEMPLATES: tuple[str, ...] = ("a view of {room_a}", "an empty {room}")


@dataclass(frozen=True)
class ObjectInfo:
    """What a caption says about one object: catalog category, colour name and room type."""

    category: str
    colour: str
    room: str


def _article(phrase: str) -> str:
    return ("an " if phrase[:1].lower() in "aeiou" else "a ") + phrase


def object_phrase(info: ObjectInfo, colour: bool = True) -> str:
    """``"a blue sofa"`` (or ``"a sofa"`` without the colour); "an" before a vowel."""
    return _article(f"{info.colour} {info.category}" if colour else info.category)


def _pick(templates: Sequence[str], rng: np.random.Generator) -> str:
    return templates[int(rng.integers(len(templates)))]


def caption_object(
    info: ObjectInfo, rng: np.random.Generator, templates: Sequence[str] = OBJECT_TEMPLATES
) -> str:
    """A caption of a crop of one object, from a randomly chosen template."""
    return _pick(templates, rng).format(
        obj=object_phrase(info), thing=object_phrase(info, colour=False), room=info.room
    )


def caption_region(info: ObjectInfo | None, room: str, rng: np.random.Generator) -> str:
    """A caption of a grid-cell region: its main object, or the room when it shows none."""
    if info is None:
        return _pick(STRUCTURE_TEMPLATES, rng).format(room=room)
    return caption_object(info, rng, REGION_TEMPLATES)


def _count_ids(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids >= 0, counts), most frequent first (ties: smaller id first)."""
    values, counts = np.unique(ids[ids >= 0], return_counts=True)
    order = np.lexsort((values, -counts))
    return values[order], counts[order]


def main_object(object_id: np.ndarray, min_fraction: float = 0.0) -> int | None:
    """The object id covering most pixels of an id map, or None when none covers at least
    ``min_fraction`` of its pixels (ties: the smaller id)."""
    ids = np.asarray(object_id)
    values, counts = _count_ids(ids)
    if len(values) == 0 or counts[0] < min_fraction * ids.size:
        return None
    return int(values[0])


def _main_room(room_id: np.ndarray, room_types: Mapping[int, str]) -> str:
    values, _ = _count_ids(np.asarray(room_id))
    for value in values:
        if int(value) in room_types:
            return room_types[int(value)]
    return "house"


def caption_view(
    object_id: np.ndarray,
    room_id: np.ndarray,
    objects: Mapping[int, ObjectInfo],
    room_types: Mapping[int, str],
    rng: np.random.Generator,
    min_fraction: float = 0.01,
    max_objects: int = 3,
) -> str:
    """A caption of a whole view from its per-pixel ids.

    Args:
        object_id: ``[H, W]`` int object ids (-1 = none).
        room_id: ``[H, W]`` int room ids (-1 = none); the most frequent known one names the room.
        objects: object id -> :class:`ObjectInfo`.
        room_types: room id -> room type.
        rng: chooses the template and how many objects to name (1 .. ``max_objects``).
        min_fraction: objects covering less of the view are not named.
        max_objects: at most this many objects, the largest first.
    """
    ids = np.asarray(object_id)
    room = _main_room(room_id, room_types)
    values, counts = _count_ids(ids)
    named = [
        objects[int(v)]
        for v, c in zip(values, counts, strict=True)
        if c >= min_fraction * ids.size and int(v) in objects
    ]
    if named:
        named = named[: int(rng.integers(1, max_objects + 1))]
    if not named:
        return _pick(EMPTY_VIEW_TEMPLATES, rng).format(room=room, room_a=_article(room))
    phrases = [object_phrase(info) for info in named]
    listed = phrases[0] if len(phrases) == 1 else ", ".join(phrases[:-1]) + " and " + phrases[-1]
    return _pick(VIEW_TEMPLATES, rng).format(room=room, room_a=_article(room), objects=listed)
