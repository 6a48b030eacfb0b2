"""Decision benchmark (``hnr-bench decision``): seconds per HNR-lookahead decision.

What one decision of the HNR-lookahead agent spends on HNR, measured on a real episode state:
a held-out house, ``--observed`` panoramas walked along a shortest path, CLIP-encoded (the
shipped synthetic CLIP by default) and lifted into the feature cloud and the RGB point cloud
exactly as the agent does (``vln_policy.agent.lift_observation``); then, timed, what the agent
does per decision for ``--candidates`` candidates: the cloud's grid (``prepare``), the 12
predicted views of every candidate (feature branch: rays, sampling, neighbours, MLP_feature,
compositing, view encoder), the panorama encoder, their depth from the RGB-D branch at
``--depth-resolution`` per view (stages prefixed ``rgbd/``: ``rgbd/knn`` is the feature cloud's
neighbour search of every sample, ``rgbd/rgb_neighbors`` the RGB points' search of the kept
samples and their inputs to MLP_rgbd), the bilinear upsampling to 64 x 64
and the waypoint predictor on it (the lookahead nodes).

One row per (sample selection, dtype): ``--caps none`` is the exact render; ``--caps C`` keeps
the first C kept samples of each ray and ``--densest C`` the C densest (the authors' density
proxy, 1 / sum of neighbour distances), in both branches. A selection changes what is
computed, so it only counts for a model trained with it (``hnr-pretrain --max-samples-per-ray``
or ``--densest-per-ray``); the rows report the cosine similarity of the
predicted views and the mean depth difference to the exact fp32 render, the check for pure
optimisations (cosine >= 0.999). Timings on a shared machine are noisy: compare ratios within
one run. JSON rows are written atomically.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks
from hnr_taichi.cli import run_command

from ..files import atomic_write_json
from .bench_common import BenchOptions

__all__ = ["DecisionBench", "main", "run"]


def _parse_caps(text: str) -> list[int | None]:
    caps: list[int | None] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if item == "none":
            caps.append(None)
            continue
        try:
            value = int(item)
        except ValueError:
            raise ValueError(f"--caps: expected 'none' or ints >= 1, got {item!r}") from None
        if value < 1:
            raise ValueError(f"--caps: expected 'none' or ints >= 1, got {item!r}")
        caps.append(value)
    if not caps:
        raise ValueError(f"--caps: expected at least one entry, got {text!r}")
    return caps


def episode_state(
    seed: int, n_rooms: int, n_observed: int, n_candidates: int, clip: str, rng_seed: int
) -> dict[str, Any]:
    """A held-out house, the clouds of ``n_observed`` panoramas along a shortest path and
    ``n_candidates`` navigable candidates 1.5 to 3 m from the last viewpoint."""
    from hnr_taichi.clip import ClipEncoder, load_clip
    from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
    from hnr_taichi.world import World
    from vln_policy.agent import lift_observation

    world = World.from_seed(seed, n_rooms=n_rooms)
    rng = np.random.default_rng(rng_seed)
    for _ in range(200):
        a, b = world.sample_navigable_point(rng, 2)
        path = world.shortest_path(a, b)
        length = float(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1).sum())
        if length >= 1.5 * n_observed:
            break
    else:
        raise RuntimeError(f"house seed {seed}: no path of {1.5 * n_observed} m found")
    seg = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    picks = [int(np.searchsorted(along, 1.5 * k)) for k in range(n_observed)]
    positions = path[np.minimum(picks, len(path) - 1)]
    encoder = ClipEncoder(load_clip(clip))
    cloud = FeatureCloud.empty(encoder.embed_dim)
    rgb_cloud = RGBPointCloud.empty()
    heading = 0.0
    for step, p in enumerate(positions):
        if step + 1 < len(positions):
            d = positions[step + 1] - p
            heading = float(np.arctan2(d[1], d[0]))
        pano = world.render_panorama(p, heading, resolution=224, ids=False)
        feats = encoder.encode_views(torch.from_numpy(pano.rgb))
        lift_observation(cloud, rgb_cloud, feats.grid, pano.rgb, pano.depth, p, heading, step)
    last = positions[-1]
    cands: list[np.ndarray] = []
    for _ in range(10_000):
        (q,) = world.sample_navigable_point(rng, 1)
        if 1.5 <= np.linalg.norm(q[:2] - last[:2]) <= 3.0:
            cands.append(q)
            if len(cands) == n_candidates:
                break
    if len(cands) < n_candidates:
        raise RuntimeError(f"house seed {seed}: found {len(cands)} of {n_candidates} candidates")
    cand = np.stack(cands)
    headings = np.arctan2(cand[:, 1] - last[1], cand[:, 0] - last[0])
    return {
        "world": world,
        "cloud": cloud,
        "rgb_cloud": rgb_cloud,
        "positions": torch.from_numpy(cand),
        "headings": torch.from_numpy(headings),
        "n_features": len(cloud),
        "n_rgb_points": len(rgb_cloud.positions),
        "clip_source": encoder.source,
    }


def _decision(model, waypoints, state, depth_resolution: int, timer) -> dict[str, Any]:
    from hnr_taichi.model.timing import stage

    with torch.no_grad():
        out = model.render_panoramas(
            state["cloud"],
            state["positions"],
            state["headings"],
            depth_resolution=depth_resolution,
            rgb_cloud=state["rgb_cloud"],
            timer=timer,
        )
        with stage(timer, "waypoints"):
            depth = F.interpolate(out.depth.float(), size=(64, 64), mode="bilinear")
            found = None if waypoints is None else waypoints.predict(depth, max_candidates=3)
    return {"views": out.views.float(), "depth": out.depth.float(), "waypoints": found}


@dataclass(frozen=True)
class DecisionBench(BenchOptions):
    """Seconds per HNR-lookahead decision on a real episode state (a held-out house, panoramas
    walked along a shortest path, CLIP-encoded and lifted as the agent does), per sample
    selection and dtype, with the per-stage breakdown. --caps C keeps the first C kept samples
    of each ray and --densest C the C densest (the authors' density proxy); the rows report the
    cosine of the predicted views and the depth difference to the exact fp32 render."""

    out: Path = Path("outputs/bench_decision.json")  # the JSON report (written atomically)
    repeats: int = 5  # timed decisions per row
    checkpoint: Path | None = None  # HNR checkpoint (None: the shipped assets/hnr/hnr_small_v4.pt)
    clip: str | None = None  # CLIP weights (a load_clip spec; None: the checkpoint's own CLIP)
    waypoints: Path | None = None  # waypoint predictor (None: assets/policy/waypoints.pt)
    house_seed: int = 5000  # held-out house seed
    n_rooms: int = 4  # rooms of that house
    observed: int = 5  # panoramas observed so far
    candidates: int = 4  # candidates per decision
    depth_resolution: int = 12  # RGB-D branch's depth side per view
    caps: str = "none,16,8"  # comma list: none or the first samples kept per ray
    densest: str = "16,8"  # comma list (or ''): the densest samples kept per ray
    dtypes: str = "fp32,bf16"  # comma list: fp32, bf16
    seed: int = 0  # seed of the path and the candidates

    def __post_init__(self) -> None:
        super().__post_init__()
        _ = self.selections  # reading it checks --caps and --densest
        dtypes = self.dtype_names
        bad = [d for d in dtypes if d not in ("fp32", "bf16")]
        if bad or not dtypes:
            raise ValueError(f"--dtypes: expected a comma list of fp32, bf16, got {self.dtypes!r}")
        for name in ("observed", "candidates", "depth_resolution"):
            checks.integer(f"--{name.replace('_', '-')}", getattr(self, name), minimum=1)

    @property
    def selections(self) -> list[tuple[str, int | None]]:
        """``(rule, cap)`` per row group: ``("first", None)`` is the exact render."""
        caps: list[tuple[str, int | None]] = [("first", c) for c in _parse_caps(self.caps)]
        if self.densest.strip():
            caps += [("densest", c) for c in _parse_caps(self.densest) if c is not None]
        return caps

    @property
    def dtype_names(self) -> list[str]:
        """The precisions to run."""
        return [d for d in self.dtypes.split(",") if d]


def _recorded_clip(checkpoint: Path) -> str:
    """The CLIP spec an HNR checkpoint records (its training's ``--clip``), found inside the
    assets folder when it was recorded as ``assets/...``; ``synthetic`` when none is recorded."""
    from hnr_taichi.assets import recorded_asset
    from hnr_taichi.checkpoint import load_checkpoint

    try:
        extra = load_checkpoint(checkpoint, expected_model="hnr").extra
    except OSError as exc:
        raise ValueError(f"--checkpoint: cannot read {str(checkpoint)!r} ({exc})") from exc
    spec = extra.get("clip") if isinstance(extra, dict) else None
    return recorded_asset(spec) or "synthetic"


def run(cfg: DecisionBench, argv: Sequence[str] = ()) -> int:
    """Run the decision benchmark of ``cfg``; ``argv`` (the options as typed) goes into the
    report. Returns 0."""
    caps, dtypes = cfg.selections, cfg.dtype_names
    torch.set_num_threads(cfg.threads)
    os.environ.setdefault("HNR_TAICHI_ARCH", "cpu")
    import hnr_taichi as ht
    from hnr_taichi.clip import bf16_supported
    from hnr_taichi.model import HNR
    from hnr_taichi.model.timing import StageTimer

    ht.init("cpu")
    from hnr_taichi.assets import DEFAULT_HNR_FILE, assets_dir

    ckpt = cfg.checkpoint or assets_dir() / DEFAULT_HNR_FILE
    clip = cfg.clip or _recorded_clip(ckpt)
    wp_path = cfg.waypoints or assets_dir() / "policy" / "waypoints.pt"
    try:
        from vln_policy.waypoints import load_waypoint_predictor

        waypoints = load_waypoint_predictor(wp_path)
        t0 = time.perf_counter()
        state = episode_state(
            cfg.house_seed, cfg.n_rooms, cfg.observed, cfg.candidates, clip, cfg.seed
        )
        setup_s = time.perf_counter() - t0
        base = HNR.load(ckpt).eval()
    except (OSError, RuntimeError) as exc:  # a file it cannot read, a house without a path
        raise ValueError(str(exc)) from exc
    if "bf16" in dtypes and not bf16_supported("cpu"):
        print("hnr-bench decision: this CPU has no bf16 matrix units; bf16 rows skipped")
        dtypes = [d for d in dtypes if d != "bf16"] or ["fp32"]

    def model_for(rule: str, cap: int | None, dtype: str) -> HNR:
        m = HNR.load(ckpt).eval()
        first, densest = (cap, None) if rule == "first" else (None, cap)
        m.cfg = dataclasses.replace(
            m.cfg, max_samples_per_ray=first, densest_per_ray=densest, precision=dtype
        )
        return m

    reference = _decision(
        model_for("first", None, "fp32"), waypoints, state, cfg.depth_resolution, None
    )
    rows = []
    for rule, cap in caps:
        for dtype in dtypes:
            model = model_for(rule, cap, dtype)
            _decision(model, waypoints, state, cfg.depth_resolution, None)  # warm-up / compile
            totals, timers = [], []
            for _ in range(cfg.repeats):
                timer = StageTimer()
                t0 = time.perf_counter()
                out = _decision(model, waypoints, state, cfg.depth_resolution, timer)
                totals.append(time.perf_counter() - t0)
                timers.append(dict(timer.seconds))
            stages = sorted({k for t in timers for k in t})
            cos = F.cosine_similarity(out["views"], reference["views"], dim=-1)
            row = {
                "cap": cap,
                "selection": "all" if cap is None else rule,
                "dtype": dtype,
                "ms_per_decision": 1e3 * statistics.median(totals),
                "ms_min": 1e3 * min(totals),
                "ms_max": 1e3 * max(totals),
                "stages_ms": {
                    k: 1e3 * statistics.median([t.get(k, 0.0) for t in timers]) for k in stages
                },
                "view_cos_to_exact_fp32_min": float(cos.min()),
                "view_cos_to_exact_fp32_mean": float(cos.mean()),
                "depth_mean_abs_diff_m": float((out["depth"] - reference["depth"]).abs().mean()),
            }
            rows.append(row)
            cos_min = row["view_cos_to_exact_fp32_min"]
            print(
                f"{row['selection']:>7} {str(cap):>4} {dtype}: "
                f"{row['ms_per_decision']:8.1f} ms per decision "
                f"(min {row['ms_min']:.1f}); view cos to exact {cos_min:.4f} min; "
                f"depth diff {row['depth_mean_abs_diff_m']:.3f} m"
            )
            for k in stages:
                print(f"    {k:<24} {row['stages_ms'][k]:8.1f} ms")
    report = {
        "benchmark": "decision",
        "checkpoint": str(ckpt),
        "clip": state["clip_source"],
        "house_seed": cfg.house_seed,
        "n_rooms": cfg.n_rooms,
        "observed_panoramas": cfg.observed,
        "candidates": cfg.candidates,
        "predicted_views": cfg.candidates * base.cfg.n_pano_views,
        "depth_resolution": cfg.depth_resolution,
        "n_features": state["n_features"],
        "n_rgb_points": state["n_rgb_points"],
        "threads": cfg.threads,
        "repeats": cfg.repeats,
        "setup_s": setup_s,
        "rows": rows,
        "argv": ["hnr-bench", "--decision", *argv],
    }
    from ..provenance import machine_versions

    report["versions"] = machine_versions()
    atomic_write_json(cfg.out, report, indent=1)
    print(f"wrote {cfg.out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``hnr-bench decision``: options from :class:`DecisionBench`; returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    return run_command("hnr-bench decision", DecisionBench, lambda cfg: run(cfg, args), args)
