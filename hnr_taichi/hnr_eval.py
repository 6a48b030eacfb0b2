"""The HNR evaluation behind ``hnr-eval``: how well HNR predicts the CLIP embeddings of unseen
future views, per distance bin, with its baselines and ablations.

Holds :class:`EvalConfig` (the settings, from which ``hnr-eval``'s options are generated),
:func:`evaluate` (held-out houses, random observation walks, future views in the distance
bins :data:`BIN_NAMES`, view and region cosine similarities of HNR, the ``mean_embedding`` and
``nearest_view`` baselines, the no-positional-embedding model, the K ablation and other
checkpoints on the same views, ``compare``), :func:`paired_differences` (a model minus another
on the same future views, intervals from a bootstrap over episodes),
:func:`adapt_k` (K' < K nearest features at inference, through
:meth:`hnr_taichi.model.HNR.with_k_neighbors`) and :func:`plot_png` (the figure). The command
line is :mod:`hnr_taichi.cli.eval_hnr`; its docstring describes the protocol.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks, geometry
from hnr_taichi.assets import DEFAULT_HNR_FILE, recorded_asset
from hnr_taichi.checkpoint import load_checkpoint
from hnr_taichi.model import HNR, HNRConfig
from hnr_taichi.provenance import git_revision, read_versions

__all__ = [
    "BIN_EDGES",
    "BIN_NAMES",
    "EvalConfig",
    "adapt_k",
    "evaluate",
    "paired_differences",
    "plot_png",
]

logger = logging.getLogger(__name__)

BIN_EDGES = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, math.inf)
BIN_NAMES = ("0-1", "1-2", "2-3", "3-4", "4-5", "5+")
_FAR_MAX = 6.5  # farthest sampled candidate, metres (the "5+" bin is 5 .. 6.5 m)
_MIN_DIST = 0.25  # nearest sampled candidate, metres


@dataclass(frozen=True)
class EvalConfig:
    """Settings of ``hnr-eval``."""

    checkpoint: str = f"assets/{DEFAULT_HNR_FILE}"  # HNR checkpoint (hnr_taichi.save_checkpoint)
    no_pos_checkpoint: str | None = None  # a model trained with use_pos_embedding=False
    k_checkpoints: tuple[str, ...] = ()  # "K=PATH" models trained with other K (e.g. 6=...)
    k_values: tuple[int, ...] = (1, 2, 4, 6)  # K nearest features at inference (ablation)
    # "NAME=PATH" other HNR checkpoints rendered on the same future views, each with its
    # paired difference to checkpoint (bootstrap over episodes) in "comparisons"
    compare: tuple[str, ...] = ()
    n_bootstrap: int = 2000  # resamples of the comparisons' intervals
    clip: str | None = None  # CLIP weights (None: the spec recorded in the checkpoint)
    clip_seed: int = 0  # seed of random CLIP weights (clip == "random" only)
    eval_seed: int = 5000  # first held-out house seed
    n_houses: int = 3  # held-out houses
    n_rooms: int = 4  # rooms per held-out house
    episodes_per_house: int = 4  # agent start points per house
    observe_steps: int = 3  # panoramas observed (a random walk) before predicting
    per_bin: int = 2  # future views per distance bin and episode
    n_regions: int = 8  # regions (grid-cell crops) per future view for region similarity
    render_resolution: int = 224  # side of the rendered views
    min_move: float = 1.0  # shortest step of the observation walk, metres
    max_move: float = 3.0  # longest step of the observation walk, metres
    seed: int = 0  # seed of starts, walks, candidates and headings
    # a future view's grid cell counts as observed when its true surface point lies within
    # this distance of an observed feature (the coverage split of the view cosine)
    coverage_radius: float = 0.5
    out: str = "runs/hnr_eval"  # output folder (eval.json, eval.png, config)
    threads: int = 0  # torch threads (0: leave torch's default)

    def __post_init__(self) -> None:
        checks.text("checkpoint", self.checkpoint, what="a path", wrong_type=ValueError)
        for name, minimum in (
            ("n_houses", 1),
            ("n_rooms", 1),
            ("episodes_per_house", 1),
            ("observe_steps", 1),
            ("per_bin", 1),
            ("n_regions", 1),
            ("render_resolution", 8),
            ("eval_seed", 0),
            ("seed", 0),
            ("threads", 0),
            ("n_bootstrap", 100),
        ):
            value = checks.integer(
                name, getattr(self, name), minimum=minimum, wrong_type=ValueError
            )
            object.__setattr__(self, name, value)
        for k in self.k_values:
            checks.integer("k_values", k, minimum=1, maximum=64, wrong_type=ValueError)
        for item in self.k_checkpoints:
            _parse_k_checkpoint(item)
        names = [_parse_compare(item)[0] for item in self.compare]
        if len(set(names)) != len(names):
            raise ValueError(f"compare: expected distinct names, got {names}")
        radius = checks.number(
            "coverage_radius", self.coverage_radius, above=0.0, wrong_type=ValueError
        )
        object.__setattr__(self, "coverage_radius", radius)
        if not 0 < self.min_move < self.max_move:
            raise ValueError(
                f"max_move: expected 0 < min_move < max_move, got {self.min_move}, {self.max_move}"
            )


def _parse_k_checkpoint(item: str) -> tuple[int, str]:
    k, sep, path = str(item).partition("=")
    if not sep or not k.strip().isdigit() or not path:
        raise ValueError(f"k_checkpoints: expected 'K=PATH' entries, got {item!r}")
    return int(k), path


_RESERVED = ("hnr", "mean_embedding", "nearest_view", "no_pos_embedding", "count")


def _parse_compare(item: str) -> tuple[str, str]:
    name, sep, path = str(item).partition("=")
    name = name.strip()
    if not sep or not path or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(
            f"compare: expected 'NAME=PATH' entries (NAME: letters, digits, _ or -), got {item!r}"
        )
    if name in _RESERVED or (name[0] == "k" and name[1:].isdigit()):
        raise ValueError(
            f"compare: the name {name!r} is taken by a row of the report, pick another"
        )
    return name, path


# ----------------------------------------------------------------------------- models


def adapt_k(model: HNR, k: int) -> HNR:
    """A copy of ``model`` that uses only the ``k <= K`` nearest features.

    The slots ``k + 1 .. K`` of the trained model are treated as missing neighbours: their
    contribution to the first layer (the learned "missing" embedding through their weight
    columns) is folded into the bias, so the copy computes exactly what the trained model
    computes when only ``k`` features lie within the radius. The same as
    :meth:`HNR.with_k_neighbors`.
    """
    return model.with_k_neighbors(k)


def _load_model(path: str) -> tuple[HNR, Any]:
    """An HNR checkpoint by path; an ``assets/...`` path (the default) is found inside
    `assets_dir` when it is not there from the working folder, as navigation finds it."""
    ckpt = load_checkpoint(recorded_asset(path), expected_model="hnr")
    cfg = HNRConfig.from_dict(dict(ckpt.config))
    model = HNR(cfg)
    model.load_state_dict(ckpt.state["model"])
    return model.eval(), ckpt


# ----------------------------------------------------------------------------- sampling


def _walk(world: Any, rng: np.random.Generator, cfg: EvalConfig) -> list[np.ndarray]:
    """A random walk of ``observe_steps`` navigable points (straight navigable moves)."""
    occ = world.occupancy
    path = [world.sample_navigable_point(rng)[0]]
    for _ in range(cfg.observe_steps - 1):
        for _ in range(100):
            r = rng.uniform(cfg.min_move, cfg.max_move)
            a = rng.uniform(0, 2 * math.pi)
            q = path[-1] + np.array([r * math.cos(a), r * math.sin(a), 0.0])
            if bool(world.is_navigable(q[None])[0]) and occ.segment_navigable(path[-1], q):
                path.append(q)
                break
    return path


def _candidates(
    world: Any, agent: np.ndarray, rng: np.random.Generator, cfg: EvalConfig
) -> list[tuple[np.ndarray, float, int]]:
    """Future-view locations: ``per_bin`` reachable navigable points per distance bin."""
    out = []
    for b in range(len(BIN_NAMES)):
        lo = max(BIN_EDGES[b], _MIN_DIST)
        hi = min(BIN_EDGES[b + 1], _FAR_MAX)
        found = 0
        for _ in range(300):
            if found >= cfg.per_bin:
                break
            r = math.sqrt(rng.uniform(lo * lo, hi * hi))
            a = rng.uniform(0, 2 * math.pi)
            q = agent + np.array([r * math.cos(a), r * math.sin(a), 0.0])
            lo_b, hi_b = world.mesh.bounds[0], world.mesh.bounds[1]
            if (q[:2] < lo_b[:2]).any() or (q[:2] > hi_b[:2]).any():
                continue
            if not bool(world.is_navigable(q[None])[0]):
                continue
            if not math.isfinite(world.geodesic_distance(agent, q)):
                continue
            out.append((q, float(rng.uniform(0, 2 * math.pi)), b))
            found += 1
    return out


# ----------------------------------------------------------------------------- evaluation


def _cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.cosine_similarity(a.float(), b.float(), dim=-1, eps=1e-8)


COVERAGE_GROUPS = ("low", "mid", "high")
#: observed fraction of a future view's cells: [lo, hi) per group (high includes 1)
COVERAGE_EDGES = {"low": (0.0, 1 / 3), "mid": (1 / 3, 2 / 3), "high": (2 / 3, 1.0)}


def coverage_group(fraction: float) -> str:
    """The group of :data:`COVERAGE_EDGES` an observed fraction in [0, 1] falls in (``"low"``
    < 1/3, ``"mid"`` < 2/3, else ``"high"``)."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction: expected a value in [0, 1], got {fraction}")
    return next((g for g in COVERAGE_GROUPS if fraction < COVERAGE_EDGES[g][1]), "high")


def observed_cells(
    cloud: Any, depth: torch.Tensor, poses: torch.Tensor, grid: tuple[int, int], radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per view and ``grid`` cell ``[n, gh * gw]``: ``(observed, valid)``. ``valid``: the cell
    has a true surface (depth > 0); ``observed``: valid, and its surface point (the cell's
    median depth, lifted as the cloud's features are) lies within ``radius`` of a feature of
    ``cloud``.

    ``depth [n, H, W]`` is the views' true z-depth, ``poses [n, 4, 4]`` their camera-to-world.
    """
    from hnr_taichi.feature_cloud import lift_features
    from hnr_taichi.ops import build_hash_grid, radius_knn

    n = depth.shape[0]
    gh, gw = grid
    small = depth.float()
    if tuple(small.shape[1:]) != (gh, gw):
        small = geometry.downsize_depth(small, gh, gw)
    valid = (small > 0).reshape(n, gh * gw)
    if len(cloud) == 0:
        return torch.zeros_like(valid), valid
    dummy = torch.zeros(n, gh, gw, 1)
    cells = lift_features(dummy, small, poses.float(), keep_invalid=True)
    pts = cloud.positions.detach().float().contiguous()
    nb = radius_knn(build_hash_grid(pts, radius), cells.positions.float(), 1, radius)
    return (nb.counts > 0).reshape(n, gh * gw) & valid, valid


def observed_fraction(
    cloud: Any, depth: torch.Tensor, poses: torch.Tensor, grid: tuple[int, int], radius: float
) -> torch.Tensor:
    """Per future view ``[n]``: the fraction of its ``grid`` cells with a true surface (depth >
    0) whose surface point (the cell's median depth, lifted as the cloud's features are) lies
    within ``radius`` of a feature of ``cloud`` (:func:`observed_cells`); 0 for a view with no
    surface in range.

    ``depth [n, H, W]`` is the views' true z-depth, ``poses [n, 4, 4]`` their camera-to-world.
    How much of a future view the observations reach: what HNR can render from them rather
    than infer from its prior.
    """
    near, valid = observed_cells(cloud, depth, poses, grid, radius)
    return near.sum(1).float() / valid.sum(1).clamp(min=1).float()


class _Acc:
    """Per-bin lists of cosine similarities for several methods."""

    def __init__(self) -> None:
        self.values: dict[str, list[list[float]]] = {}

    def add(self, method: str, b: int, values: torch.Tensor) -> None:
        lists = self.values.setdefault(method, [[] for _ in BIN_NAMES])
        lists[b].extend(float(v) for v in values.reshape(-1))

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for method, lists in self.values.items():
            out[method] = [float(np.mean(v)) if v else None for v in lists]
            out[method + "_std"] = [float(np.std(v)) if v else None for v in lists]
        any_lists = next(iter(self.values.values()), [[] for _ in BIN_NAMES])
        out["count"] = [len(v) for v in any_lists]
        return out


def evaluate(cfg: EvalConfig, encoder: Any | None = None) -> dict[str, Any]:
    """Run the evaluation; returns the JSON-ready result (also written by :func:`main`)."""
    from hnr_taichi.clip import grid_cell_boxes
    from hnr_taichi.feature_cloud import FeatureCloud, lift_features
    from hnr_taichi.pretrain import build_clip_encoder
    from hnr_taichi.world import World

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    # every file is loaded once: a checkpoint named twice (say --k-checkpoints 6=X and
    # --compare k6=X) is one model under two names, rendered once per episode below
    loaded: dict[Path, tuple[HNR, Any]] = {}

    def load(path: str) -> tuple[HNR, Any]:
        key = Path(recorded_asset(path)).resolve()
        if key not in loaded:
            loaded[key] = _load_model(path)
        return loaded[key]

    model, ckpt = load(cfg.checkpoint)
    extra = ckpt.extra if isinstance(ckpt.extra, dict) else {}
    train_cfg = extra.get("pretrain_config") or {}
    if train_cfg:
        lo = int(train_cfg["train_seed"])
        train = set(range(lo, lo + int(train_cfg["n_houses"])))
        held = set(range(cfg.eval_seed, cfg.eval_seed + cfg.n_houses))
        if train & held:
            raise ValueError(
                f"eval_seed: held-out seeds [{cfg.eval_seed}, {cfg.eval_seed + cfg.n_houses}) "
                f"overlap the checkpoint's training seeds [{lo}, {lo + len(train)})"
            )
    clip_spec = cfg.clip or recorded_asset(extra.get("clip")) or "synthetic"
    if encoder is None:
        encoder = build_clip_encoder(clip_spec, cfg.clip_seed)
    if encoder.embed_dim != model.cfg.feature_dim:
        raise ValueError(
            f"clip: {clip_spec!r} has D = {encoder.embed_dim}, the checkpoint's model "
            f"D = {model.cfg.feature_dim}"
        )
    if tuple(encoder.grid_size) != (model.cfg.grid_size, model.cfg.grid_size):
        gh, gw = encoder.grid_size
        raise ValueError(
            f"clip: {clip_spec!r} has a {gh} x {gw} grid of region features, the checkpoint's "
            f"model predicts {model.cfg.grid_size} x {model.cfg.grid_size} regions per view"
        )
    stats = ckpt.state.get("stats") or {}
    mean_view = stats.get("mean_view_embedding")
    mean_region = stats.get("mean_region_embedding")

    variants: dict[str, HNR] = {"hnr": model}
    k_models: dict[int, HNR | None] = {}
    k_extra = dict(_parse_k_checkpoint(item) for item in cfg.k_checkpoints)
    for k in cfg.k_values:
        if k in k_extra:
            k_models[k] = load(k_extra[k])[0]
        elif k <= model.cfg.k_neighbors:
            k_models[k] = adapt_k(model, k)
        else:
            k_models[k] = None
    for k, m in k_models.items():
        if m is not None and m is not model:
            variants[f"k{k}"] = m
    if cfg.no_pos_checkpoint:
        variants["no_pos_embedding"] = load(cfg.no_pos_checkpoint)[0]
    compared: list[str] = []  # models paired with "hnr" in "comparisons"
    if cfg.no_pos_checkpoint:
        compared.append("no_pos_embedding")
    for item in cfg.compare:
        name, path = _parse_compare(item)
        other, other_ckpt = load(path)
        other_extra = other_ckpt.extra if isinstance(other_ckpt.extra, dict) else {}
        if other_extra.get("clip_sha256") != extra.get("clip_sha256"):
            raise ValueError(
                f"compare: {path!r} predicts the CLIP with SHA-256 "
                f"{other_extra.get('clip_sha256')}, checkpoint {cfg.checkpoint!r} the one with "
                f"{extra.get('clip_sha256')}"
            )
        variants[name] = other
        compared.append(name)

    rng = np.random.default_rng([cfg.seed, 31])
    res = cfg.render_resolution
    gh, gw = encoder.grid_size
    boxes_all = grid_cell_boxes(res, res, gh, gw)
    view_acc, region_acc = _Acc(), _Acc()
    # coverage: each future view's observed fraction, and the view cosines split by it
    cover_acc, cover_view_acc = _Acc(), _Acc()
    n_views_total = 0
    per_view: list[dict[str, Any]] = []  # every future view: episode, bin, coverage, cosines
    t0 = time.monotonic()
    for h in range(cfg.n_houses):
        world = World.from_seed(cfg.eval_seed + h, cfg.n_rooms)
        for e in range(cfg.episodes_per_house):
            path = _walk(world, rng, cfg)
            cloud = FeatureCloud.empty(encoder.embed_dim)
            obs_pos, obs_yaw, obs_emb, obs_rgb = [], [], [], []
            for t, p in enumerate(path):
                heading = float(rng.uniform(0, 2 * math.pi))
                pano = world.render_panorama(p, heading, resolution=res, ids=False)
                feats = encoder.encode_views(torch.from_numpy(pano.rgb))
                poses = geometry.panorama_poses(
                    torch.as_tensor(p, dtype=torch.float64), torch.tensor(heading)
                ).float()
                depth = torch.from_numpy(pano.depth)
                if res % gh == 0:
                    depth = geometry.downsize_depth(depth, gh, gw)
                cloud.append(lift_features(feats.grid, depth, poses, step=t))
                obs_pos.append(poses[:, :3, 3])
                obs_yaw.append(geometry.panorama_yaws(torch.tensor(heading)).float())
                obs_emb.append(feats.embedding)
                obs_rgb.append(torch.from_numpy(pano.rgb))
            agent = path[-1]
            cands = _candidates(world, agent, rng, cfg)
            if not cands:
                continue
            pos = np.stack([c[0] for c in cands])
            yaws = np.array([c[1] for c in cands])
            bins = [c[2] for c in cands]
            real = world.render_views(pos, yaws, resolution=res, ids=False)
            rgb = torch.from_numpy(real.rgb)
            target = encoder.image_embeddings(rgb)
            cam = pos.copy()
            cam[:, 2] += geometry.CAMERA_HEIGHT
            fposes = geometry.camera_to_world(torch.from_numpy(cam), torch.from_numpy(yaws))
            fposes = fposes.float()
            n = len(cands)
            n_cells = gh * gw
            k = min(cfg.n_regions, n_cells)
            cells = torch.from_numpy(
                np.stack([rng.choice(n_cells, size=k, replace=False) for _ in range(n)])
            )
            vidx = torch.arange(n).repeat_interleave(k)
            crops = encoder.crop_embeddings(rgb, boxes_all[cells.reshape(-1)], vidx)
            crops = crops.reshape(n, k, -1)
            # nearest observed view: nearest camera, then the closest heading of its 12 views
            all_pos = torch.cat(obs_pos)  # [n_obs * 12, 3]
            all_yaw = torch.cat(obs_yaw)
            all_emb = torch.cat(obs_emb)
            all_rgb = torch.cat(obs_rgb)
            fp = torch.from_numpy(cam).float()
            dpos = torch.cdist(fp, all_pos)  # [n, n_obs * 12]
            dyaw = torch.atan2(
                torch.sin(all_yaw[None] - torch.from_numpy(yaws).float()[:, None]),
                torch.cos(all_yaw[None] - torch.from_numpy(yaws).float()[:, None]),
            ).abs()
            nearest = torch.argmin(dpos.round(decimals=3) * 100.0 + dyaw, dim=1)
            near_crops = encoder.crop_embeddings(
                all_rgb, boxes_all[cells.reshape(-1)], nearest.repeat_interleave(k)
            ).reshape(n, k, -1)
            with torch.no_grad():
                renders: dict[int, Any] = {}  # by model: one render per distinct model
                for m in variants.values():
                    if id(m) not in renders:
                        renders[id(m)] = m.render(m.prepare(cloud), fposes)
                preds = {name: renders[id(m)] for name, m in variants.items()}
            observed = observed_fraction(
                cloud, torch.from_numpy(real.depth), fposes, (gh, gw), cfg.coverage_radius
            )
            for i, b in enumerate(bins):
                near_cos = _cos(all_emb[nearest[i]], target[i])
                cover_acc.add("observed_fraction", b, observed[i : i + 1])
                group = coverage_group(float(observed[i]))
                cover_view_acc.add(f"hnr {group}", b, _cos(preds["hnr"].views[i], target[i]))
                for name in compared:
                    cover_view_acc.add(f"{name} {group}", b, _cos(preds[name].views[i], target[i]))
                cover_view_acc.add(f"nearest_view {group}", b, near_cos)
                view_acc.add("nearest_view", b, near_cos)
                region_acc.add("nearest_view", b, _cos(near_crops[i], crops[i]))
                if mean_view is not None:
                    view_acc.add("mean_embedding", b, _cos(mean_view, target[i]))
                if mean_region is not None:
                    region_acc.add("mean_embedding", b, _cos(mean_region[None], crops[i]))
                record: dict[str, Any] = {
                    "house": cfg.eval_seed + h,
                    "episode": h * cfg.episodes_per_house + e,
                    "bin": b,
                    "distance_m": float(np.linalg.norm(pos[i, :2] - agent[:2])),
                    "observed_fraction": float(observed[i]),
                    "view": {"nearest_view": float(near_cos)},
                    "region": {},
                }
                for name, out in preds.items():
                    cv = _cos(out.views[i], target[i])
                    view_acc.add(name, b, cv)
                    reg = out.regions[i].reshape(n_cells, -1)[cells[i]]
                    cr = _cos(reg, crops[i])
                    region_acc.add(name, b, cr)
                    record["view"][name] = float(cv)
                    record["region"][name] = float(cr.mean())
                per_view.append(record)
            n_views_total += n
        logger.info("house %d done: %d future views so far", cfg.eval_seed + h, n_views_total)
    view = view_acc.summary()
    region = region_acc.summary()
    fraction = cover_acc.summary()
    by_group = cover_view_acc.summary()
    by_group.pop("count", None)
    for group in COVERAGE_GROUPS:  # every group listed, empty ones as None
        for method in ("hnr", "nearest_view", *compared):
            for key in (f"{method} {group}", f"{method} {group}_std"):
                by_group.setdefault(key, [None] * len(BIN_NAMES))
        lists = cover_view_acc.values.get(f"hnr {group}", [[] for _ in BIN_NAMES])
        by_group[f"count {group}"] = [len(v) for v in lists]
    k_table = {
        str(k): (view.get("hnr" if m is model else f"k{k}") if m is not None else None)
        for k, m in k_models.items()
    }
    k_region = {
        str(k): (region.get("hnr" if m is model else f"k{k}") if m is not None else None)
        for k, m in k_models.items()
    }
    return {
        "bins": list(BIN_NAMES),
        "bin_edges_m": [e if math.isfinite(e) else None for e in BIN_EDGES],
        "view": view,
        "region": region,
        "ablations": {
            "no_pos_embedding": {
                "view": view.get("no_pos_embedding"),
                "region": region.get("no_pos_embedding"),
            }
            if cfg.no_pos_checkpoint
            else None,
            "k_view": k_table,
            "k_region": k_region,
            "model_k": model.cfg.k_neighbors,
        },
        "coverage": {
            "radius_m": cfg.coverage_radius,
            "groups": {g: list(COVERAGE_EDGES[g]) for g in COVERAGE_GROUPS},
            "observed_fraction": fraction.get("observed_fraction"),
            "view": by_group,
        },
        "comparisons": {
            name: paired_differences(per_view, name, "hnr", cfg.n_bootstrap) for name in compared
        },
        "per_view": per_view,
        "n_future_views": n_views_total,
        "checkpoint": str(cfg.checkpoint),
        "clip": clip_spec,
        "houses": list(range(cfg.eval_seed, cfg.eval_seed + cfg.n_houses)),
        "config": dataclasses.asdict(cfg),
        "seconds": time.monotonic() - t0,
        "versions": read_versions(),
        "git_revision": git_revision(),
    }


def paired_differences(
    per_view: Sequence[Mapping[str, Any]],
    method: str,
    baseline: str,
    n_bootstrap: int = 2000,
    confidence: float = 0.95,
) -> dict[str, Any]:
    """``method`` minus ``baseline`` on the same future views, per distance bin: the mean
    difference of the view and region cosines and a percentile bootstrap interval that
    resamples episodes (the views of an episode share its observations: the independent unit
    is the episode), ``sum_e S_e / sum_e n_e`` over the drawn episodes (scipy.stats.bootstrap,
    paired); also the view difference per coverage group.

    ``per_view``: the records of :func:`evaluate`'s ``"per_view"`` (``episode``, ``bin``,
    ``observed_fraction``, ``view`` and ``region`` dicts of cosines by method).
    """
    from scipy.stats import bootstrap

    for name in (method, baseline):
        if per_view and name not in per_view[0]["view"]:
            raise ValueError(f"method: {name!r} is not among the evaluated methods")
    n_bootstrap = checks.integer("n_bootstrap", n_bootstrap, minimum=100, wrong_type=ValueError)

    def ratio(sums: np.ndarray, counts: np.ndarray, axis: int = -1) -> np.ndarray:
        return sums.sum(axis=axis) / counts.sum(axis=axis)

    out: dict[str, Any] = {"baseline": baseline, "unit": "episode", "confidence": confidence}
    for level in ("view", "region"):
        means, cis, n_eps = [], [], []
        for b in range(len(BIN_NAMES)):
            diffs: dict[int, list[float]] = {}
            for r in per_view:
                if r["bin"] == b:
                    diffs.setdefault(int(r["episode"]), []).append(
                        float(r[level][method]) - float(r[level][baseline])
                    )
            if not diffs:
                means.append(None)
                cis.append(None)
                n_eps.append(0)
                continue
            sums = np.array([sum(v) for v in diffs.values()])
            counts = np.array([len(v) for v in diffs.values()], dtype=np.float64)
            means.append(float(sums.sum() / counts.sum()))
            n_eps.append(len(diffs))
            if len(diffs) < 2:
                cis.append(None)
                continue
            res = bootstrap(
                (sums, counts),
                ratio,
                paired=True,
                vectorized=True,
                n_resamples=n_bootstrap,
                confidence_level=confidence,
                method="percentile",
                random_state=np.random.default_rng(b),
            )
            ci = res.confidence_interval
            cis.append([float(ci.low), float(ci.high)])
        out[level] = {"mean": means, "ci": cis, "n_episodes": n_eps}
    by_group: dict[str, list[float | None]] = {}
    for group in COVERAGE_GROUPS:
        row: list[float | None] = []
        for b in range(len(BIN_NAMES)):
            d = [
                float(r["view"][method]) - float(r["view"][baseline])
                for r in per_view
                if r["bin"] == b and coverage_group(float(r["observed_fraction"])) == group
            ]
            row.append(float(np.mean(d)) if d else None)
        by_group[group] = row
    out["view_by_coverage"] = by_group
    return out


# ----------------------------------------------------------------------------- plot


def plot_png(result: dict[str, Any], path: str | Path) -> Path:
    """Line plots (matplotlib, `hnr_taichi.plots.hnr_eval_figure`) of the per-bin view and
    region cosine similarity of every method, and of the K ablation, with a legend each."""
    from hnr_taichi.plots import hnr_eval_figure, save_figure

    return save_figure(hnr_eval_figure(result), path)
