"""Training of the shipped synthetic CLIP on views and crops rendered from the synthetic world.

Pipeline (``scripts/train_synthetic_clip.py train / eval / export``, over :func:`main`):

1. **Data** (:func:`build_dataset`): training houses (``World.from_seed``, seeds disjoint from
   the held-out ones) are rendered from random navigable poses (a share of the views aimed at a
   random object). Every view gives samples of three kinds, captioned from the per-pixel object
   and room ids: the whole view ("a view of a kitchen with a red refrigerator and a white
   dining table"), crops around visible objects ("a blue sofa in the living room") and cells of
   the 7 x 7 grid (HNR's region supervision: "part of a black piano"). Samples are stored at
   ``store_size`` pixels in ``.npz`` shards (atomic writes) under a cache folder keyed by the
   data config, so reruns never re-render.
2. **Training** (:func:`train`): symmetric InfoNCE (open_clip's ``ClipLoss``), AdamW with
   warm-up and cosine decay, bf16 autocast where the CPU has bf16 matrix instructions (fp32
   master weights), atomic checkpoints through :func:`hnr_taichi.save_checkpoint` every
   ``checkpoint_every`` steps; ``resume`` continues bit-exactly (every random draw is a
   function of the seed and the step). It logs to ``<run_dir>/log.jsonl`` and the same records
   (and the zero-shot scores at the end) as TensorBoard events in ``<run_dir>/tensorboard``.
   The result is exported with
   :func:`hnr_taichi.clip.save_clip` (loadable with ``load_clip(path)``, or as ``"synthetic"``
   from ``assets/clip/synthetic_clip.pt``).
3. **Evaluation** (:func:`evaluate_zero_shot`): zero-shot naming of the main object of crops of
   held-out houses among all catalog categories, through the public
   :meth:`ClipEncoder.crop_embeddings` / :meth:`ClipEncoder.text_embeddings`; top-1 and top-5.

Two exact shortcuts keep training fast on a CPU: the stride-32 patch embedding runs as one
matrix product instead of a convolution, and the causal text tower runs only up to the longest
caption of the batch instead of the full 77-token context. Both give the same outputs as
open_clip's ``encode_image`` / ``encode_text`` (pinned by tests).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Union

import numpy as np
import open_clip
import torch
import torch.nn.functional as F
from torch import nn

from hnr_taichi.checkpoint import load_checkpoint, save_checkpoint
from hnr_taichi.clip.configs import build_clip_model, synthetic_clip_config
from hnr_taichi.clip.encoder import ClipEncoder, bf16_supported
from hnr_taichi.clip.weights import load_clip, save_clip, synthetic_clip_path
from hnr_taichi.files import atomic_open, atomic_write_bytes
from hnr_taichi.provenance import git_revision, read_versions, resume_checkpoint, write_run_files
from hnr_taichi.runlog import SCHEMAS, TensorBoardLog, clip_eval_scalars

__all__ = [
    "OBJECT_TEMPLATES",
    "REGION_TEMPLATES",
    "VIEW_TEMPLATES",
    "EVAL_TEMPLATE",
    "KIND_VIEW",
    "KIND_OBJECT",
    "KIND_REGION",
    "ObjectInfo",
    "DataConfig",
    "TrainConfig",
    "EvalConfig",
    "SampleShard",
    "object_phrase",
    "caption_object",
    "caption_region",
    "caption_view",
    "main_object",
    "house_labels",
    "render_house_samples",
    "write_shard",
    "read_shard",
    "dataset_dir",
    "build_dataset",
    "build_eval_set",
    "load_samples",
    "tiny_clip_config",
    "encode_image_fast",
    "encode_text_fast",
    "contrastive_loss",
    "train",
    "evaluate_zero_shot",
    "main",
]

logger = logging.getLogger(__name__)

KIND_VIEW, KIND_OBJECT, KIND_REGION = 0, 1, 2
KIND_NAMES = ("view", "object", "region")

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
EVAL_TEMPLATE = "a photo of a {category}"  # zero-shot prompt ("a"/"an" fixed by the article)
EVAL_PAIR_TEMPLATE = "a photo of a {colour} {category}"  # colour + category among all pairs
EVAL_ROOM_TEMPLATE = "a view of a {room}"  # room type of a whole view among all room types


# ----------------------------------------------------------------------------- captions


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


# ----------------------------------------------------------------------------- configs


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
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for name in ("object_crops_per_view", "region_crops_per_view", "min_object_pixels"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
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
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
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


@dataclass(frozen=True)
class TrainConfig:
    """Training of the synthetic CLIP (the command line is generated from these fields)."""

    data: DataConfig = field(default_factory=DataConfig)  # rendered data set
    run_dir: str = "runs/synthetic_clip"  # checkpoints, config, versions, log.jsonl, eval
    output: str = ""  # exported model ("" = <run_dir>/synthetic_clip.pt)
    model: str = "synthetic"  # "synthetic" (SYNTHETIC_CLIP_CONFIG) or "tiny" (tests)
    seed: int = 0  # seeds the weights, the batch order, the flips and everything else
    steps: int = 600  # optimizer steps
    batch_size: int = 128  # samples per step (contrastive negatives: batch_size - 1)
    lr: float = 5e-4  # peak learning rate
    min_lr_ratio: float = 0.05  # final learning rate = lr * min_lr_ratio (cosine decay)
    warmup_steps: int = 40  # linear warm-up
    weight_decay: float = 0.1  # AdamW weight decay (not on gains, biases, embeddings, scale)
    betas: tuple[float, float] = (0.9, 0.98)  # AdamW betas
    eps: float = 1e-6  # AdamW epsilon
    grad_clip: float = 1.0  # gradient norm clip (0 = off)
    logit_scale_lr_mult: float = 20.0  # learning-rate multiplier of the logit scale (short runs)
    caption_positives: bool = True  # equal captions in a batch are positives (else ClipLoss)
    precision: str = "auto"  # "auto" (bf16 autocast where supported), "bf16" or "fp32"
    flip: bool = True  # random horizontal flips (captions say nothing about left / right)
    patch_dropout: float = 0.5  # FLIP-style share of patch tokens dropped while training
    unmasked_fraction: float = 0.15  # the last share of the steps trains without patch dropout
    view_weight: float = 1.0  # relative sampling weight of whole-view samples
    object_weight: float = 2.0  # relative sampling weight of object crops
    region_weight: float = 0.5  # relative sampling weight of grid-cell crops
    checkpoint_every: int = 50  # steps between atomic checkpoints
    log_every: int = 10  # steps between JSONL log lines
    max_minutes: float = 0.0  # wall-clock budget of this invocation's training (0 = none)
    resume: bool = False  # continue from <run_dir>/checkpoint.pt
    init_from: str = ""  # warm start: weights of a clip or clip-train checkpoint (fresh optimizer)
    threads: int = 0  # torch threads (0 = leave as is)
    max_train_samples: int = 0  # use at most this many training samples (0 = all; tests)
    evaluate: bool = True  # run the zero-shot evaluation after training
    tensorboard: bool = True  # also write the log as TensorBoard events (<run_dir>/tensorboard)

    def __post_init__(self) -> None:
        if not isinstance(self.data, DataConfig):
            raise TypeError(f"data must be a DataConfig, got {type(self.data).__name__}")
        if self.model not in ("synthetic", "tiny"):
            raise ValueError(f"model must be 'synthetic' or 'tiny', got {self.model!r}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision must be 'auto', 'bf16' or 'fp32', got {self.precision!r}")
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be at least 2 (negatives), got {self.batch_size}")
        for name in ("warmup_steps", "threads", "max_train_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        for name in ("lr", "eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in (
            "weight_decay",
            "grad_clip",
            "logit_scale_lr_mult",
            "max_minutes",
            "view_weight",
            "object_weight",
            "region_weight",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.view_weight + self.object_weight + self.region_weight <= 0:
            raise ValueError("view_weight, object_weight and region_weight must not all be 0")
        if not 0.0 <= self.patch_dropout < 1.0:
            raise ValueError(f"patch_dropout must be in [0, 1), got {self.patch_dropout!r}")
        if not 0.0 <= self.unmasked_fraction <= 1.0:
            raise ValueError(f"unmasked_fraction must be in [0, 1], got {self.unmasked_fraction!r}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")

    @property
    def output_path(self) -> Path:
        return Path(self.output) if self.output else Path(self.run_dir) / "synthetic_clip.pt"


@dataclass(frozen=True)
class EvalConfig:
    """Zero-shot evaluation of a CLIP on object crops of held-out houses."""

    data: DataConfig = field(default_factory=DataConfig)  # which held-out houses (and cache)
    weights: str = "synthetic"  # load_clip spec: "synthetic", a checkpoint path, "random", ...
    prompt: str = EVAL_TEMPLATE  # zero-shot prompt, "{category}" is replaced
    pair_prompt: str = EVAL_PAIR_TEMPLATE  # colour + category prompt ("{colour}", "{category}")
    room_prompt: str = EVAL_ROOM_TEMPLATE  # room type of a whole view ("{room}")
    output: str = ""  # JSON report ("" = print only)
    precision: str = "fp32"  # ClipEncoder precision ("fp32" or "bf16")
    batch_size: int = 64  # images per forward pass
    threads: int = 0  # torch threads (0 = leave as is)

    def __post_init__(self) -> None:
        if not isinstance(self.data, DataConfig):
            raise TypeError(f"data must be a DataConfig, got {type(self.data).__name__}")
        if "{category}" not in self.prompt:
            raise ValueError(f"prompt must contain '{{category}}', got {self.prompt!r}")
        if "{category}" not in self.pair_prompt or "{colour}" not in self.pair_prompt:
            raise ValueError(
                "pair_prompt must contain '{colour}' and '{category}', got "
                f"{self.pair_prompt!r}"
            )
        if "{room}" not in self.room_prompt:
            raise ValueError(f"room_prompt must contain '{{room}}', got {self.room_prompt!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {self.batch_size!r}")


def tiny_clip_config() -> dict[str, Any]:
    """A very small open_clip config of the same structure (tests): 64 px, 2 x 2 grid."""
    return {
        "embed_dim": 32,
        "quick_gelu": False,
        "vision_cfg": {
            "image_size": 64,
            "patch_size": 32,
            "width": 32,
            "layers": 1,
            "head_width": 16,
            "mlp_ratio": 2.0,
        },
        "text_cfg": {
            "context_length": 77,
            "vocab_size": 49408,
            "width": 16,
            "heads": 1,
            "layers": 1,
            "mlp_ratio": 2.0,
        },
    }


def _model_config(name: str) -> dict[str, Any]:
    return synthetic_clip_config() if name == "synthetic" else tiny_clip_config()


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
    if split not in ("train", "eval"):
        raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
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
    if split not in ("train", "eval"):
        raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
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


# ----------------------------------------------------------------------------- model


def encode_image_fast(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``model.encode_image(x)`` of an open_clip ViT with the patch convolution as a matmul.

    The stride = kernel convolution of the patch embedding is the same linear map as a
    product of the unfolded patches with the flattened kernel, several times faster on a CPU.

    Args:
        model: an open_clip ``CLIP`` with a ``VisionTransformer`` (no attentional pooling).
        x: ``[batch, 3, S, S]`` normalised input.

    Returns:
        ``[batch, D]`` unnormalised image embeddings (differentiable).
    """
    visual = model.visual
    conv = visual.conv1
    ph, pw = conv.kernel_size
    b, c, h, w = x.shape
    gh, gw = h // ph, w // pw
    patches = x.reshape(b, c, gh, ph, gw, pw).permute(0, 2, 4, 1, 3, 5).reshape(b, gh * gw, -1)
    tokens = patches @ conv.weight.reshape(conv.weight.shape[0], -1).t()
    if conv.bias is not None:
        tokens = tokens + conv.bias
    cls = visual.class_embedding.to(tokens.dtype).expand(b, 1, -1)
    tokens = torch.cat([cls, tokens], dim=1) + visual.positional_embedding.to(tokens.dtype)
    tokens = visual.ln_pre(visual.patch_dropout(tokens))
    tokens = visual.transformer(tokens)
    pooled, _ = visual._pool(tokens)
    return pooled @ visual.proj if visual.proj is not None else pooled


def encode_text_fast(model: nn.Module, text: torch.Tensor) -> torch.Tensor:
    """``model.encode_text(text)`` computed only up to the longest text of the batch.

    CLIP's text tower is causal and pools the end-of-text token (the argmax id), so tokens
    after it never influence the result: cutting the context there changes nothing.

    Args:
        model: an open_clip ``CLIP`` (causal text transformer, argmax pooling).
        text: ``[batch, context_length]`` token ids.

    Returns:
        ``[batch, D]`` unnormalised text embeddings (differentiable).
    """
    eot = text.argmax(dim=-1)
    length = int(eot.max()) + 1
    text = text[:, :length]
    cast_dtype = model.transformer.get_cast_dtype()
    x = model.token_embedding(text).to(cast_dtype) + model.positional_embedding[:length].to(
        cast_dtype
    )
    x = model.transformer(x, attn_mask=model.attn_mask[:length, :length])
    x = model.ln_final(x)
    x = x[torch.arange(x.shape[0], device=x.device), eot]
    proj = model.text_projection
    if isinstance(proj, nn.Linear):
        return proj(x)
    return x @ proj if proj is not None else x


def _param_groups(
    model: nn.Module, weight_decay: float, scale_lr_mult: float
) -> list[dict[str, Any]]:
    decay, no_decay, scale = [], [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if name in ("logit_scale", "logit_bias"):
            scale.append(param)
            continue
        exclude = param.ndim < 2 or "embedding" in name or name.endswith(".bias") or "ln_" in name
        (no_decay if exclude else decay).append(param)
    return [
        {"params": decay, "weight_decay": weight_decay, "lr_mult": 1.0},
        {"params": no_decay, "weight_decay": 0.0, "lr_mult": 1.0},
        {"params": scale, "weight_decay": 0.0, "lr_mult": scale_lr_mult},
    ]


def contrastive_loss(
    image_features: torch.Tensor,
    text_features: torch.Tensor,
    logit_scale: torch.Tensor,
    caption_ids: torch.Tensor | None = None,
) -> torch.Tensor:
    """Symmetric InfoNCE over a batch of L2-normalised ``[batch, D]`` image / text features.

    Without ``caption_ids`` this is open_clip's ``ClipLoss``: the i-th image and the i-th text
    are the only positives. With ``caption_ids`` ``[batch]`` (UniCL-style), samples that share a
    caption are positives of each other, the target spread evenly over them, so that two crops
    captioned "a photo of a sofa" are not pushed apart; with all ids distinct it equals
    ``ClipLoss`` exactly.
    """
    logits = logit_scale * image_features @ text_features.t()
    if caption_ids is None:
        labels = torch.arange(len(logits), device=logits.device)
        return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))
    same = (caption_ids[:, None] == caption_ids[None, :]).to(logits.dtype)
    target = same / same.sum(dim=1, keepdim=True)
    loss_i = -(target * F.log_softmax(logits, dim=1)).sum(dim=1).mean()
    loss_t = -(target * F.log_softmax(logits.t(), dim=1)).sum(dim=1).mean()
    return 0.5 * (loss_i + loss_t)


def _lr_at(cfg: TrainConfig, step: int) -> float:
    """Learning rate of (0-based) ``step``: linear warm-up, then cosine to lr * min_lr_ratio."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


# ----------------------------------------------------------------------------- training


class _Batches:
    """Deterministic batches: batch ``s`` is a function of (seed, s) only, so resuming at any
    step reproduces the uninterrupted run. Each "epoch" draws as many samples as there are, with
    replacement, each sample with probability proportional to its kind's weight."""

    def __init__(self, weights: np.ndarray, batch_size: int, seed: int):
        self.batch_size = batch_size
        self.seed = seed
        self.weights = weights / weights.sum()
        self.epoch_size = len(weights)
        self._cached: tuple[int, np.ndarray] | None = None

    def _epoch(self, epoch: int) -> np.ndarray:
        if self._cached is None or self._cached[0] != epoch:
            rng = np.random.default_rng([self.seed, 11, epoch])
            order = rng.choice(self.epoch_size, size=self.epoch_size, replace=True, p=self.weights)
            self._cached = (epoch, order)
        return self._cached[1]

    def indices(self, step: int) -> np.ndarray:
        start = step * self.batch_size
        out = []
        while len(out) < self.batch_size:
            epoch, offset = divmod(start + len(out), self.epoch_size)
            take = min(self.batch_size - len(out), self.epoch_size - offset)
            out.extend(self._epoch(epoch)[offset : offset + take].tolist())
        return np.asarray(out, np.int64)


def _autocast(precision: str) -> Any:
    use_bf16 = precision == "bf16" or (precision == "auto" and bf16_supported("cpu"))
    if use_bf16:
        return lambda: torch.autocast(device_type="cpu", dtype=torch.bfloat16)
    return None


def _prepare_batch(
    images: torch.Tensor,
    indices: np.ndarray,
    size: int,
    mean: torch.Tensor,
    std: torch.Tensor,
    flip: torch.Tensor | None,
) -> torch.Tensor:
    x = images[torch.from_numpy(indices)].permute(0, 3, 1, 2).float().div_(255.0)
    if flip is not None and bool(flip.any()):
        x[flip] = x[flip].flip(-1)
    if x.shape[-1] != size:
        x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False)
        x = x.clamp_(0.0, 1.0)
    return (x - mean) / std


_TRAIN_MODEL_NAME = "clip-train"


def train(
    cfg: TrainConfig,
    progress: Callable[[dict[str, Any]], None] | None = None,
    data_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Render (or load) the data, train, checkpoint and export the synthetic CLIP.

    Args:
        cfg: the training configuration.
        progress: called after every step with ``{"step", "steps", "loss", "lr",
            "images_per_s", ...}``.
        data_progress: ``(done_shards, n_shards)`` while the data set is rendered.

    Returns:
        A summary: steps done, final loss, minutes, throughput, paths, the zero-shot
        evaluation (when ``cfg.evaluate``) and whether the budget stopped it early.
    """
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "checkpoint.pt"
    resume_checkpoint(ckpt_path, cfg.resume)  # an explicit resume needs the checkpoint
    write_run_files(run_dir, cfg, bf16_supported=bf16_supported("cpu"))

    t_data = time.perf_counter()
    shards = build_dataset(cfg.data, data_progress)
    data = load_samples(shards)
    n_total = len(data)
    if cfg.max_train_samples and n_total > cfg.max_train_samples:
        data = SampleShard(
            images=data.images[: cfg.max_train_samples],
            captions=data.captions[: cfg.max_train_samples],
            kind=data.kind[: cfg.max_train_samples],
            category=data.category[: cfg.max_train_samples],
            house=data.house[: cfg.max_train_samples],
        )
    data_minutes = (time.perf_counter() - t_data) / 60.0
    logger.info(
        "data: %d samples (%s) from %d shards in %.1f min",
        len(data),
        {KIND_NAMES[k]: int((data.kind == k).sum()) for k in range(3)},
        len(shards),
        data_minutes,
    )

    model_cfg = _model_config(cfg.model)
    tokenizer = open_clip.SimpleTokenizer(context_length=model_cfg["text_cfg"]["context_length"])
    unique, inverse = np.unique(np.asarray(data.captions, dtype=np.str_), return_inverse=True)
    tokens = tokenizer([str(u) for u in unique])
    caption_index = torch.from_numpy(inverse.reshape(-1).astype(np.int64))
    images = torch.from_numpy(data.images)
    kind_weight = np.asarray([cfg.view_weight, cfg.object_weight, cfg.region_weight], np.float64)
    batches = _Batches(kind_weight[data.kind.astype(np.int64)], cfg.batch_size, cfg.seed)

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = build_clip_model(model_cfg)
    model.train()
    patch_dropout: nn.Module = nn.Identity()
    if cfg.patch_dropout > 0:
        from open_clip.transformer import PatchDropout

        patch_dropout = PatchDropout(cfg.patch_dropout)
    optimizer = torch.optim.AdamW(
        _param_groups(model, cfg.weight_decay, cfg.logit_scale_lr_mult),
        lr=cfg.lr,
        betas=cfg.betas,
        eps=cfg.eps,
    )
    size = int(model_cfg["vision_cfg"]["image_size"])
    mean = torch.tensor(open_clip.OPENAI_DATASET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(open_clip.OPENAI_DATASET_STD).view(1, 3, 1, 1)
    autocast = _autocast(cfg.precision)

    step = 0
    if cfg.init_from and not cfg.resume:
        init = load_checkpoint(cfg.init_from)
        if init.model_name not in (_TRAIN_MODEL_NAME, "clip"):
            raise ValueError(
                f"init_from: {cfg.init_from!r} is a {init.model_name!r} checkpoint, expected a "
                f"'clip' or {_TRAIN_MODEL_NAME!r} checkpoint"
            )
        state = {
            k: v.float() if v.is_floating_point() else v for k, v in init.state["model"].items()
        }
        try:
            model.load_state_dict(state)
        except RuntimeError as error:
            raise ValueError(
                f"init_from: {cfg.init_from!r} does not fit the {cfg.model!r} model: "
                f"{str(error).splitlines()[0]}"
            ) from error
        logger.info("initialised the weights from %s", cfg.init_from)
    if cfg.resume:
        ckpt = load_checkpoint(ckpt_path, expected_model=_TRAIN_MODEL_NAME)
        if ckpt.config.get("model") != cfg.model:
            raise ValueError(
                f"resume: checkpoint {str(ckpt_path)!r} is of model {ckpt.config.get('model')!r}"
                f", the config asks for {cfg.model!r}"
            )
        model.load_state_dict(ckpt.state["model"])
        optimizer.load_state_dict(ckpt.state["optimizer"])
        step = int(ckpt.state["step"])
        logger.info("resumed from %s at step %d", ckpt_path, step)

    def save(at_step: int, last_loss: float) -> None:
        save_checkpoint(
            ckpt_path,
            _TRAIN_MODEL_NAME,
            cfg,
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "step": at_step,
                "loss": last_loss,
            },
        )

    log_path = run_dir / "log.jsonl"
    # a resumed run hides what a killed session logged past the checkpoint
    tb = TensorBoardLog(
        run_dir / "tensorboard", SCHEMAS["clip"], enabled=cfg.tensorboard, purge_step=step + 1
    )
    start = time.perf_counter()
    window_t, window_n = time.perf_counter(), 0
    loss_value = float("nan")
    losses: list[float] = []
    stopped_early = False
    with open(log_path, "a", encoding="utf-8") as log:
        if cfg.resume:
            log.write(json.dumps({"event": "resume", "step": step}) + "\n")
        while step < cfg.steps:
            if cfg.max_minutes and (time.perf_counter() - start) / 60.0 >= cfg.max_minutes:
                stopped_early = True
                logger.info(
                    "wall-clock budget of %.1f min reached at step %d", cfg.max_minutes, step
                )
                break
            torch.manual_seed(cfg.seed * 1_000_003 + step)  # the patch dropout's draws
            masked = step < round(cfg.steps * (1.0 - cfg.unmasked_fraction))
            model.visual.patch_dropout = patch_dropout if masked else nn.Identity()
            idx = batches.indices(step)
            flip = None
            if cfg.flip:
                gen = np.random.default_rng([cfg.seed, 13, step])
                flip = torch.from_numpy(gen.random(len(idx)) < 0.5)
            x = _prepare_batch(images, idx, size, mean, std, flip)
            batch_captions = caption_index[torch.from_numpy(idx)]
            text = tokens[batch_captions]
            lr = _lr_at(cfg, step)
            for group in optimizer.param_groups:
                group["lr"] = lr * group.get("lr_mult", 1.0)
            with autocast() if autocast is not None else contextlib.nullcontext():
                image_features = F.normalize(encode_image_fast(model, x).float(), dim=-1)
                text_features = F.normalize(encode_text_fast(model, text).float(), dim=-1)
                loss = contrastive_loss(
                    image_features,
                    text_features,
                    model.logit_scale.exp().float(),
                    batch_captions if cfg.caption_positives else None,
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = float("nan")
            if cfg.grad_clip:
                grad_norm = float(nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
            optimizer.step()
            with torch.no_grad():
                model.logit_scale.clamp_(0.0, math.log(100.0))
            step += 1
            loss_value = float(loss.detach())
            losses.append(loss_value)
            window_n += len(idx)
            elapsed = time.perf_counter() - window_t
            record = {
                "step": step,
                "steps": cfg.steps,
                "loss": loss_value,
                "lr": lr,
                "logit_scale": float(model.logit_scale.detach().exp()),
                "grad_norm": grad_norm,
                "images_per_s": window_n / elapsed if elapsed > 0 else float("nan"),
                "elapsed_min": (time.perf_counter() - start) / 60.0,
            }
            if step % cfg.log_every == 0 or step == cfg.steps:
                log.write(json.dumps(record) + "\n")
                log.flush()
                tb.write(record)
                window_t, window_n = time.perf_counter(), 0
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save(step, loss_value)
                tb.flush()
            if progress is not None:
                progress(record)
        if stopped_early:
            save(step, loss_value)
    train_minutes = (time.perf_counter() - start) / 60.0

    provenance = {
        "train_config": dataclasses.asdict(cfg),
        "steps_done": step,
        "final_loss": loss_value,
        "train_minutes_this_invocation": train_minutes,
        "n_train_samples": len(data),
        "train_seeds": [
            cfg.data.train_seed_start,
            cfg.data.train_seed_start + cfg.data.n_train_houses,
        ],
        "heldout_seeds": [
            cfg.data.heldout_seed_start,
            cfg.data.heldout_seed_start + cfg.data.n_heldout_houses,
        ],
    }
    model.visual.patch_dropout = nn.Identity()
    model.eval()
    output = save_clip(cfg.output_path, model, model_cfg, extra=provenance)
    summary: dict[str, Any] = {
        "steps_done": step,
        "steps": cfg.steps,
        "stopped_early": stopped_early,
        "final_loss": loss_value,
        "mean_loss_last_20": float(np.mean(losses[-20:])) if losses else float("nan"),
        "train_minutes": train_minutes,
        "data_minutes": data_minutes,
        "n_train_samples": len(data),
        "n_unique_captions": len(unique),
        "output": str(output),
        "run_dir": str(run_dir),
    }
    if cfg.evaluate:
        report = evaluate_zero_shot(
            EvalConfig(data=cfg.data, weights=str(output), output=str(run_dir / "eval.json"))
        )
        summary["zero_shot"] = {k: report[k] for k in ("top1", "top5", "n_crops", "chance")}
        summary["zero_shot"]["colour_category"] = {
            k: report["colour_category"][k] for k in ("top1", "colour_given_category_top1")
        }
        summary["zero_shot"]["room"] = {k: report["room"][k] for k in ("top1", "n")}
        tb.scalars(step, clip_eval_scalars(summary["zero_shot"]))
    tb.close()
    _write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary


# ----------------------------------------------------------------------------- evaluation


def _prompt(template: str, category: str) -> str:
    """``template`` with ``{category}`` filled in; "a {category}" takes "an" before a vowel."""
    template = template.replace("a {category}", "{category_a}")
    return template.format(category=category, category_a=_article(category))


def _fill(template: str, first: str, **values: str) -> str:
    """``template`` with ``values`` filled in; "a {<first>}..." takes "an" before a vowel of
    the filled-in phrase ("a photo of a {colour} {category}" -> "... an orange sofa")."""
    text = template.format(**values)
    lead = "a " + values[first]
    if lead in text and values[first][:1].lower() in "aeiou":
        text = text.replace(lead, "an " + values[first], 1)
    return text


def _top1(scores: torch.Tensor, labels: torch.Tensor, names: Sequence[str]) -> dict[str, Any]:
    """Top-1 accuracy of ``scores [n, n_classes]`` against ``labels [n]``, overall and per
    class name (classes with no sample are left out)."""
    hit = scores.argmax(dim=-1) == labels
    per = {
        name: {"n": int((labels == i).sum()), "top1": float(hit[labels == i].float().mean())}
        for i, name in enumerate(names)
        if bool((labels == i).any())
    }
    return {
        "top1": float(hit.float().mean()) if len(hit) else float("nan"),
        "n": len(labels),
        "n_classes": len(names),
        "chance": 1.0 / len(names),
        "per_class": per,
    }


def _colour_category_scores(
    encoder: ClipEncoder,
    crop_emb: torch.Tensor,
    labels: torch.Tensor,
    colours: Sequence[str],
    template: str,
) -> dict[str, Any]:
    """Zero-shot naming of colour and category together, among every (category, colour) pair
    the catalog allows, and of the colour alone among the colours of the true category."""
    from hnr_taichi.world import load_catalog

    catalog = load_catalog()
    names = list(catalog.categories)
    pairs = [(c, col) for c in names for col in catalog.categories[c].colours]
    index = {p: i for i, p in enumerate(pairs)}
    prompts = [_fill(template, "colour", colour=col, category=c) for c, col in pairs]
    text = encoder.text_embeddings(prompts, normalize=True)
    scores = crop_emb @ text.t()
    truth = torch.tensor(
        [index.get((names[int(k)], str(col)), -1) for k, col in zip(labels, colours, strict=True)],
        dtype=torch.int64,
    )
    known = truth >= 0
    report = _top1(scores[known], truth[known], [f"{col} {c}" for c, col in pairs])
    report.pop("per_class")
    # the colour alone: among the pairs of the crop's own category
    own = torch.tensor([[p[0] == names[int(k)] for p in pairs] for k in labels[known]])
    masked = scores[known].masked_fill(~own, float("-inf"))
    hit = masked.argmax(dim=-1) == truth[known]
    n_colours = own.sum(dim=-1).float()
    report["colour_given_category_top1"] = float(hit.float().mean())
    report["colour_given_category_chance"] = float((1.0 / n_colours).mean())
    return report


def evaluate_zero_shot(
    cfg: EvalConfig, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Zero-shot naming of the main object of held-out crops among all catalog categories.

    Crops are cut from full-resolution held-out views with :meth:`ClipEncoder.crop_embeddings`
    (as the rest of the project uses CLIP) and compared by cosine similarity with the text
    embeddings of ``cfg.prompt`` for every catalog category.

    Returns:
        ``{"top1", "top5", "chance", "n_crops", "n_houses", "n_categories", "per_category":
        {name: {"n", "top1"}}, "weights", "source", "prompt", ...}``; also written to
        ``cfg.output`` as JSON when given.
    """
    if not isinstance(cfg, EvalConfig):
        raise TypeError(f"cfg must be an EvalConfig, got {type(cfg).__name__}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    data = load_samples(build_eval_set(cfg.data, progress))
    categories = _catalog_categories()
    keep = data.category >= 0
    boxes = torch.from_numpy(data.boxes[keep])  # type: ignore[index]
    view_index = torch.from_numpy(data.view_index[keep])  # type: ignore[index]
    labels = torch.from_numpy(data.category[keep].astype(np.int64))
    encoder = ClipEncoder(
        load_clip(cfg.weights), precision=cfg.precision, batch_size=cfg.batch_size
    )
    prompts = [_prompt(cfg.prompt, c) for c in categories]
    text = encoder.text_embeddings(prompts, normalize=True)
    images = torch.from_numpy(data.images)
    sims: list[torch.Tensor] = []
    embs: list[torch.Tensor] = []
    chunk = 256
    for s in range(0, len(boxes), chunk):
        emb = encoder.crop_embeddings(
            images, boxes[s : s + chunk], view_index[s : s + chunk], normalize=True
        )
        embs.append(emb)
        sims.append(emb @ text.t())
    if not sims:
        raise ValueError("the held-out set has no object crops; increase n_heldout_houses")
    scores = torch.cat(sims)
    crop_emb = torch.cat(embs)
    top5 = scores.topk(min(5, len(categories)), dim=-1).indices
    hit1 = top5[:, 0] == labels
    hit5 = (top5 == labels[:, None]).any(dim=-1)
    per_category = {}
    for i, name in enumerate(categories):
        sel = labels == i
        if sel.any():
            per_category[name] = {"n": int(sel.sum()), "top1": float(hit1[sel].float().mean())}
    colours = [c for c, k in zip(data.colours or [], keep.tolist(), strict=True) if k]
    colour_category = _colour_category_scores(encoder, crop_emb, labels, colours, cfg.pair_prompt)
    from hnr_taichi.world import ROOM_TYPES

    room_names = list(ROOM_TYPES)
    room_text = encoder.text_embeddings(
        [_fill(cfg.room_prompt, "room", room=r) for r in room_names], normalize=True
    )
    view_emb = torch.cat(
        [
            encoder.image_embeddings(images[s : s + chunk], normalize=True)
            for s in range(0, len(images), chunk)
        ]
    )
    room_labels = torch.tensor(
        [room_names.index(r) if r in room_names else -1 for r in (data.view_rooms or [])],
        dtype=torch.int64,
    )
    known_room = room_labels >= 0
    room = _top1((view_emb @ room_text.t())[known_room], room_labels[known_room], room_names)
    room["prompt"] = cfg.room_prompt
    colour_category["prompt"] = cfg.pair_prompt
    report = {
        "top1": float(hit1.float().mean()),
        "top5": float(hit5.float().mean()),
        "chance": 1.0 / len(categories),
        "colour_category": colour_category,
        "room": room,
        "n_crops": len(labels),
        "n_views": len(images),
        "n_houses": cfg.data.n_heldout_houses,
        "heldout_seeds": [
            cfg.data.heldout_seed_start,
            cfg.data.heldout_seed_start + cfg.data.n_heldout_houses,
        ],
        "n_categories": len(categories),
        "prompt": cfg.prompt,
        "weights": cfg.weights,
        "source": encoder.source,
        "precision": cfg.precision,
        "per_category": per_category,
        "seconds": time.perf_counter() - t0,
        "versions": read_versions(),
        "git_revision": git_revision(),
    }
    if cfg.output:
        _write_text_atomic(Path(cfg.output), json.dumps(report, indent=1) + "\n")
    logger.info(
        "zero-shot top-1 %.3f top-5 %.3f on %d crops; colour + category %.3f; room %.3f",
        report["top1"],
        report["top5"],
        report["n_crops"],
        colour_category["top1"],
        room["top1"],
    )
    return report


# ----------------------------------------------------------------------------- command line


def _cli_train(cfg: TrainConfig) -> dict[str, Any]:
    from tqdm import tqdm

    data_bar: list[Any] = []

    def on_data(done: int, total: int) -> None:
        if not data_bar:
            data_bar.append(tqdm(total=total, desc="render shards", unit="shard"))
        data_bar[0].n = done
        data_bar[0].refresh()

    bar: list[Any] = []

    def on_step(record: dict[str, Any]) -> None:
        if not bar:
            bar.append(
                tqdm(total=record["steps"], initial=record["step"] - 1, desc="train", unit="step")
            )
        bar[0].update(1)
        bar[0].set_postfix(
            loss=f"{record['loss']:.3f}",
            img_s=f"{record['images_per_s']:.1f}",
            lr=f"{record['lr']:.1e}",
        )

    summary = train(cfg, progress=on_step, data_progress=on_data)
    for b in data_bar + bar:
        b.close()
    print(json.dumps(summary, indent=1))
    return summary


def _cli_eval(cfg: EvalConfig) -> dict[str, Any]:
    report = evaluate_zero_shot(cfg)
    brief = {k: v for k, v in report.items() if k not in ("per_category", "versions")}
    print(json.dumps(brief, indent=1))
    return report


def _cli_export(cfg: ExportConfig) -> Path:
    ckpt = load_checkpoint(cfg.checkpoint, expected_model=_TRAIN_MODEL_NAME)
    model_name = ckpt.config.get("model", "synthetic")
    model_cfg = _model_config(model_name)
    model = build_clip_model(model_cfg)
    model.load_state_dict(ckpt.state["model"])
    output = Path(cfg.output) if cfg.output else synthetic_clip_path()
    extra = {
        "train_config": ckpt.config,
        "steps_done": int(ckpt.state["step"]),
        "final_loss": float(ckpt.state.get("loss", float("nan"))),
        "exported_from": str(cfg.checkpoint),
    }
    save_clip(output, model.eval(), model_cfg, extra=extra)
    print(f"exported {cfg.checkpoint} (step {extra['steps_done']}) to {output}")
    return output


@dataclass(frozen=True)
class ExportConfig:
    """Export a training checkpoint as a CLIP checkpoint (default: the shipped asset)."""

    checkpoint: str = "runs/synthetic_clip/checkpoint.pt"  # training checkpoint (clip-train)
    output: str = ""  # target ("" = assets/clip/synthetic_clip.pt)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``train``, ``eval`` or ``export`` (``--help`` lists every option); returns
    the exit status (0; 1 with one line for a bad configuration or file)."""
    from hnr_taichi.cli import exit_status

    return exit_status("hnr-train-clip", run_cli, argv)


def run_cli(argv: Sequence[str] | None = None) -> Any:
    """`main`'s work; returns what the subcommand produced (the training or evaluation
    record, or the exported file's path)."""
    import tyro

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = tyro.cli(
        Union[  # noqa: UP007 - Annotated aliases do not support | on every supported Python
            Annotated[TrainConfig, tyro.conf.subcommand("train")],
            Annotated[EvalConfig, tyro.conf.subcommand("eval")],
            Annotated[ExportConfig, tyro.conf.subcommand("export")],
        ],
        args=list(argv) if argv is not None else None,
        description="Train, evaluate or export the synthetic CLIP of hnr_taichi.",
    )
    if isinstance(cfg, TrainConfig):
        return _cli_train(cfg)
    if isinstance(cfg, EvalConfig):
        return _cli_eval(cfg)
    return _cli_export(cfg)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
