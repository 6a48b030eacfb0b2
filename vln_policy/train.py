"""Training of the lookahead policy (imitation with the teacher) and of the waypoint predictor.

Policy (`train_policy`, `PolicyTrainConfig`): each iteration runs ``batch_size`` training
episodes per process in lock-step with `LookaheadAgent` in training mode: at every decision
the loss is the soft target (cross-entropy of path-branch scores against the candidate
nearest the goal) or the hard target (node scores against the nearest unvisited node); the
executed action is the teacher's with probability ``p`` and a sample from the policy
otherwise (DAgger-style, as ETPNav), with ``p`` decayed linearly from ``teacher_start`` to
``teacher_end`` over ``teacher_decay_iterations``. One optimiser step per iteration (AdamW,
gradient clipping).

Determinism and exact resume: iteration ``i`` of rank ``r`` draws its episodes, its dropout
and its action samples from seeds derived from ``(seed, i, r)`` only, and the checkpoint
holds the model, the optimiser and ``i``; so ``N`` iterations in one go and ``k`` + resume +
``N - k`` give identical parameters. The three variants get the same episodes, seeds and
iterations when run with the same config (only ``variant`` differs).

Multi-process: under ``torchrun`` (``WORLD_SIZE > 1``) a gloo (CPU) or nccl process group is
set up and the iteration's rollouts run inside ``torch.nn.parallel.DistributedDataParallel``
(one forward = one iteration's episodes of this rank, so DDP averages the gradients over ranks
in the backward pass); rank 0 writes checkpoints and logs.

Fast training (``atlas``, ``controller="graph"``): the observations are read from a feature
atlas (`hnr_taichi.atlas`, built with ``hnr-atlas`` for the training houses at the training
resolution, with the ``view_depth`` store for the waypoint predictor) instead of rendered and
CLIP-encoded, and the agent is placed at the chosen node along its geodesic instead of driven
there action by action (`vln_policy.env`). Evaluation never reads the atlas and always runs the
low-level controller.

Run folder (``out``): ``config.json`` (resolved config) and ``versions.json`` (versions, git
revision, command line; both by `hnr_taichi.provenance.write_run_files`), ``log.jsonl`` (one
JSON object per iteration), the same records as TensorBoard events in ``tensorboard/`` (rank 0;
``tensorboard --logdir <out>``), ``checkpoint.pt`` (latest; atomic) and ``policy.pt`` (final
model). A run continues from ``checkpoint.pt`` when it is there (``resume=None``); ``resume=True``
requires it (a missing checkpoint is an error naming it), ``resume=False`` starts over.

Waypoint predictor (`train_waypoints`, `WaypointTrainConfig`): panoramas at random navigable
points of the train houses, targets from the occupancy grid's free distance
(`vln_policy.waypoints.free_distances` -> `waypoint_targets`), BCE loss; reports the recall of
navigable directions on held-out houses (`waypoint_recall`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnr_taichi import checks
from hnr_taichi.checkpoint import load_checkpoint
from hnr_taichi.files import atomic_write_json, remove_stale_temporaries, trim_jsonl
from hnr_taichi.provenance import resume_checkpoint, write_run_files
from hnr_taichi.runlog import SCHEMAS, TensorBoardLog
from vln_policy.agent import VARIANTS, AgentConfig, LookaheadAgent
from vln_policy.checkpoints import build_models
from vln_policy.env import CONTROLLERS, EnvConfig, VLNEnv
from vln_policy.episodes import read_episodes
from vln_policy.episodes.generator import world_for_scene
from vln_policy.model import POLICY_MODEL_NAME, PolicyConfig, PolicyModel, save_policy
from vln_policy.waypoints import (
    WaypointPredictor,
    WaypointPredictorConfig,
    save_waypoint_predictor,
    waypoint_loss,
    waypoint_recall,
    waypoint_targets,
)

__all__ = [
    "PolicyTrainConfig",
    "WaypointTrainConfig",
    "train_policy",
    "train_waypoints",
]

logger = logging.getLogger(__name__)


def _seed(*parts: int) -> int:
    """A 63-bit seed from integers (stable across runs and processes)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint64)[0]) >> 1


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Settings of `train_policy`."""

    episodes: str = "runs/vln_data/episodes/train.json.gz"  # train episode file (R2R-CE)
    houses_dir: str | None = "runs/vln_data/episodes/houses"  # house specs of the episodes
    out: str = "runs/vln_policy"  # run folder (config, log, checkpoints)
    variant: str = "single_view"  # single_view | hnr_lookahead | gt_lookahead
    target: str = "soft"  # soft (path-branch CE) or hard (nearest unvisited node)
    branch_max: bool = True  # path-branch max over candidate + lookahead scores
    clip: str = "random"  # CLIP weights spec (hnr_taichi.clip.load_clip)
    waypoints: str | None = None  # waypoint predictor checkpoint (None: occupancy-grid oracle)
    hnr: str | None = None  # HNR checkpoint (hnr_lookahead only)
    iterations: int = 100  # optimiser steps
    batch_size: int = 2  # episodes per iteration per process
    lr: float = 1e-4  # AdamW learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    grad_clip: float = 5.0  # gradient norm clip
    teacher_start: float = 1.0  # DAgger: probability of the teacher's action at iteration 0
    teacher_end: float = 0.5  # ... after teacher_decay_iterations
    teacher_decay_iterations: int = 100  # length of the linear decay
    max_decisions: int = 10  # decisions per training episode
    resolution: int = 112  # panorama side in pixels (a multiple of the CLIP grid, 7)
    seed: int = 0  # master seed
    hidden_size: int = 128  # PolicyConfig.hidden_size
    n_layers: int = 4  # PolicyConfig.n_layers
    n_heads: int = 4  # PolicyConfig.n_heads
    ffn_size: int = 256  # PolicyConfig.ffn_size
    checkpoint_every: int = 10  # iterations between checkpoints
    max_minutes: float | None = None  # wall-clock budget: checkpoint and stop when spent
    resume: bool | None = None  # from out/checkpoint.pt: True needs it, None if present, False not
    progress: bool = True  # tqdm progress bar (rank 0)
    tensorboard: bool = True  # also write the log as TensorBoard events (out/tensorboard)
    atlas: str | None = None  # feature atlas folder of the training houses (None: render live)
    controller: str = "actions"  # "actions" (low-level controller) or "graph" (placed at nodes)
    match_weight: float = 0.0  # instruction-map matching loss weight (0: off; > 0 adds the head)
    stop_distances: str = "current"  # STOP's GASA distances: the agent's node's, or "zero"
    text_similarity: bool = True  # PolicyConfig.text_similarity: node-chunk CLIP cosines

    def __post_init__(self) -> None:
        checks.one_of("controller", self.controller, CONTROLLERS)
        checks.one_of("variant", self.variant, VARIANTS)
        checks.one_of("target", self.target, ("soft", "hard"))
        for name in (
            "iterations",
            "batch_size",
            "teacher_decay_iterations",
            "max_decisions",
            "resolution",
            "hidden_size",
            "n_layers",
            "n_heads",
            "ffn_size",
            "checkpoint_every",
        ):
            v = checks.integer(name, getattr(self, name), minimum=1, wrong_type=ValueError)
            object.__setattr__(self, name, v)
        for name in ("teacher_start", "teacher_end"):
            checks.number(
                name, getattr(self, name), minimum=0, maximum=1, what="a probability in [0, 1]"
            )
        checks.number("lr", self.lr, above=0)
        if self.max_minutes is not None:
            checks.number(
                "max_minutes", self.max_minutes, above=0, finite=False, what="None or a number > 0"
            )
        if self.variant == "hnr_lookahead" and not self.hnr:
            raise ValueError("hnr: the 'hnr_lookahead' variant needs an HNR checkpoint path")

    def agent_config(self) -> AgentConfig:
        return AgentConfig(
            variant=self.variant,
            max_decisions=self.max_decisions,
            waypoint_source="predictor" if self.waypoints else "occupancy",
            branch_max=self.branch_max,
            target=self.target,
            match_weight=self.match_weight,
        )

    def policy_config(self, clip: Any) -> PolicyConfig:
        return PolicyConfig(
            hidden_size=self.hidden_size,
            n_layers=self.n_layers,
            n_heads=self.n_heads,
            ffn_size=self.ffn_size,
            text_dim=int(clip.text_width),
            view_dim=int(clip.embed_dim),
            match_head=self.match_weight > 0,
            stop_distances=self.stop_distances,
            text_similarity=self.text_similarity,
        )

    def teacher_probability(self, iteration: int) -> float:
        f = min(1.0, iteration / self.teacher_decay_iterations)
        return self.teacher_start + f * (self.teacher_end - self.teacher_start)


def epoch_picks(
    n_episodes: int, batch_size: int, iteration: int, rank: int, world_size: int, seed: int
) -> np.ndarray:
    """The episode indices rank ``rank`` trains on at ``iteration``: passes over the set.

    Each pass is a permutation of all episodes (seeded by ``seed`` and the pass number); the
    iterations walk through it in global batches of ``batch_size * world_size``, rank ``r``
    taking the ``r``-th slice, so one pass shows every episode once across the ranks. A global
    batch never straddles two passes (the last ``n_episodes % global`` episodes of a pass are
    left to the next one's shuffle). Deterministic in its arguments, so a resumed run picks
    what the uninterrupted one would have.
    """
    n_episodes = checks.integer("n_episodes", n_episodes, minimum=1)
    world_size = checks.integer("world_size", world_size, minimum=1)
    rank = checks.integer("rank", rank, minimum=0, maximum=world_size - 1)
    batch_size = checks.integer("batch_size", batch_size, minimum=1)
    iteration = checks.integer("iteration", iteration, minimum=0)
    per_rank = min(batch_size, max(n_episodes // world_size, 1))
    global_batch = per_rank * world_size
    if global_batch > n_episodes:  # fewer episodes than ranks: each rank draws its own
        rng = np.random.default_rng(_seed(seed, iteration, rank))
        return rng.choice(n_episodes, size=min(batch_size, n_episodes), replace=False)
    per_pass = n_episodes // global_batch
    epoch, k = divmod(iteration, per_pass)
    order = np.random.default_rng(_seed(seed, epoch, 7)).permutation(n_episodes)
    start = k * global_batch + rank * per_rank
    return order[start : start + per_rank]


def _run_config(config: Any, **resolved: Any) -> dict[str, Any]:
    """What ``config.json`` holds: the config, its class name and what the run resolved."""
    return {"config": dataclasses.asdict(config), "config_type": type(config).__name__, **resolved}


class _Distributed:
    """torch.distributed set-up under torchrun (world size 1 otherwise)."""

    def __init__(self) -> None:
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world_size > 1
        if self.enabled and not torch.distributed.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            torch.distributed.init_process_group(backend)

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """``module`` in DistributedDataParallel (itself on one process)."""
        if not self.enabled:
            return module
        from torch.nn.parallel import DistributedDataParallel

        return DistributedDataParallel(module)  # _Rollouts puts every parameter in the graph

    def broadcast(self, model: torch.nn.Module) -> None:
        if self.enabled:
            for t in model.state_dict().values():
                torch.distributed.broadcast(t, 0)

    def mean(self, values: list[float]) -> list[float]:
        if not self.enabled:
            return values
        t = torch.tensor(values, dtype=torch.float64)
        torch.distributed.all_reduce(t)
        return (t / self.world_size).tolist()

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()


class _Rollouts(torch.nn.Module):
    """One iteration's training episodes as one module call (what DDP wraps): ``forward``
    runs them with the agent and returns ``(results, loss_sum, n_terms)``."""

    def __init__(self, policy: PolicyModel, agent: LookaheadAgent) -> None:
        super().__init__()
        self.policy = policy
        self._agent = [agent]  # not a submodule

    def forward(
        self, envs: list[VLNEnv], teacher_probability: float, generator: torch.Generator
    ) -> tuple[list[Any], torch.Tensor, int]:
        results, loss_sum, n_terms = self._agent[0].run(
            envs, train=True, teacher_probability=teacher_probability, generator=generator
        )
        # every parameter takes part in the graph (a zero term), so the gradient buckets of
        # all ranks fill the same way whatever each rank's episodes used
        loss_sum = loss_sum + 0.0 * sum(p.sum() for p in self.policy.parameters())
        return results, loss_sum, n_terms


_SCENE_NAME = re.compile(r"house_s(\d+)_r(\d+)$")


def _atlas_house(scene: str, houses_dir: str | None, atlas_dir: str) -> Any:
    """The atlas house of an episode's scene: its spec file in ``houses_dir`` (built with
    ``hnr-atlas --houses``) or the generated house its name gives (``house_s<seed>_r<rooms>``,
    built with ``hnr-atlas --seeds``), whichever has an entry in ``atlas_dir`` (the spec file
    when neither has: the error then names that entry)."""
    from hnr_taichi.atlas import AtlasHouse

    options = []
    if houses_dir is not None and (Path(houses_dir) / f"{scene}.json").is_file():
        options.append(AtlasHouse(path=str(Path(houses_dir) / f"{scene}.json")))
    m = _SCENE_NAME.match(scene)
    if m is not None:
        options.append(AtlasHouse(seed=int(m.group(1)), n_rooms=int(m.group(2))))
    if not options:
        raise ValueError(
            f"atlas: no house spec {scene}.json in houses_dir={houses_dir!r} and {scene!r} is "
            "not a generated house name"
        )
    built = [h for h in options if (Path(atlas_dir) / h.key).is_dir()]
    return (built or options)[0]


def _save(path: Path, model: PolicyModel, optim: torch.optim.Optimizer, cfg, iteration: int):
    meta = {
        "optimizer": optim.state_dict(),
        "iteration": iteration,
        "agent": dataclasses.asdict(cfg.agent_config()),
        "clip": cfg.clip,
        "waypoints": cfg.waypoints,
        "hnr": cfg.hnr,
        "train_config": dataclasses.asdict(cfg),
    }
    return save_policy(path, model, meta)


def train_policy(
    config: PolicyTrainConfig, on_iteration: Callable[[dict[str, Any]], None] | None = None
) -> Path:
    """Imitation training of the policy (see the module docstring).

    Returns:
        The path of the final policy checkpoint (``out/policy.pt``).
    """
    cfg = config
    dist = _Distributed()
    out = Path(cfg.out)
    resume_from = resume_checkpoint(out / "checkpoint.pt", cfg.resume)  # before the slow set-up
    episodes = read_episodes(cfg.episodes)
    ep_list = list(episodes)
    if not ep_list:
        raise ValueError(f"episodes: expected a file with episodes, got none in {cfg.episodes}")
    worlds: dict[str, Any] = {}

    def world(scene: str):
        if scene not in worlds:
            worlds[scene] = world_for_scene(scene, cfg.houses_dir)
        return worlds[scene]

    atlases: dict[str, Any] = {}

    def atlas(scene: str):
        if cfg.atlas is None:
            return None
        if scene not in atlases:
            from hnr_taichi.atlas import HouseAtlas

            entry = HouseAtlas.open_recorded(
                cfg.atlas,
                _atlas_house(scene, cfg.houses_dir, cfg.atlas),
                cfg.clip,
                world=world(scene),
            )
            res = int(entry.manifest["provenance"]["settings"]["resolution"])
            if res != cfg.resolution:
                raise ValueError(
                    f"atlas: entry {str(entry.entry)!r} holds {res} px views, training runs at "
                    f"resolution={cfg.resolution} (the features must be the ones evaluation sees)"
                )
            atlases[scene] = entry
        return atlases[scene]

    models = build_models(cfg.clip, cfg.waypoints, cfg.hnr)
    torch.manual_seed(cfg.seed)
    policy = PolicyModel(cfg.policy_config(models.clip))
    models.policy = policy
    optim = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    ckpt_path = out / "checkpoint.pt"
    if resume_from is not None:
        ckpt = load_checkpoint(resume_from, expected_model=POLICY_MODEL_NAME)
        if ckpt.config != dataclasses.asdict(policy.config):
            raise ValueError(
                f"resume: {ckpt_path} holds a policy of config {ckpt.config}, expected "
                f"{dataclasses.asdict(policy.config)} (use another out folder or resume=False)"
            )
        policy.load_state_dict(ckpt.state["model"])
        optim.load_state_dict(ckpt.state["optimizer"])
        start = int(ckpt.state["iteration"])
        logger.info("resumed from %s at iteration %d", ckpt_path, start)
    dist.broadcast(policy)
    rank0 = dist.rank == 0
    if rank0:
        write_run_files(
            out, _run_config(cfg, n_train_episodes=len(ep_list)), world_size=dist.world_size
        )
    agent = LookaheadAgent(models, cfg.agent_config())
    rollouts = dist.wrap(_Rollouts(policy, agent))
    env_cfg = EnvConfig(
        resolution=cfg.resolution, render=cfg.atlas is None, controller=cfg.controller
    )
    bar = None
    if rank0 and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.iterations, initial=start, desc=f"train {cfg.variant}", unit="it")
    t_start = time.perf_counter()
    iteration = start
    log_path = out / "log.jsonl"
    if rank0:  # rows a killed run wrote after its last checkpoint would come twice
        remove_stale_temporaries(ckpt_path)
        dropped = trim_jsonl(log_path, lambda row: int(row.get("iteration", 0)) <= start)
        if dropped:
            logger.info("dropped %d rows of %s past iteration %d", dropped, log_path, start)
    tb = TensorBoardLog(
        out / "tensorboard",
        SCHEMAS["policy"],
        enabled=rank0 and cfg.tensorboard,
        purge_step=start + 1,  # what a killed run logged past the checkpoint is hidden
    )
    while iteration < cfg.iterations:
        t0 = time.perf_counter()
        picks = epoch_picks(
            len(ep_list), cfg.batch_size, iteration, dist.rank, dist.world_size, cfg.seed
        )
        envs = []
        for k in picks.tolist():
            ep = ep_list[k]
            entry = atlas(ep.scene_id)  # a missing or stale atlas entry stops the run
            try:
                envs.append(VLNEnv(world(ep.scene_id), ep, env_cfg, atlas=entry))
            except ValueError as exc:
                logger.warning("skipping training episode %s: %s", ep.episode_id, exc)
        torch.manual_seed(_seed(cfg.seed, iteration, dist.rank, 1))
        gen = torch.Generator().manual_seed(_seed(cfg.seed, iteration, dist.rank, 2))
        policy.train()
        p_teacher = cfg.teacher_probability(iteration)
        optim.zero_grad(set_to_none=True)
        if not envs:
            raise RuntimeError(
                f"iteration {iteration}: none of the picked training episodes can run (see the "
                "warnings above)"
            )
        results, loss_sum, n_terms = rollouts(envs, p_teacher, gen)
        # the mean over this rank's decisions; DDP averages the gradients over ranks
        loss = loss_sum / max(n_terms, 1)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip))
        optim.step()
        iteration += 1
        valid = [r.metrics for r in results if hasattr(r.metrics, "sr")]
        sr = float(np.mean([m.sr for m in valid])) if valid else 0.0
        spl = float(np.mean([m.spl for m in valid])) if valid else 0.0
        seconds = time.perf_counter() - t0
        n_decisions = sum(len(r.steps) for r in results)
        loss_v, sr, spl, eps_s, dec_s = dist.mean(
            [float(loss.detach()), sr, spl, len(results) / seconds, n_decisions / seconds]
        )
        row = {
            "iteration": iteration,
            "loss": loss_v,
            "teacher_probability": p_teacher,
            "train_sr": sr,
            "train_spl": spl,
            "grad_norm": grad_norm,
            "match_loss": float(np.mean(agent.match_losses)) if agent.match_losses else None,
            "lr": float(optim.param_groups[0]["lr"]),
            "episodes_per_s": eps_s * dist.world_size,
            "decisions_per_s": dec_s * dist.world_size,
            "seconds": seconds,
        }
        if rank0:
            with log_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            tb.write(row)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss_v:.3f}", sr=f"{sr:.2f}")
        if on_iteration is not None:
            on_iteration(row)
        out_of_time = (
            cfg.max_minutes is not None
            and (time.perf_counter() - t_start) / 60.0 >= cfg.max_minutes
        )
        if rank0 and (iteration % cfg.checkpoint_every == 0 or iteration == cfg.iterations):
            _save(ckpt_path, policy, optim, cfg, iteration)
            tb.flush()
        if out_of_time:
            if rank0:
                _save(ckpt_path, policy, optim, cfg, iteration)
            logger.warning(
                "max_minutes=%s spent after iteration %d of %d: checkpointed; run again to resume",
                cfg.max_minutes,
                iteration,
                cfg.iterations,
            )
            break
    if bar is not None:
        bar.close()
    tb.close()
    final = out / "policy.pt"
    if rank0:
        _save(final, policy, optim, cfg, iteration)
    dist.barrier()
    return final


# ----------------------------------------------------------------------------- waypoints


@dataclass(frozen=True)
class WaypointTrainConfig:
    """Settings of `train_waypoints`."""

    out: str = "runs/waypoints"  # run folder
    train_scenes: tuple[str, ...] = tuple(f"house_s{s}_r6" for s in range(100, 108))  # train houses
    train_houses_dir: str | None = None  # specs of the train houses (None: regenerate by seed)
    val_scenes: tuple[str, ...] = tuple(f"house_s{s}_r6" for s in range(1000, 1004))  # eval houses
    val_houses_dir: str | None = "assets/episodes/houses"  # specs of the held-out houses
    samples_per_house: int = 120  # training panoramas per train house
    val_samples_per_house: int = 40  # evaluation panoramas per held-out house
    resolution: int = 112  # depth view side (as the agent's panoramas)
    epochs: int = 15  # passes over the training panoramas
    batch_size: int = 16  # panoramas per optimiser step
    lr: float = 1e-3  # AdamW learning rate
    seed: int = 0  # seed of the points, headings and initialisation
    threshold: float = 0.3  # NMS threshold used for the recall
    max_minutes: float | None = None  # stop training when spent (the model is still saved)
    progress: bool = True  # tqdm progress bars
    tensorboard: bool = True  # also write the log as TensorBoard events (out/tensorboard)

    def __post_init__(self) -> None:
        for name in (
            "samples_per_house",
            "val_samples_per_house",
            "resolution",
            "epochs",
            "batch_size",
        ):
            v = checks.integer(name, getattr(self, name), minimum=1, wrong_type=ValueError)
            object.__setattr__(self, name, v)
        if not self.train_scenes:
            raise ValueError("train_scenes: expected at least one house, got none")
        object.__setattr__(self, "train_scenes", tuple(self.train_scenes))
        object.__setattr__(self, "val_scenes", tuple(self.val_scenes))


def _waypoint_data(scenes, houses_dir, n_per, resolution, seed, progress, desc):
    from vln_policy.waypoints import free_distances

    depths, frees = [], []
    it = scenes
    if progress:
        from tqdm import tqdm

        it = tqdm(scenes, desc=desc, unit="house")
    for h, scene in enumerate(it):
        world = world_for_scene(scene, houses_dir)
        rng = np.random.default_rng(_seed(seed, h))
        pts = world.sample_navigable_point(rng, n_per)
        heads = rng.uniform(-math.pi, math.pi, n_per)
        frees.append(free_distances(world, pts, heads))
        for p, hd in zip(pts, heads, strict=True):
            r = world.render_panorama(p, float(hd), resolution=resolution, ids=False)
            depths.append(torch.from_numpy(r.depth).half())
    return torch.stack(depths), torch.from_numpy(np.concatenate(frees))


def evaluate_waypoints(
    model: WaypointPredictor, depth: torch.Tensor, free: torch.Tensor, threshold: float = 0.3
) -> dict[str, float]:
    """Recall of navigable directions (targets from ``free`` ``[n, 120]``) and mean
    candidates per panorama of ``model`` on depth ``[n, 12, H, W]``."""
    model.eval()
    targets = waypoint_targets(free)
    preds = []
    with torch.no_grad():
        for s in range(0, len(depth), 32):
            preds.append(model.predict(depth[s : s + 32].float(), threshold=threshold))
    angles = torch.cat([p.angles for p in preds])
    mask = torch.cat([p.mask for p in preds])
    rec = waypoint_recall(angles, mask, targets.angles, targets.mask)
    return {
        "recall": rec.recall,
        "n_hit": rec.n_hit,
        "n_total": rec.n_total,
        "candidates_per_panorama": float(mask.float().sum(1).mean()),
    }


def train_waypoints(config: WaypointTrainConfig) -> tuple[Path, dict[str, float]]:
    """Train a `WaypointPredictor` on the world's depth with occupancy-grid targets.

    Returns:
        ``(checkpoint path out/waypoints.pt, held-out metrics)``; the metrics are also written
        to ``out/metrics.json``.
    """
    cfg = config
    out = Path(cfg.out)
    write_run_files(out, _run_config(cfg))
    t0 = time.perf_counter()
    d_tr, f_tr = _waypoint_data(
        cfg.train_scenes,
        cfg.train_houses_dir,
        cfg.samples_per_house,
        cfg.resolution,
        cfg.seed,
        cfg.progress,
        "train panoramas",
    )
    d_va, f_va = _waypoint_data(
        cfg.val_scenes,
        cfg.val_houses_dir,
        cfg.val_samples_per_house,
        cfg.resolution,
        cfg.seed + 1,
        cfg.progress,
        "held-out panoramas",
    )
    t_data = time.perf_counter() - t0
    heat_tr = waypoint_targets(f_tr).heatmap
    torch.manual_seed(cfg.seed)
    model = WaypointPredictor(WaypointPredictorConfig())
    optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    log = (out / "log.jsonl").open("a")
    # a new run in the same folder starts over: earlier events are hidden (purge from epoch 1)
    tb = TensorBoardLog(
        out / "tensorboard", SCHEMAS["waypoints"], enabled=cfg.tensorboard, purge_step=1
    )
    t1 = time.perf_counter()
    n = len(d_tr)
    steps = 0
    for epoch in range(cfg.epochs):
        model.train()
        order = torch.randperm(n, generator=gen)
        total = 0.0
        t_epoch = time.perf_counter()
        for s in range(0, n, cfg.batch_size):
            idx = order[s : s + cfg.batch_size]
            depth = d_tr[idx].float()
            heat = heat_tr[idx]
            if torch.rand((), generator=gen) < 0.5:  # mirror augmentation: flip the panorama
                depth = depth.flip(-1)
                depth = torch.cat([depth[:, :1], depth[:, 1:].flip(1)], dim=1)
                heat = torch.cat([heat[:, :1], heat[:, 1:].flip(1)], dim=1)
            loss = waypoint_loss(model(depth), heat)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            total += float(loss.detach()) * len(idx)
            steps += 1
        samples_per_s = n / max(1e-9, time.perf_counter() - t_epoch)
        val = evaluate_waypoints(model, d_va, f_va, cfg.threshold)
        row = {
            "epoch": epoch + 1,
            "loss": total / n,
            "lr": float(optim.param_groups[0]["lr"]),
            "samples_per_s": samples_per_s,
            **{f"val_{k}": v for k, v in val.items()},
        }
        log.write(json.dumps(row) + "\n")
        log.flush()
        tb.write(row)
        tb.flush()
        logger.info("waypoints epoch %d: %s", epoch + 1, row)
        if cfg.max_minutes is not None and (time.perf_counter() - t1) / 60 >= cfg.max_minutes:
            logger.warning("max_minutes spent after epoch %d of %d", epoch + 1, cfg.epochs)
            break
    log.close()
    tb.close()
    metrics = evaluate_waypoints(model, d_va, f_va, cfg.threshold)
    metrics.update(
        {
            "train_panoramas": n,
            "heldout_panoramas": len(d_va),
            "epochs_done": epoch + 1,
            "optimizer_steps": steps,
            "data_seconds": t_data,
            "train_seconds": time.perf_counter() - t1,
        }
    )
    path = save_waypoint_predictor(out / "waypoints.pt", model, {"metrics": metrics})
    atomic_write_json(out / "metrics.json", metrics, indent=2)
    return path, metrics
