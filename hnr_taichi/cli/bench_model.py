"""Model benchmark (``hnr-bench --model``): milliseconds per rendered future view.

One row per (config, precision, sampling variant): the whole region-level render of
``n_candidates x 12`` future views in one batch (7 x 7 rays each: sparse sampling, neighbour
search, positional embedding + MLP_feature, compositing, view encoder) on a house-like feature
cloud of ``steps x 588`` features, divided by the number of views; the per-stage breakdown;
the MLP's achieved throughput against a torch matrix-product roofline measured in the same
run; and, for bf16, the cosine similarity of its outputs to fp32. JSON rows are written
atomically and a table is printed. Timings on a shared machine are noisy: compare ratios
within one run.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from ..files import atomic_write_json

VARIANTS = ("exact", "cap8", "dense")


def _versions() -> dict[str, str]:
    import hnr_taichi

    out = {
        "hnr_taichi": hnr_taichi.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
    }
    try:
        from importlib import metadata

        out["taichi"] = metadata.version("taichi")
    except Exception:  # pragma: no cover - reporting only
        pass
    if torch.cuda.is_available():
        out["cuda_device"] = torch.cuda.get_device_name(0)
    return out


def _stats(times: list[float]) -> dict[str, float]:
    ts = sorted(times)
    q1, q3 = ts[len(ts) // 4], ts[(3 * len(ts)) // 4]
    return {
        "median_ms": 1e3 * statistics.median(ts),
        "min_ms": 1e3 * ts[0],
        "iqr_ms": 1e3 * (q3 - q1),
        "repeats": len(ts),
    }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def house_cloud(steps: int, seed: int, device: torch.device):
    """A feature cloud of ``steps * 588`` features on the surfaces of a 12 x 12 m house.

    Each feature is assigned to one of ``steps`` agent positions along a walk; its yaw is the
    heading from that position and its size ``(1 / 7) tan(45 deg) d`` for the distance d, as
    lifting a 7 x 7 grid would give. Returns the cloud, the step positions and the candidate
    floor points (4 per call of :func:`candidates`).
    """
    from hnr_taichi.feature_cloud import FeatureCloud
    from hnr_taichi.workloads import indoor_cloud

    g = torch.Generator().manual_seed(seed)
    n = steps * 588
    size = (12.0, 12.0, 3.0)
    pos = indoor_cloud(n, size=size, n_boxes=16, seed=seed)
    walk = torch.tensor(
        [
            [1.5 + 9.0 * i / max(1, steps - 1), 1.5 + 9.0 * i / max(1, steps - 1)]
            for i in range(steps)
        ]
    )
    walk = torch.cat([walk, torch.full((steps, 1), 1.25)], 1)
    owner = torch.randint(0, steps, (n,), generator=g)
    rel = pos - walk[owner]
    yaw = torch.atan2(rel[:, 1], rel[:, 0])
    size_ = rel.norm(dim=1) * math.tan(math.radians(45.0)) / 7.0
    feats = torch.randn(n, 512, generator=g)
    feats = feats / feats.norm(dim=1, keepdim=True)
    cloud = FeatureCloud(feats, pos, yaw, size_).to(device=device)
    return cloud, walk


def candidate_poses(walk: torch.Tensor, n_candidates: int, seed: int) -> torch.Tensor:
    """``[n_candidates * 12, 4, 4]`` panorama poses 1-3 m from the walk's middle point."""
    from hnr_taichi.model import candidate_poses as _poses

    g = torch.Generator().manual_seed(seed + 1)
    centre = walk[walk.shape[0] // 2, :2]
    ang = torch.rand(n_candidates, generator=g) * 2 * math.pi
    dist = 1.0 + 2.0 * torch.rand(n_candidates, generator=g)
    xy = centre + dist[:, None] * torch.stack([torch.cos(ang), torch.sin(ang)], 1)
    floor = torch.cat([xy, torch.zeros(n_candidates, 1)], 1)
    return _poses(floor, torch.rand(n_candidates, generator=g) * 2 * math.pi)


def matmul_roofline(device: torch.device, repeats: int, n: int = 2048) -> dict[str, float]:
    """GFLOP/s of an ``n^3`` matrix product in fp32 and bf16 (autocast) on ``device``."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    out = {}
    for name in ("fp32", "bf16"):
        ctx = (
            torch.autocast(device.type, dtype=torch.bfloat16)
            if name == "bf16"
            else torch.autocast(device.type, enabled=False)
        )
        with ctx:
            a @ b
            ts = []
            for _ in range(max(3, repeats)):
                _sync(device)
                t0 = time.perf_counter()
                a @ b
                _sync(device)
                ts.append(time.perf_counter() - t0)
        out[name] = 2 * n**3 / statistics.median(ts) / 1e9
    return out


def mlp_flops(cfg, n_samples: int, n_points: int) -> float:
    """FLOPs (2 x multiply-adds) of MLP_feature for one render: per kept sample the fused
    input layer's ``K * 9 x width`` product and the hidden and output layers; once per call
    the table ``W_k g`` of every cloud point (``n_points x D x K * width``)."""
    w, d, k = cfg.mlp_width, cfg.feature_dim, cfg.k_neighbors
    per_sample = k * 9 * w + cfg.mlp_layers * w * w + w * (d + 1)
    return 2.0 * (per_sample * n_samples + n_points * d * k * w)


def bench_one(
    model,
    prepared,
    poses: torch.Tensor,
    variant: str,
    repeats: int,
    device: torch.device,
):
    """Time ``repeats`` renders of all ``poses`` (after one warm-up).

    Returns the last output, the timing statistics and the per-stage seconds averaged over
    the timed renders (the stage timer costs a few perf_counter calls per stage).
    """
    from hnr_taichi.model import StageTimer

    cap = 8 if variant == "cap8" else None
    with torch.no_grad():
        out = model.render(prepared, poses, max_samples_per_ray=cap)  # warm-up
        times = []
        timer = StageTimer(cuda=device.type == "cuda")
        for _ in range(repeats):
            _sync(device)
            t0 = time.perf_counter()
            out = model.render(prepared, poses, max_samples_per_ray=cap, timer=timer)
            _sync(device)
            times.append(time.perf_counter() - t0)
    return out, _stats(times), {k: v / repeats for k, v in timer.seconds.items()}


def _cos(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    c = torch.nn.functional.cosine_similarity(a.float(), b.float(), dim=-1).reshape(-1)
    return {"min": float(c.min()), "mean": float(c.mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hnr-bench --model", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_model.json"))
    parser.add_argument("--threads", type=int, default=2, help="torch / Taichi CPU threads")
    parser.add_argument("--repeats", type=int, default=3, help="timed renders per row")
    parser.add_argument("--steps", type=int, default=15, help="steps x 588 cloud features")
    parser.add_argument("--candidates", type=int, default=4, help="candidates x 12 views")
    parser.add_argument("--configs", default="small,paper", help="comma list: small, paper")
    parser.add_argument("--dtypes", default="fp32,bf16", help="comma list: fp32, bf16")
    parser.add_argument(
        "--variants",
        default="exact,cap8",
        help=f"comma list of {', '.join(VARIANTS)} (exact sparse sampling, the authors' cap "
        "of 8 samples per ray, dense: every sample through the MLP)",
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="small config, fp32+bf16, 1 repeat")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads: expected an int >= 1, got {args.threads}")
    configs = ["small"] if args.quick else [c for c in args.configs.split(",") if c]
    dtypes = [d for d in args.dtypes.split(",") if d]
    variants = [v for v in args.variants.split(",") if v]
    for name, vals, allowed in (
        ("--configs", configs, ("small", "paper")),
        ("--dtypes", dtypes, ("fp32", "bf16")),
        ("--variants", variants, VARIANTS),
    ):
        bad = [v for v in vals if v not in allowed]
        if bad or not vals:
            parser.error(f"{name}: expected a comma list of {allowed}, got {bad or vals}")
    repeats = 1 if args.quick else max(1, args.repeats)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch sees no CUDA device")
    torch.set_num_threads(args.threads)
    os.environ.setdefault("HNR_TAICHI_ARCH", "cuda" if device.type == "cuda" else "cpu")

    import hnr_taichi as ht
    from hnr_taichi.clip import bf16_supported
    from hnr_taichi.model import HNR, HNRConfig

    ht.init("cuda" if device.type == "cuda" else "cpu")
    versions = _versions()
    rows: list[dict[str, Any]] = []
    cloud, walk = house_cloud(args.steps, args.seed, device)
    poses = candidate_poses(walk, args.candidates, args.seed).to(device)
    n_views = poses.shape[0]
    sizes = {
        "cloud_points": len(cloud),
        "candidates": args.candidates,
        "views": n_views,
        "rays": n_views * 49,
    }
    print(
        f"hnr-bench --model: {device}, {args.threads} threads, {repeats} repeats, "
        f"{len(cloud)} features, {n_views} views ({args.candidates} candidates x 12), "
        f"bf16 matrix units: {bf16_supported(device)}",
        flush=True,
    )
    roof = matmul_roofline(device, repeats)
    rows.append({"op": "matmul_2048", "sizes": {"n": 2048}, "gflops": roof, "versions": versions})
    print(f"roofline 2048^3 matmul: fp32 {roof['fp32']:.0f} GFLOP/s, bf16 {roof['bf16']:.0f}")
    header = (
        f"{'config':<6} {'dtype':<5} {'variant':<6} {'ms/view':>8} {'iqr':>6} {'min':>7} "
        f"{'samp/ray':>8} "
        f"{'MLP GF/s':>8} {'roof%':>5} {'non-MLP%':>8}  breakdown ms/view"
    )
    print(header)
    for cname in configs:
        for variant in variants:
            overrides = {"dropout": 0.0}
            if variant == "dense":
                overrides["sample_radius"] = 1e3  # keep every sample: no sparse culling
            base = HNRConfig.paper if cname == "paper" else HNRConfig.small
            cfg = base(**overrides)
            torch.manual_seed(args.seed)
            model = HNR(cfg).to(device).eval()
            t0 = time.perf_counter()
            prepared = model.prepare(cloud)
            _sync(device)
            grid_ms = 1e3 * (time.perf_counter() - t0)
            reference = None
            for dname in dtypes:
                model.set_precision(dname)
                reps = 1 if variant == "dense" else repeats
                out, st, stages = bench_one(model, prepared, poses, variant, reps, device)
                per_view = st["median_ms"] / n_views
                breakdown = {k: 1e3 * v / n_views for k, v in stages.items()}
                mlp_s = stages.get("mlp", 0.0)
                flops = mlp_flops(cfg, out.n_samples, len(cloud))
                gflops = flops / mlp_s / 1e9 if mlp_s > 0 else float("nan")
                total_stage = sum(breakdown.values())
                heavy = breakdown.get("mlp", 0.0) + breakdown.get("view_encoder", 0.0)
                non_mlp = (total_stage - heavy) / total_stage if total_stage > 0 else float("nan")
                row = {
                    "op": "render_view",
                    "config": cname,
                    "dtype": dname,
                    "variant": variant,
                    "sizes": sizes,
                    **st,
                    "ms_per_view": per_view,
                    "iqr_ms_per_view": st["iqr_ms"] / n_views,
                    "min_ms_per_view": st["min_ms"] / n_views,
                    "n_samples": out.n_samples,
                    "samples_per_ray": out.n_samples / (n_views * 49),
                    "breakdown_ms_per_view": breakdown,
                    "mlp_gflops": gflops,
                    "mlp_roofline_fraction": gflops / roof[dname],
                    "non_mlp_fraction": non_mlp,
                    "build_grid_ms": grid_ms,
                    "device": str(device),
                    "threads": args.threads,
                    "versions": versions,
                }
                if dname == "fp32":
                    reference = out
                elif reference is not None:
                    row["cos_to_fp32"] = {
                        "views": _cos(out.views, reference.views),
                        "regions": _cos(out.regions, reference.regions),
                        "rendered": _cos(out.rendered, reference.rendered),
                    }
                rows.append(row)
                atomic_write_json(args.out, rows, indent=1)
                parts = " ".join(f"{k} {v:.2f}" for k, v in breakdown.items() if k != "rays")
                cos = row.get("cos_to_fp32", {}).get("views", {}).get("min")
                cos_txt = f"  cos(bf16, fp32) views min {cos:.5f}" if cos is not None else ""
                print(
                    f"{cname:<6} {dname:<5} {variant:<6} {per_view:>8.2f} "
                    f"{row['iqr_ms_per_view']:>6.2f} {st['min_ms'] / n_views:>7.2f} "
                    f"{row['samples_per_ray']:>8.1f} "
                    f"{gflops:>8.0f} {100 * row['mlp_roofline_fraction']:>5.0f} "
                    f"{100 * non_mlp:>8.1f}  {parts}{cos_txt}",
                    flush=True,
                )
    atomic_write_json(args.out, rows, indent=1)
    print(f"wrote {len(rows)} rows to {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
