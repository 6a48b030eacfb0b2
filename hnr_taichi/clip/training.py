"""The synthetic CLIP's training loop.

Holds :class:`TrainConfig`, the model configs (``"synthetic"`` and :func:`tiny_clip_config` for
tests), the optimizer's parameter groups and learning-rate schedule (AdamW, linear warm-up,
cosine decay), the deterministic batches (batch ``s`` is a function of the seed and ``s``) and
:func:`train`: render or load the data (:mod:`hnr_taichi.clip.dataset`), train with bf16
autocast where the CPU has bf16 matrix instructions, write atomic checkpoints (``resume``
continues bit-exactly), log to ``<run_dir>/log.jsonl`` and TensorBoard, export the model with
:func:`hnr_taichi.clip.save_clip` and run the zero-shot evaluation
(:mod:`hnr_taichi.clip.zero_shot`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import open_clip
import torch
import torch.nn.functional as F
from torch import nn

from hnr_taichi import checks
from hnr_taichi.checkpoint import load_checkpoint, save_checkpoint
from hnr_taichi.clip.configs import build_clip_model, synthetic_clip_config
from hnr_taichi.clip.contrastive import contrastive_loss, encode_image_fast, encode_text_fast
from hnr_taichi.clip.dataset import (
    KIND_NAMES,
    DataConfig,
    SampleShard,
    _write_text_atomic,
    build_dataset,
    load_samples,
)
from hnr_taichi.clip.encoder import bf16_supported
from hnr_taichi.clip.weights import save_clip
from hnr_taichi.clip.zero_shot import EvalConfig, evaluate_zero_shot
from hnr_taichi.provenance import resume_checkpoint, write_run_files
from hnr_taichi.runlog import SCHEMAS, TensorBoardLog, clip_eval_scalars

__all__ = [
    "TrainConfig",
    "tiny_clip_config",
    "train",
]

logger = logging.getLogger(__name__)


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
        checks.one_of("model", self.model, ("synthetic", "tiny"))
        checks.one_of("precision", self.precision, ("auto", "bf16", "fp32"))
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            value = checks.integer(name, getattr(self, name), minimum=1, wrong_type=ValueError)
            object.__setattr__(self, name, value)
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be at least 2 (negatives), got {self.batch_size}")
        for name in ("warmup_steps", "threads", "max_train_samples"):
            value = checks.integer(name, getattr(self, name), minimum=0, wrong_type=ValueError)
            object.__setattr__(self, name, value)
        for name in ("lr", "eps"):
            checks.number(name, getattr(self, name), above=0, finite=False)
        for name in (
            "weight_decay",
            "grad_clip",
            "logit_scale_lr_mult",
            "max_minutes",
            "view_weight",
            "object_weight",
            "region_weight",
        ):
            checks.number(name, getattr(self, name), minimum=0, finite=False)
        if self.view_weight + self.object_weight + self.region_weight <= 0:
            raise ValueError("view_weight, object_weight and region_weight must not all be 0")
        checks.number("patch_dropout", self.patch_dropout, minimum=0, below=1)
        checks.number("unmasked_fraction", self.unmasked_fraction, minimum=0, maximum=1)
        checks.number("min_lr_ratio", self.min_lr_ratio, minimum=0, maximum=1)
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")

    @property
    def output_path(self) -> Path:
        return Path(self.output) if self.output else Path(self.run_dir) / "synthetic_clip.pt"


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


# ----------------------------------------------------------------------------- optimizer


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
