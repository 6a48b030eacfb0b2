"""Zero-shot evaluation of a CLIP on object crops and views of held-out synthetic houses.

Holds the prompts (:data:`EVAL_TEMPLATE`, :data:`EVAL_PAIR_TEMPLATE`,
:data:`EVAL_ROOM_TEMPLATE`), :class:`EvalConfig` and :func:`evaluate_zero_shot`: the main
object of held-out crops named among all catalog categories (top-1, top-5, per category),
colour and category together among every pair the catalog allows, and the room type of whole
views, through the public :meth:`ClipEncoder.crop_embeddings` /
:meth:`ClipEncoder.text_embeddings`.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnr_taichi import checks
from hnr_taichi.clip.captions import _article
from hnr_taichi.clip.dataset import (
    DataConfig,
    _catalog_categories,
    _write_text_atomic,
    build_eval_set,
    load_samples,
)
from hnr_taichi.clip.encoder import ClipEncoder
from hnr_taichi.clip.weights import load_clip
from hnr_taichi.provenance import git_revision, read_versions

__all__ = [
    "EVAL_PAIR_TEMPLATE",
    "EVAL_ROOM_TEMPLATE",
    "EVAL_TEMPLATE",
    "EvalConfig",
    "evaluate_zero_shot",
]

logger = logging.getLogger(__name__)

EVAL_TEMPLATE = "a photo of a {category}"  # zero-shot prompt ("a"/"an" fixed by the article)
EVAL_PAIR_TEMPLATE = "a photo of a {colour} {category}"  # colour + category among all pairs
EVAL_ROOM_TEMPLATE = "a view of a {room}"  # room type of a whole view among all room types


@dataclass(frozen=True)
class EvalConfig:
    """Zero-shot evaluation of a CLIP on object crops of held-out houses."""

    data: DataConfig = field(default_factory=DataConfig)  # which held-out houses (and cache)
    weights: str = "synthetic_v2"  # load_clip spec: "synthetic_v2", a checkpoint path, "random"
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
        checks.one_of("precision", self.precision, ("fp32", "bf16"))
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {self.batch_size!r}")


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
