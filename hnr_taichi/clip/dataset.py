"""The synthetic CLIP's data set: samples rendered from the synthetic world, in cached shards.

Holds :class:`DataConfig` (which houses, how many views and crops, the cache folder), the
sample kinds (:data:`KIND_VIEW`, :data:`KIND_OBJECT`, :data:`KIND_REGION`), the rendering of
one house's captioned samples (:func:`render_house_samples`), the ``.npz`` shards
(:class:`SampleShard`, :func:`write_shard`, :func:`read_shard`, atomic writes) and the cache
keyed by the rendering settings (:func:`dataset_dir`, :func:`build_dataset` for training,
:func:`build_eval_set` for the held-out houses, :func:`load_samples`); a damaged cached shard is
rendered again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnr_taichi import checks
from hnr_taichi.clip.captions import (
    ObjectInfo,
    _count_ids,
    _main_room,
    caption_object,
    caption_region,
    caption_view,
    main_object,
)
from hnr_taichi.files import atomic_open, atomic_write_bytes

__all__ = [
    "DataConfig",
    "KIND_NAMES",
    "KIND_OBJECT",
    "KIND_REGION",
    "KIND_VIEW",
    "SampleShard",
    "build_dataset",
    "build_eval_set",
    "dataset_dir",
    "house_labels",
    "load_samples",
    "read_shard",
    "render_house_samples",
    "write_shard",
]

logger = logging.getLogger(__name__)

KIND_VIEW, KIND_OBJECT, KIND_REGION = 0, 1, 2
KIND_NAMES = ("view", "object", "region")


@dataclass(frozen=True)
class DataConfig:
    """How the training and held-out samples are rendered and cached."""

    cache_dir: str = "~/.cache/hnr_taichi/clip_data"  # shards live in <cache_dir>/<split>-<hash>
    train_seed_start: int = 1_000_000  # training houses: seeds train_seed_start + i
    n_train_houses: int = 1280  # number of training houses
    heldout_seed_start: int = 2_000_000  # held-out houses: seeds heldout_seed_start + i
    n_heldout_houses: int = 24  # number of held-out houses (zero-shot evaluation)
    min_rooms: int = 3  # rooms per house, drawn from [min_rooms, max_rooms]
    max_rooms: int = 7  # (the generator allows 2 to 8)
    views_per_house: int = 32  # random poses rendered per house
    aim_fraction: float = 0.6  # share of views turned towards a random object (+- jitter)
    aim_jitter_deg: float = 25.0  # standard deviation of the aim jitter
    object_crops_per_view: int = 3  # at most this many object crops per view
    region_crops_per_view: int = 2  # grid-cell crops per view
    grid: int = 7  # region crops are cells of a grid x grid split of the view
    min_object_pixels: int = 600  # smaller visible objects are neither cropped nor named
    min_main_fraction: float = 0.3  # a crop's object must cover this share of the crop
    region_min_fraction: float = 0.5  # a cell is captioned by its object above this share
    region_object_share: float = 0.75  # share of grid-cell crops drawn among cells with objects
    crop_pad: tuple[float, float] = (0.05, 0.3)  # random padding of object boxes (share of size)
    eval_pad: float = 0.1  # fixed padding of held-out object boxes
    store_size: int = 112  # training samples are stored at this many pixels square
    resolution: int = 224  # render resolution (the views' size)
    houses_per_shard: int = 8  # houses per .npz shard
    workers: int = 1  # processes rendering shards in parallel (not part of the cache key)

    def __post_init__(self) -> None:
        for name in (
            "n_train_houses",
            "n_heldout_houses",
            "views_per_house",
            "store_size",
            "resolution",
            "houses_per_shard",
            "grid",
            "workers",
        ):
            value = checks.integer(name, getattr(self, name), minimum=1, wrong_type=ValueError)
            object.__setattr__(self, name, value)
        for name in ("object_crops_per_view", "region_crops_per_view", "min_object_pixels"):
            value = checks.integer(name, getattr(self, name), minimum=0, wrong_type=ValueError)
            object.__setattr__(self, name, value)
        if not 2 <= self.min_rooms <= self.max_rooms <= 8:
            raise ValueError(
                f"min_rooms and max_rooms must satisfy 2 <= min_rooms <= max_rooms <= 8, got "
                f"{self.min_rooms} and {self.max_rooms}"
            )
        train = range(self.train_seed_start, self.train_seed_start + self.n_train_houses)
        held = range(self.heldout_seed_start, self.heldout_seed_start + self.n_heldout_houses)
        if train.start < held.stop and held.start < train.stop:
            raise ValueError(
                f"train_seed_start / heldout_seed_start: training seeds [{train.start}, "
                f"{train.stop}) overlap held-out seeds [{held.start}, {held.stop})"
            )
        for name in (
            "aim_fraction",
            "min_main_fraction",
            "region_min_fraction",
            "region_object_share",
        ):
            checks.number(name, getattr(self, name), minimum=0, maximum=1)
        if len(self.crop_pad) != 2 or not 0.0 <= self.crop_pad[0] <= self.crop_pad[1]:
            raise ValueError(
                f"crop_pad must be (low, high) with 0 <= low <= high, got {self.crop_pad!r}"
            )
        if self.eval_pad < 0:
            raise ValueError(f"eval_pad must be >= 0, got {self.eval_pad!r}")
        if self.resolution % self.grid:
            raise ValueError(
                f"resolution must be divisible by grid, got {self.resolution} and {self.grid}"
            )

    def train_seeds(self) -> list[int]:
        return list(range(self.train_seed_start, self.train_seed_start + self.n_train_houses))

    def heldout_seeds(self) -> list[int]:
        return list(range(self.heldout_seed_start, self.heldout_seed_start + self.n_heldout_houses))


# ----------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class SampleShard:
    """Samples of one shard.

    Attributes:
        images: ``[n, S, S, 3]`` uint8 (training shards) or ``[n_views, R, R, 3]`` (eval).
        captions: ``n`` captions (training) or ``n_crops`` "" (eval).
        kind: ``[n]`` int8, :data:`KIND_VIEW` / :data:`KIND_OBJECT` / :data:`KIND_REGION`.
        category: ``[n]`` int16 catalog category index of the main object (-1 = none).
        house: ``[n]`` int64 house seed.
        boxes: eval shards: ``[n_crops, 4]`` float32 (x0, y0, x1, y1) pixel boxes; else None.
        view_index: eval shards: ``[n_crops]`` int64 view of each box; else None.
        colours: eval shards: ``n_crops`` colour names of the crops' objects; else None.
        view_rooms: eval shards: ``n_views`` room types of the views (the room type covering
            most of the view's pixels); else None.
    """

    images: np.ndarray
    captions: list[str]
    kind: np.ndarray
    category: np.ndarray
    house: np.ndarray
    boxes: np.ndarray | None = None
    view_index: np.ndarray | None = None
    colours: list[str] | None = None
    view_rooms: list[str] | None = None

    def __len__(self) -> int:
        return len(self.kind)


def house_labels(spec: Any) -> tuple[dict[int, ObjectInfo], dict[int, str]]:
    """``(object id -> ObjectInfo, room id -> room type)`` of a house spec."""
    room_types = {int(r.id): str(r.type) for r in spec.rooms}
    objects = {
        int(o.id): ObjectInfo(str(o.category), str(o.colour), room_types.get(int(o.room), "house"))
        for o in spec.objects
    }
    return objects, room_types


def _resize(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``[h, w, 3]`` -> uint8 ``[size, size, 3]`` (bilinear, antialiased; squashed)."""
    from PIL import Image

    if image.shape[:2] == (size, size):
        return np.ascontiguousarray(image)
    pil = Image.fromarray(np.ascontiguousarray(image))
    return np.asarray(pil.resize((size, size), Image.Resampling.BILINEAR))


def _object_box(mask: np.ndarray, pad: float, height: int, width: int) -> tuple[int, ...]:
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    px, py = pad * (x1 - x0), pad * (y1 - y0)
    return (
        max(0, int(math.floor(x0 - px))),
        max(0, int(math.floor(y0 - py))),
        min(width, int(math.ceil(x1 + px))),
        min(height, int(math.ceil(y1 + py))),
    )


def _view_poses(world: Any, rng: np.random.Generator, cfg: DataConfig) -> tuple[np.ndarray, ...]:
    n = cfg.views_per_house
    positions = world.sample_navigable_point(rng, n)
    yaws = rng.uniform(-math.pi, math.pi, n)
    objects = world.spec.objects if world.spec is not None else []
    if objects:
        aim = rng.random(n) < cfg.aim_fraction
        targets = rng.integers(len(objects), size=n)
        jitter = rng.normal(0.0, math.radians(cfg.aim_jitter_deg), n)
        for i in np.nonzero(aim)[0]:
            target = np.asarray(objects[int(targets[i])].position, float)
            d = target[:2] - positions[i, :2]
            if np.hypot(*d) > 0.3:
                yaws[i] = math.atan2(d[1], d[0]) + jitter[i]
    return positions, yaws


def _visible_objects(
    object_id: np.ndarray, objects: Mapping[int, ObjectInfo], min_pixels: int
) -> list[int]:
    values, counts = _count_ids(object_id)
    return [int(v) for v, c in zip(values, counts, strict=True) if c >= min_pixels and v in objects]


def render_house_samples(
    world: Any,
    rng: np.random.Generator,
    cfg: DataConfig,
    categories: Sequence[str],
    split: str = "train",
) -> SampleShard:
    """Render one house's samples.

    ``split="train"``: whole views, object crops and grid-cell crops at ``cfg.store_size``,
    captioned. ``split="eval"``: the views at full resolution with the boxes (fixed padding
    ``cfg.eval_pad``) and main-object categories of their object crops.
    """
    checks.one_of("split", split, ("train", "eval"))
    if world.spec is None:
        raise ValueError("world must be a generated house with a spec (world.spec is None)")
    objects, room_types = house_labels(world.spec)
    cat_index = {name: i for i, name in enumerate(categories)}
    positions, yaws = _view_poses(world, rng, cfg)
    res = world.render_views(positions, yaws, resolution=cfg.resolution)
    seed = int(world.spec.seed) if world.spec.seed is not None else -1
    images: list[np.ndarray] = []
    captions: list[str] = []
    kinds: list[int] = []
    cats: list[int] = []
    boxes: list[tuple[int, ...]] = []
    view_index: list[int] = []
    colours: list[str] = []
    eval_views: list[np.ndarray] = []
    view_rooms: list[str] = []
    size = cfg.resolution
    cell = size // cfg.grid
    for v in range(len(positions)):
        rgb, oid, rid = res.rgb[v], res.object_id[v], res.room_id[v]
        visible = _visible_objects(oid, objects, cfg.min_object_pixels)
        if split == "train":
            images.append(_resize(rgb, cfg.store_size))
            captions.append(caption_view(oid, rid, objects, room_types, rng))
            kinds.append(KIND_VIEW)
            main = main_object(oid, 0.0)
            cats.append(cat_index.get(objects[main].category, -1) if main in objects else -1)
        chosen = list(visible)
        if split == "train":
            rng.shuffle(chosen)
            chosen = chosen[: cfg.object_crops_per_view]
        n_crops = 0
        for obj in chosen:
            if split == "train":
                pad = float(rng.uniform(*cfg.crop_pad))
            else:
                pad = cfg.eval_pad
            x0, y0, x1, y1 = _object_box(oid == obj, pad, size, size)
            crop_ids = oid[y0:y1, x0:x1]
            if main_object(crop_ids, cfg.min_main_fraction) != obj:
                continue  # occluded: another object (or nothing) dominates the crop
            info = objects[obj]
            if split == "train":
                images.append(_resize(rgb[y0:y1, x0:x1], cfg.store_size))
                captions.append(caption_object(info, rng))
                kinds.append(KIND_OBJECT)
                cats.append(cat_index.get(info.category, -1))
            else:
                boxes.append((x0, y0, x1, y1))
                view_index.append(len(eval_views))
                cats.append(cat_index.get(info.category, -1))
                colours.append(info.colour)
                captions.append("")
                kinds.append(KIND_OBJECT)
            n_crops += 1
        if split == "eval":
            if n_crops:
                eval_views.append(rgb)
                view_rooms.append(_main_room(rid, room_types))
            continue
        cells = oid[: cell * cfg.grid, : cell * cfg.grid].reshape(cfg.grid, cell, cfg.grid, cell)
        cell_ids = cells.transpose(0, 2, 1, 3).reshape(cfg.grid * cfg.grid, cell * cell)
        cell_main = [main_object(ids, cfg.region_min_fraction) for ids in cell_ids]
        with_object = [i for i, m in enumerate(cell_main) if m is not None and m in objects]
        for _ in range(cfg.region_crops_per_view):
            if with_object and rng.random() < cfg.region_object_share:
                c = with_object[int(rng.integers(len(with_object)))]
            else:
                c = int(rng.integers(cfg.grid * cfg.grid))
            gy, gx = divmod(c, cfg.grid)
            y0, x0 = gy * cell, gx * cell
            main = cell_main[c]
            info = objects.get(main) if main is not None else None
            room = _main_room(rid[y0 : y0 + cell, x0 : x0 + cell], room_types)
            images.append(_resize(rgb[y0 : y0 + cell, x0 : x0 + cell], cfg.store_size))
            captions.append(caption_region(info, room, rng))
            kinds.append(KIND_REGION)
            cats.append(cat_index.get(info.category, -1) if info is not None else -1)
    if split == "eval":
        stack = np.stack(eval_views) if eval_views else np.zeros((0, size, size, 3), np.uint8)
        return SampleShard(
            images=stack,
            captions=captions,
            kind=np.asarray(kinds, np.int8),
            category=np.asarray(cats, np.int16),
            house=np.full(len(kinds), seed, np.int64),
            boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
            view_index=np.asarray(view_index, np.int64),
            colours=colours,
            view_rooms=view_rooms,
        )
    return SampleShard(
        images=np.stack(images),
        captions=captions,
        kind=np.asarray(kinds, np.int8),
        category=np.asarray(cats, np.int16),
        house=np.full(len(kinds), seed, np.int64),
    )


def _concat(shards: Sequence[SampleShard]) -> SampleShard:
    if not shards:
        raise ValueError("shards must not be empty")
    has_boxes = shards[0].boxes is not None
    boxes = view_index = None
    colours = view_rooms = None
    if has_boxes:
        colours = [c for s in shards for c in (s.colours or [])]
        view_rooms = [r for s in shards for r in (s.view_rooms or [])]
        offsets = np.cumsum([0] + [len(s.images) for s in shards[:-1]])
        boxes = np.concatenate([s.boxes for s in shards])  # type: ignore[misc]
        view_index = np.concatenate(
            [s.view_index + o for s, o in zip(shards, offsets, strict=True)]  # type: ignore[operator]
        )
    return SampleShard(
        images=np.concatenate([s.images for s in shards]),
        captions=[c for s in shards for c in s.captions],
        kind=np.concatenate([s.kind for s in shards]),
        category=np.concatenate([s.category for s in shards]),
        house=np.concatenate([s.house for s in shards]),
        boxes=boxes,
        view_index=view_index,
        colours=colours,
        view_rooms=view_rooms,
    )


def write_shard(path: str | os.PathLike, shard: SampleShard) -> Path:
    """Write a shard as a compressed ``.npz``, atomically (temporary file + ``os.replace``)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "images": shard.images,
        "captions": np.asarray(shard.captions, dtype=np.str_).reshape(-1),
        "kind": shard.kind,
        "category": shard.category,
        "house": shard.house,
    }
    if shard.boxes is not None:
        arrays["boxes"] = shard.boxes
        arrays["view_index"] = shard.view_index  # type: ignore[assignment]
        arrays["colours"] = np.asarray(shard.colours or [], dtype=np.str_).reshape(-1)
        arrays["view_rooms"] = np.asarray(shard.view_rooms or [], dtype=np.str_).reshape(-1)
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


def read_shard(path: str | os.PathLike) -> SampleShard:
    """Read a shard written by :func:`write_shard`.

    Raises:
        ValueError: the file is not a readable shard (names the file).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            boxes = data["boxes"] if "boxes" in data.files else None
            return SampleShard(
                images=data["images"],
                captions=[str(c) for c in data["captions"]],
                kind=data["kind"],
                category=data["category"],
                house=data["house"],
                boxes=boxes,
                view_index=data["view_index"] if boxes is not None else None,
                colours=[str(c) for c in data["colours"]] if boxes is not None else None,
                view_rooms=[str(r) for r in data["view_rooms"]] if boxes is not None else None,
            )
    except FileNotFoundError:
        raise
    except Exception as error:  # noqa: BLE001 - any failure: unreadable shard
        raise ValueError(f"shard file {str(path)!r} is unreadable: {error}") from error


_RENDER_FIELDS = (
    "min_rooms",
    "max_rooms",
    "views_per_house",
    "aim_fraction",
    "aim_jitter_deg",
    "object_crops_per_view",
    "region_crops_per_view",
    "grid",
    "min_object_pixels",
    "min_main_fraction",
    "region_min_fraction",
    "region_object_share",
    "crop_pad",
    "eval_pad",
    "store_size",
    "resolution",
    "houses_per_shard",
)


def dataset_dir(cfg: DataConfig, split: str) -> Path:
    """``<cache_dir>/<split>-<hash of the rendering settings and seeds>``."""
    checks.one_of("split", split, ("train", "eval"))
    start = cfg.train_seed_start if split == "train" else cfg.heldout_seed_start
    key = {name: getattr(cfg, name) for name in _RENDER_FIELDS}
    from hnr_taichi.world.houses import MESH_VERSION

    key.update(split=split, seed_start=start, version=1, mesh_version=MESH_VERSION)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    return Path(cfg.cache_dir).expanduser() / f"{split}-{digest}"


def _catalog_categories() -> list[str]:
    from hnr_taichi.world import load_catalog

    return list(load_catalog().categories)


def _build(
    cfg: DataConfig,
    split: str,
    seeds: Sequence[int],
    progress: Callable[[int, int], None] | None,
) -> list[Path]:
    directory = dataset_dir(cfg, split)
    directory.mkdir(parents=True, exist_ok=True)
    categories = _catalog_categories()
    meta = directory / "meta.json"
    if not meta.exists():
        info = {"data_config": dataclasses.asdict(cfg), "split": split, "categories": categories}
        _write_text_atomic(meta, json.dumps(info, indent=1))
    paths = []
    todo = []
    n_shards = math.ceil(len(seeds) / cfg.houses_per_shard)
    for k in range(n_shards):
        chunk = seeds[k * cfg.houses_per_shard : (k + 1) * cfg.houses_per_shard]
        path = directory / f"shard_{chunk[0]}_{chunk[-1]}.npz"
        paths.append(path)
        problem = _shard_problem(path) if path.exists() else None
        if problem is not None:
            logger.warning("cached shard %s is unusable (%s); rendering it again", path, problem)
        if not path.exists() or problem is not None:
            todo.append((path, list(chunk)))
    done = n_shards - len(todo)
    if progress is not None and done:
        progress(done, n_shards)
    jobs = [(cfg, split, str(path), chunk, categories) for path, chunk in todo]
    if cfg.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            for _ in pool.imap_unordered(_render_shard, jobs):
                done += 1
                if progress is not None:
                    progress(done, n_shards)
    else:
        for job in jobs:
            _render_shard(job)
            done += 1
            if progress is not None:
                progress(done, n_shards)
    return paths


def _render_shard(job: tuple[DataConfig, str, str, list[int], list[str]]) -> str:
    """Render the houses of one shard and write it atomically (a pool worker or inline)."""
    from hnr_taichi.world import World

    cfg, split, path, chunk, categories = job
    if cfg.workers > 1:
        torch.set_num_threads(1)
    parts = []
    for seed in chunk:
        rng = np.random.default_rng([int(seed), 7])
        n_rooms = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
        world = World.from_seed(int(seed), n_rooms=n_rooms)
        parts.append(render_house_samples(world, rng, cfg, categories, split))
    write_shard(path, _concat(parts))
    logger.info("wrote %s", path)
    return path


_SHARD_MEMBERS = ("images.npy", "captions.npy", "kind.npy", "category.npy", "house.npy")
_EVAL_MEMBERS = ("boxes.npy", "view_index.npy", "colours.npy", "view_rooms.npy")


def _shard_problem(path: Path) -> str | None:
    """Why a cached shard cannot be read back (truncated, CRC mismatch, members missing), or
    None. Checks every member's CRC-32, so a flipped bit anywhere is found."""
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            wanted = _SHARD_MEMBERS + (_EVAL_MEMBERS if "boxes.npy" in names else ())
            missing = [m for m in wanted if m not in names]
            if missing:
                return f"members {missing} are missing"
            bad = z.testzip()
    except Exception as exc:  # noqa: BLE001 - BadZipFile, OSError, zlib.error, EOFError, ...
        return f"{type(exc).__name__}: {exc}"
    return None if bad is None else f"member {bad} fails its CRC check"


def build_dataset(
    cfg: DataConfig, progress: Callable[[int, int], None] | None = None
) -> list[Path]:
    """Render (or find in the cache) the training shards; returns their paths.

    ``progress(done_shards, n_shards)`` is called after every shard.
    """
    return _build(cfg, "train", cfg.train_seeds(), progress)


def build_eval_set(
    cfg: DataConfig, progress: Callable[[int, int], None] | None = None
) -> list[Path]:
    """Render (or find in the cache) the held-out evaluation shards; returns their paths."""
    return _build(cfg, "eval", cfg.heldout_seeds(), progress)


def load_samples(paths: Sequence[str | os.PathLike]) -> SampleShard:
    """All samples of some shards, concatenated."""
    return _concat([read_shard(p) for p in paths])


def _write_text_atomic(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
