"""HNR pre-training on synthetic training houses (PAPER.md, step 5).

The protocol: an episode starts at a random viewpoint of a training house and moves at random
to navigable candidates, at most ``max_episode_steps`` steps. At every step the agent's 12-view
panorama is CLIP-encoded (grid features) and lifted into the feature cloud; ``n_candidates``
future views at random headings (``future_views``: at unvisited candidates, the paper's
protocol, or at reachable points up to ``future_max_distance`` away, walls between allowed,
as hnr-eval places them) are rendered by HNR,
and ``n_regions`` random regions are supervised by CLIP embeddings of crops of the real future
view, plus the whole-view embedding (L_view) and, through the RGB-D branch, colour and depth
(L_rgbd).

Viewpoints: each house gets a fixed set of navigable viewpoints (at least ``node_spacing``
apart); candidates of a viewpoint are the viewpoints ``min_move`` to ``max_move`` metres away
along a straight navigable segment. The panoramas at viewpoints (CLIP grid features, depth,
embeddings, RGB points) are the expensive part and are cached per viewpoint; the future views
(random headings) are rendered and encoded fresh at every step.

A run starts from random weights or from another checkpoint's (``init``: same model config and
CLIP, a fresh optimizer; its file's SHA-256 is recorded in every checkpoint).

Runs as one process or under ``torchrun`` (DistributedDataParallel, gloo on the CPU): every rank
walks its own houses, gradients are averaged. Checkpoints hold the model, the optimizer, the
step and every rank's RNG and episode state, so ``resume`` continues exactly. Rank 0 logs to
``run_dir/log.jsonl`` and the same records as TensorBoard events in ``run_dir/tensorboard``.

The viewpoints and episodes (:class:`HouseViews`, :class:`Batch`, :class:`EpisodeSampler`) are
in :mod:`hnr_taichi.pretrain_data` (re-exported here); this module holds the configuration, the
model and CLIP builders, the training loop and the export of an inference checkpoint.

Example:
    >>> cfg = PretrainConfig(run_dir="runs/hnr", clip="random", steps=100)
    >>> result = pretrain(cfg)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import checks
from .checkpoint import load_checkpoint
from .feature_cloud import FeatureCloud, RGBPointCloud
from .files import file_sha256, remove_stale_temporaries, trim_jsonl
from .model import HNR, HNRConfig
from .pretrain_data import Batch, EpisodeSampler, HouseViews
from .provenance import resume_checkpoint, write_run_files
from .runlog import SCHEMAS, TensorBoardLog

__all__ = [
    "CHECKPOINT_NAME",
    "Batch",
    "HouseViews",
    "PretrainConfig",
    "PretrainResult",
    "EpisodeSampler",
    "build_clip_encoder",
    "build_model",
    "export_model",
    "pretrain",
]

logger = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
_MODEL_PRESETS = ("small", "paper")
_FUTURE_VIEWS = ("candidates", "reachable")


@dataclass(frozen=True)
class PretrainConfig:
    """Settings of :func:`pretrain` (one field per command-line option of ``hnr-pretrain``)."""

    run_dir: str = "runs/hnr_pretrain"  # output folder: config, versions, log.jsonl, checkpoint
    clip: str = "synthetic_v2"  # CLIP weights for load_clip: "synthetic_v2", "random", a path, ...
    clip_seed: int = 0  # seed of random CLIP weights (clip == "random" only)
    model: str = "small"  # HNR preset: "small" (CPU) or "paper"
    use_pos_embedding: bool = True  # relative positional embedding q_k (False: the ablation)
    k_neighbors: int = 4  # K nearest features per ray sample
    n_samples: int | None = None  # uniform samples per ray (None: the preset's)
    max_samples_per_ray: int | None = None  # keep the first this many samples per ray (None: all)
    densest_per_ray: int | None = None  # keep the densest this many samples per ray (None: all)
    precision: str = "fp32"  # "fp32" or "bf16" (autocast for the MLPs and transformers)
    # an "hnr" checkpoint (exported or a run's) whose weights start the run, with a fresh
    # optimizer (None: random init); its model config and CLIP must be this run's
    init: str | None = None
    train_seed: int = 2000  # first training house seed (houses train_seed .. + n_houses - 1)
    n_houses: int = 8  # training houses (split across ranks)
    n_rooms: int = 4  # rooms per generated house
    nodes_per_house: int = 32  # viewpoints per house (their panoramas are cached)
    node_spacing: float = 0.5  # minimum distance between viewpoints, metres
    min_move: float = 1.0  # nearest candidate distance, metres
    max_move: float = 3.0  # farthest candidate distance, metres
    max_episode_steps: int = 15  # steps per episode (the paper: at most 15)
    n_candidates: int = 4  # future views per step (random headings)
    # where the future views stand: "candidates" (unvisited walk candidates, min_move-max_move
    # m away along a straight navigable segment) or "reachable" (navigable points reachable
    # from the agent, future_min_distance-future_max_distance m away in a straight line,
    # walls between allowed, distance uniform: where hnr-eval places its future views)
    future_views: str = "candidates"
    future_min_distance: float = 0.25  # nearest "reachable" future view, metres
    future_max_distance: float = 6.5  # farthest "reachable" future view, metres
    n_regions: int = 8  # supervised regions per future view
    render_resolution: int = 224  # side of the rendered views (CLIP resizes to its input)
    rgbd_resolution: int = 16  # side of the RGB-D image rendered per future view (0: no L_rgbd)
    rgb_stride: int = 8  # pixel stride when lifting the RGB point cloud of a panorama
    steps: int = 1000  # optimizer steps (one navigation step per rank each)
    lr: float = 1e-4  # AdamW learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    grad_clip: float = 5.0  # gradient-norm clip (0: off)
    seed: int = 0  # seed of the model init, the episodes and dropout
    log_every: int = 10  # steps between JSONL log records
    checkpoint_every: int = 100  # steps between checkpoints (and one at the end)
    time_budget_min: float | None = None  # stop and checkpoint after this many minutes
    resume: bool = False  # continue from run_dir/checkpoint.pt (exactly)
    threads: int = 0  # torch threads per process (0: leave torch's default)
    progress: bool = True  # tqdm progress bar on rank 0 (command line only)
    tensorboard: bool = True  # also write the log as TensorBoard events (run_dir/tensorboard)

    def __post_init__(self) -> None:
        checks.text("run_dir", self.run_dir, what="a non-empty path", wrong_type=ValueError)
        checks.text("clip", self.clip, what="a non-empty weights spec", wrong_type=ValueError)
        checks.one_of("model", self.model, _MODEL_PRESETS)
        ints = {
            "k_neighbors": 1,
            "n_houses": 1,
            "n_rooms": 1,
            "nodes_per_house": 2,
            "max_episode_steps": 1,
            "n_candidates": 1,
            "n_regions": 1,
            "render_resolution": 8,
            "rgbd_resolution": 0,
            "rgb_stride": 1,
            "steps": 0,
            "log_every": 1,
            "checkpoint_every": 1,
            "threads": 0,
        }
        ints.update(clip_seed=0, train_seed=0, seed=0)
        for name, minimum in ints.items():
            value = checks.integer(
                name, getattr(self, name), minimum=minimum, wrong_type=ValueError
            )
            object.__setattr__(self, name, value)
        for name in ("n_samples", "max_samples_per_ray", "densest_per_ray"):
            value = getattr(self, name)
            if value is not None:
                value = checks.integer(
                    name, value, minimum=1, what="None or an int >= 1", wrong_type=ValueError
                )
                object.__setattr__(self, name, value)
        for name in ("node_spacing", "min_move", "max_move", "lr", "future_min_distance"):
            checks.number(name, getattr(self, name), above=0, wrong_type=ValueError)
        for name in ("weight_decay", "grad_clip"):
            checks.number(name, getattr(self, name), minimum=0, wrong_type=ValueError)
        if self.max_move <= self.min_move:
            raise ValueError(
                f"max_move: expected more than min_move = {self.min_move}, got {self.max_move}"
            )
        checks.one_of("future_views", self.future_views, _FUTURE_VIEWS)
        checks.number("future_max_distance", self.future_max_distance, wrong_type=ValueError)
        if self.future_max_distance <= self.future_min_distance:
            raise ValueError(
                f"future_max_distance: expected more than future_min_distance = "
                f"{self.future_min_distance}, got {self.future_max_distance}"
            )
        if self.init is not None:
            checks.text("init", self.init, what="None or a checkpoint path", wrong_type=ValueError)
        if self.rgbd_resolution:
            checks.divisor(
                "rgbd_resolution", self.rgbd_resolution, "render_resolution", self.render_resolution
            )
        if self.time_budget_min is not None:
            checks.number(
                "time_budget_min",
                self.time_budget_min,
                above=0,
                finite=False,
                what="None or minutes > 0",
                wrong_type=ValueError,
            )
        checks.one_of("precision", self.precision, ("fp32", "bf16"))

    def model_config(self) -> HNRConfig:
        """The :class:`HNRConfig` this run trains."""
        preset = HNRConfig.small if self.model == "small" else HNRConfig.paper
        overrides: dict[str, Any] = {
            "use_pos_embedding": self.use_pos_embedding,
            "k_neighbors": self.k_neighbors,
            "precision": self.precision,
        }
        if self.n_samples is not None:
            overrides["n_samples"] = self.n_samples
        if self.max_samples_per_ray is not None:
            overrides["max_samples_per_ray"] = self.max_samples_per_ray
        if self.densest_per_ray is not None:
            overrides["densest_per_ray"] = self.densest_per_ray
        return preset(**overrides)

    def house_seeds(self) -> list[int]:
        """Seeds of all training houses (every rank takes every ``world_size``-th one)."""
        return list(range(self.train_seed, self.train_seed + self.n_houses))


# ----------------------------------------------------------------------------- CLIP / model


def build_clip_encoder(spec: str, seed: int = 0, batch_size: int = 64) -> Any:
    """A frozen :class:`hnr_taichi.clip.ClipEncoder` for ``spec`` (see ``load_clip``)."""
    from .clip import ClipEncoder, load_clip

    return ClipEncoder(load_clip(spec, seed=seed), batch_size=batch_size)


def build_model(cfg: PretrainConfig, feature_dim: int, grid_size: int) -> HNR:
    """An HNR of ``cfg``'s preset sized for the CLIP encoder (``D``, grid side)."""
    hnr_cfg = dataclasses.replace(cfg.model_config(), feature_dim=feature_dim, grid_size=grid_size)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return HNR(hnr_cfg)


# ----------------------------------------------------------------------------- training


class _StepModule(nn.Module):
    """What DistributedDataParallel wraps: one step's renders of the future views."""

    def __init__(self, hnr: HNR, rgbd_resolution: int) -> None:
        super().__init__()
        self.hnr = hnr
        self.rgbd_resolution = rgbd_resolution

    def forward(
        self, cloud: FeatureCloud, rgb_cloud: RGBPointCloud, poses: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        prepared = self.hnr.prepare(cloud)
        out = self.hnr.render(prepared, poses)
        if not self.rgbd_resolution:
            return out.regions, out.views
        rgbd = self.hnr.render_rgbd(prepared, rgb_cloud, poses, resolution=self.rgbd_resolution)
        return out.regions, out.views, rgbd.rgb, rgbd.depth


@dataclass
class PretrainResult:
    """What :func:`pretrain` returns."""

    model: HNR
    step: int
    checkpoint: Path
    losses: dict[str, float] = field(default_factory=dict)  # last logged means
    minutes: float = 0.0
    stopped_by_budget: bool = False


def _dist_info() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _gather(obj: Any, world: int) -> list[Any]:
    if world == 1:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * world
    dist.all_gather_object(out, obj)
    return out


def _embedding_means(rank_states: list[dict[str, Any]]) -> dict[str, Any]:
    def mean(key: str, count: str) -> torch.Tensor | None:
        sums = [s[key] for s in rank_states if s[key] is not None]
        n = sum(int(s[count]) for s in rank_states)
        if not sums or n == 0:
            return None
        return torch.stack(sums).sum(0) / n

    return {
        "mean_view_embedding": mean("view_sum", "view_count"),
        "mean_region_embedding": mean("region_sum", "region_count"),
        "n_views": sum(int(s["view_count"]) for s in rank_states),
    }


def _save(
    path: Path,
    model: HNR,
    optimizer: torch.optim.Optimizer,
    step: int,
    sampler: EpisodeSampler,
    cfg: PretrainConfig,
    rank: int,
    world: int,
    init_info: dict[str, Any],
) -> None:
    """Gather every rank's state and write the checkpoint on rank 0 (collective call).
    ``init_info``: the provenance of the weights the run started from (``init``)."""
    state = {"sampler": sampler.state_dict(), "torch_rng": torch.get_rng_state()}
    states = _gather(state, world)
    if rank != 0:
        return
    model.save(
        path,
        extra={
            "pretrain_config": dataclasses.asdict(cfg),
            "clip": cfg.clip,
            "clip_sha256": clip_file_sha256(cfg.clip),
            **init_info,
        },
        optimizer=optimizer.state_dict(),
        step=step,
        world_size=world,
        rank_states=states,
        stats=_embedding_means([s["sampler"] for s in states]),
    )


def pretrain(
    cfg: PretrainConfig,
    progress: Callable[[dict[str, Any]], None] | None = None,
    encoder: Any | None = None,
) -> PretrainResult:
    """Run (or resume) HNR pre-training; see the module docstring.

    Under ``torchrun`` call it after ``torch.distributed.init_process_group`` (the command line
    does); every rank runs it. ``progress(record)`` is called on rank 0 after every step with
    ``{"step", "loss", "views_per_s", ...}``.

    Returns:
        :class:`PretrainResult` (the unwrapped model, the last step, the checkpoint path).
    """
    if not isinstance(cfg, PretrainConfig):
        raise TypeError(f"cfg: expected a PretrainConfig, got {type(cfg).__name__}")
    import torch.distributed as dist

    rank, world = _dist_info()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seeds = cfg.house_seeds()[rank::world]
    if not seeds:
        raise ValueError(
            f"n_houses: expected at least one house per rank ({world} ranks), got {cfg.n_houses}"
        )
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / CHECKPOINT_NAME
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
    if encoder is None:
        encoder = build_clip_encoder(cfg.clip, cfg.clip_seed)
    gh, gw = encoder.grid_size
    if gh != gw:
        raise ValueError(f"clip: expected a square grid, got {gh} x {gw}")
    model = build_model(cfg, encoder.embed_dim, gh)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sampler = EpisodeSampler(cfg, encoder, seeds, (cfg.seed, rank))
    torch.manual_seed(cfg.seed * 1000 + rank)  # dropout
    step = 0
    init_info, init_weights = _load_init(cfg, model.cfg)
    if resume_checkpoint(ckpt_path, cfg.resume) is not None:
        ckpt = load_checkpoint(ckpt_path, expected_model="hnr")
        saved_cfg = HNRConfig.from_dict(dict(ckpt.config))
        if saved_cfg != model.cfg:
            raise ValueError(
                f"resume: checkpoint {str(ckpt_path)!r} has another model config "
                f"({saved_cfg}) than this run ({model.cfg})"
            )
        if int(ckpt.state["world_size"]) != world:
            raise ValueError(
                f"resume: checkpoint {str(ckpt_path)!r} was written by "
                f"{ckpt.state['world_size']} processes, this run has {world}"
            )
        model.load_state_dict(ckpt.state["model"])
        optimizer.load_state_dict(ckpt.state["optimizer"])
        step = int(ckpt.state["step"])
        mine = ckpt.state["rank_states"][rank]
        sampler.load_state_dict(mine["sampler"])
        torch.set_rng_state(mine["torch_rng"])
        logger.info("resumed from %s at step %d", ckpt_path, step)
    elif init_weights is not None:
        model.load_state_dict(init_weights)
        logger.info("weights from %s", cfg.init)
    if rank == 0:
        write_run_files(
            run_dir,
            {"pretrain": dataclasses.asdict(cfg), "model": model.cfg.to_dict()},
            world_size=world,
        )
    net: nn.Module = _StepModule(model, cfg.rgbd_resolution)
    if world > 1:
        net = nn.parallel.DistributedDataParallel(net, find_unused_parameters=True)
    model.train()
    log_path = run_dir / "log.jsonl"
    if rank == 0:  # records a killed run wrote after its last checkpoint would come twice
        remove_stale_temporaries(ckpt_path)
        dropped = trim_jsonl(log_path, lambda record: int(record.get("step", 0)) <= step)
        if dropped:
            logger.info("dropped %d records of %s past step %d", dropped, log_path, step)
    # rank 0; what a killed session logged past the checkpoint is hidden, as in the JSONL
    tb = TensorBoardLog(
        run_dir / "tensorboard",
        SCHEMAS["hnr"],
        enabled=rank == 0 and cfg.tensorboard,
        purge_step=step + 1,
    )
    start_time = time.monotonic()
    window: dict[str, list[float]] = {}
    window_views = 0
    window_start = time.monotonic()
    last: dict[str, float] = {}
    stopped_by_budget = False
    while step < cfg.steps:
        batch = sampler.next_batch()
        outputs = net(batch.cloud, batch.rgb_cloud, batch.poses)
        regions, views = outputs[0], outputs[1]
        n_views = regions.shape[0]
        terms: dict[str, Any] = {
            "pred_regions": regions.reshape(n_views, -1, regions.shape[-1]),
            "target_regions": batch.target_regions,
            "region_mask": batch.region_mask,
            "pred_views": views,
            "target_views": batch.target_views,
        }
        if cfg.rgbd_resolution:
            terms.update(
                pred_rgb=outputs[2],
                target_rgb=batch.target_rgb,
                pred_depth=outputs[3],
                target_depth=batch.target_depth,
            )
        losses = model.losses(**terms)
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        window_views += n_views
        with torch.no_grad():
            cos = F.cosine_similarity(views.float(), batch.target_views, dim=-1).mean()
        for key in ("total", "region", "view", "rgb", "depth"):
            window.setdefault(key, []).append(float(losses[key].detach()))
        window.setdefault("view_cos", []).append(float(cos))
        elapsed = time.monotonic() - start_time
        over = cfg.time_budget_min is not None and elapsed > 60.0 * cfg.time_budget_min
        if world > 1:
            flag = torch.tensor([1.0 if over else 0.0])
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            over = bool(flag.item() > 0)
        if rank == 0 and progress is not None:
            progress(
                {
                    "step": step,
                    "loss": float(losses["total"].detach()),
                    "view_cos": float(cos),
                    "views_per_s": window_views
                    * world
                    / max(1e-9, time.monotonic() - window_start),
                }
            )
        if step % cfg.log_every == 0 or step == cfg.steps or over:
            now = time.monotonic()
            last = {k: float(np.mean(v)) for k, v in window.items()}
            record = {
                "step": step,
                **last,
                "views_per_s": window_views * world / max(1e-9, now - window_start),
                "steps_per_s": len(window["total"]) / max(1e-9, now - window_start),
                "n_points": batch.n_points,
                "lr": float(optimizer.param_groups[0]["lr"]),
                "elapsed_s": elapsed,
                "rank": rank,
            }
            if rank == 0:
                with open(log_path, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps(record) + "\n")
                tb.write(record)
            logger.info("step %d: %s", step, last)
            window, window_views, window_start = {}, 0, now
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or over:
            _save(ckpt_path, model, optimizer, step, sampler, cfg, rank, world, init_info)
            tb.flush()
        if over:
            stopped_by_budget = True
            logger.info("time budget of %s min reached at step %d", cfg.time_budget_min, step)
            break
    if step == 0:
        _save(ckpt_path, model, optimizer, step, sampler, cfg, rank, world, init_info)
    tb.close()
    if world > 1:
        dist.barrier()
    return PretrainResult(
        model=model,
        step=step,
        checkpoint=ckpt_path,
        losses=last,
        minutes=(time.monotonic() - start_time) / 60.0,
        stopped_by_budget=stopped_by_budget,
    )


def _load_init(
    cfg: PretrainConfig, model_cfg: HNRConfig
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Read ``cfg.init`` (if any), check that it fits this run and return its provenance for
    the checkpoints, ``{"init": path, "init_sha256": ..., "init_step": ...}``, and its model
    weights (``({}, None)`` without).

    Raises:
        ValueError: the init checkpoint has another model config, or was trained against
            another CLIP file than ``cfg.clip`` (both named).
    """
    if cfg.init is None:
        return {}, None
    ckpt = load_checkpoint(cfg.init, expected_model="hnr")
    try:
        saved = HNRConfig.from_dict(dict(ckpt.config))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"init: {cfg.init!r} has an invalid HNRConfig: {exc}") from exc
    if saved != model_cfg:
        raise ValueError(
            f"init: {cfg.init!r} has another model config ({saved}) than this run ({model_cfg})"
        )
    extra = ckpt.extra if isinstance(ckpt.extra, dict) else {}
    theirs, ours = extra.get("clip_sha256"), clip_file_sha256(cfg.clip)
    if theirs != ours:
        raise ValueError(
            f"init: {cfg.init!r} was trained against the CLIP file with SHA-256 {theirs}, "
            f"this run's clip {cfg.clip!r} has {ours}"
        )
    info = {
        "init": str(cfg.init),
        "init_sha256": file_sha256(cfg.init),
        "init_step": int(ckpt.state.get("step", 0)),
    }
    return info, ckpt.state["model"]


def clip_file_sha256(spec: str) -> str | None:
    """SHA-256 of the CLIP checkpoint file a spec names (``"synthetic"`` or a path); None for
    random weights or an open_clip tag. HNR predicts one CLIP's features: this ties the two."""
    from hnr_taichi.clip.weights import SYNTHETIC_SPECS, synthetic_clip_path

    path = synthetic_clip_path(spec) if spec in SYNTHETIC_SPECS else Path(spec)
    return file_sha256(path) if path.is_file() else None


def export_model(checkpoint: str | os.PathLike, out: str | os.PathLike, **extra: Any) -> Path:
    """Write a small inference checkpoint from a training one: the model, the step and the
    embedding statistics (no optimizer or RNG state); loadable with :meth:`HNR.load` and
    ``hnr-eval``. ``extra`` entries are added to the checkpoint's extra dict (provenance)."""
    ckpt = load_checkpoint(checkpoint, expected_model="hnr")
    model = HNR(HNRConfig.from_dict(dict(ckpt.config)))
    model.load_state_dict(ckpt.state["model"])
    info = dict(ckpt.extra) if isinstance(ckpt.extra, dict) else {}
    info.update(extra)
    info["exported_from"] = str(checkpoint)
    return model.save(
        out, extra=info, step=int(ckpt.state["step"]), stats=ckpt.state.get("stats") or {}
    )
