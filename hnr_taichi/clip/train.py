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

The pieces live in their own modules (all their public names are re-exported here):
:mod:`hnr_taichi.clip.captions` (templates and captions), :mod:`hnr_taichi.clip.dataset`
(:class:`DataConfig`, rendering, shards and their cache), :mod:`hnr_taichi.clip.contrastive`
(the fast encoders and the loss), :mod:`hnr_taichi.clip.training` (:class:`TrainConfig`,
:func:`train`) and :mod:`hnr_taichi.clip.zero_shot` (:class:`EvalConfig`,
:func:`evaluate_zero_shot`). This module is the command line (``train``, ``eval``, ``export``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnr_taichi.checkpoint import load_checkpoint
from hnr_taichi.clip.captions import EMPTY_VIEW_TEMPLATES as EMPTY_VIEW_TEMPLATES
from hnr_taichi.clip.captions import (
    OBJECT_TEMPLATES,
    REGION_TEMPLATES,
    VIEW_TEMPLATES,
    ObjectInfo,
    caption_object,
    caption_region,
    caption_view,
    main_object,
    object_phrase,
)
from hnr_taichi.clip.captions import STRUCTURE_TEMPLATES as STRUCTURE_TEMPLATES
from hnr_taichi.clip.configs import build_clip_model
from hnr_taichi.clip.contrastive import contrastive_loss, encode_image_fast, encode_text_fast
from hnr_taichi.clip.dataset import KIND_NAMES as KIND_NAMES
from hnr_taichi.clip.dataset import (
    KIND_OBJECT,
    KIND_REGION,
    KIND_VIEW,
    DataConfig,
    SampleShard,
    build_dataset,
    build_eval_set,
    dataset_dir,
    house_labels,
    load_samples,
    read_shard,
    render_house_samples,
    write_shard,
)
from hnr_taichi.clip.dataset import _shard_problem as _shard_problem
from hnr_taichi.clip.training import (
    _TRAIN_MODEL_NAME,
    TrainConfig,
    _model_config,
    tiny_clip_config,
    train,
)
from hnr_taichi.clip.weights import save_clip, synthetic_clip_path
from hnr_taichi.clip.zero_shot import EVAL_PAIR_TEMPLATE as EVAL_PAIR_TEMPLATE
from hnr_taichi.clip.zero_shot import EVAL_ROOM_TEMPLATE as EVAL_ROOM_TEMPLATE
from hnr_taichi.clip.zero_shot import (
    EVAL_TEMPLATE,
    EvalConfig,
    evaluate_zero_shot,
)
from hnr_taichi.clip.zero_shot import _colour_category_scores as _colour_category_scores
from hnr_taichi.clip.zero_shot import _fill as _fill
from hnr_taichi.clip.zero_shot import _top1 as _top1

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


COMMANDS = {"train": TrainConfig, "eval": EvalConfig, "export": ExportConfig}


def _work(cfg: TrainConfig | EvalConfig | ExportConfig) -> Any:
    """`main`'s work: run the subcommand of ``cfg``; returns what it produced (the training or
    evaluation record, or the exported file's path)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if isinstance(cfg, TrainConfig):
        return _cli_train(cfg)
    if isinstance(cfg, EvalConfig):
        return _cli_eval(cfg)
    return _cli_export(cfg)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``train``, ``eval`` or ``export`` (``--help`` lists every option); returns
    the exit status: 0; 2 with one line for a bad value; 1 with one line for a file or
    checkpoint it cannot use."""
    from hnr_taichi.cli import run_command

    return run_command(
        "hnr-train-clip",
        COMMANDS,
        _work,
        argv,
        description="Train, evaluate or export the synthetic CLIP of hnr_taichi.",
    )


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
