"""Model benchmark (``hnr-bench model``): milliseconds per rendered future view.

One row per (config, precision, sampling variant): the whole region-level render of
``n_candidates x 12`` future views in one batch (7 x 7 rays each: sparse sampling, neighbour
search, positional embedding + MLP_feature, compositing, view encoder) on a house-like feature
cloud of ``steps x 588`` features, divided by the number of views; the per-stage breakdown;
the MLP's achieved throughput against a torch matrix-product roofline measured in the same
run; for bf16, the cosine similarity of its outputs to fp32; for the variants other than
``exact``, the cosine similarity of their views to ``exact``. Variants: ``exact`` (every kept
sample through the MLP), ``cap8`` (the authors' cap of 8 samples per ray), ``ert`` (early ray
termination: rounds of samples per ray, rays dropped below a transmittance threshold) and
``dense`` (no sparse culling).

Then, per config, the neighbour search of the ``exact`` render on the same queries (the kept
samples that ``render`` queries, from :meth:`HNR.sample`): the project's ``radius_knn`` on the
prepared grid (grid build apart), scipy's cKDTree and scikit-learn's NearestNeighbors, each
with its ms per view, its agreement with ``radius_knn`` and the render's ms per view had it
replaced the project's search. JSON rows are written atomically, a table is printed, and
``--markdown`` writes the tables as markdown. Timings on a shared machine are noisy: compare
ratios within one run.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch

from hnr_taichi.cli import CommandLineError, run_command

from .. import checks
from ..files import atomic_write_json
from ..provenance import machine_versions
from .bench_common import ReportOptions, comma_list

VARIANTS = ("exact", "cap8", "ert", "dense")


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


def matmul_roofline(
    device: torch.device, repeats: int, n: int = 2048, dtypes: tuple[str, ...] = ("fp32", "bf16")
) -> dict[str, float]:
    """GFLOP/s of an ``n^3`` matrix product in each of ``dtypes`` (fp32; bf16 by autocast) on
    ``device``; NaN for bf16 where the device has no bf16 matrix units (emulated bf16 products
    take tens of seconds each and say nothing about the rows, which run fp32 there)."""
    from hnr_taichi.clip import bf16_supported

    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    out = {"fp32": float("nan"), "bf16": float("nan")}
    for name in dtypes:
        if name == "bf16" and not bf16_supported(device):
            continue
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


def mlp_flops(cfg, n_samples: int, n_points: int, n_rays: int) -> float:
    """FLOPs (2 x multiply-adds) of MLP_feature for one render: per kept sample the fused
    input layer's ``K * 9 x width`` product, the hidden layers and the density row; per ray
    the latent's output rows (``width x D``: the rays composite the last hidden layer); once
    per call the table ``W_k g`` of every cloud point (``n_points x D x K * width``)."""
    w, d, k = cfg.mlp_width, cfg.feature_dim, cfg.k_neighbors
    per_sample = k * 9 * w + cfg.mlp_layers * w * w + w
    return 2.0 * (per_sample * n_samples + w * d * n_rays + n_points * d * k * w)


def render_kwargs(variant: str, ert_threshold: float, ert_round: int) -> dict[str, Any]:
    """The :meth:`HNR.render` keywords of a sampling variant (``dense`` is a config change)."""
    checks.one_of("variant", variant, VARIANTS)
    if variant == "cap8":
        return {"max_samples_per_ray": 8}
    if variant == "ert":
        return {"early_termination": ert_threshold, "termination_round": ert_round}
    return {}


def bench_one(
    model,
    prepared,
    poses: torch.Tensor,
    variant: str,
    repeats: int,
    device: torch.device,
    *,
    ert_threshold: float = 1e-3,
    ert_round: int = 16,
):
    """Time ``repeats`` renders of all ``poses`` (after one warm-up).

    Returns the last output, the timing statistics and the per-stage seconds averaged over
    the timed renders (the stage timer costs a few perf_counter calls per stage).
    """
    from hnr_taichi.model import StageTimer

    kwargs = render_kwargs(variant, ert_threshold, ert_round)
    with torch.no_grad():
        out = model.render(prepared, poses, **kwargs)  # warm-up
        times = []
        timer = StageTimer(cuda=device.type == "cuda")
        for _ in range(repeats):
            _sync(device)
            t0 = time.perf_counter()
            out = model.render(prepared, poses, timer=timer, **kwargs)
            _sync(device)
            times.append(time.perf_counter() - t0)
    return out, _stats(times), {k: v / repeats for k, v in timer.seconds.items()}


def bench_train_step(
    model, prepared, poses: torch.Tensor, repeats: int, device: torch.device
) -> dict[str, Any]:
    """Time ``repeats`` training steps of the render (after one warm-up): ``model.render`` in
    train mode with grad, a loss on its views and regions (a fixed random direction each, and
    the mean depth), and the backward pass to every parameter. Returns the timing statistics
    and the kept samples."""
    model.train()
    g = torch.Generator().manual_seed(0)
    try:

        def step() -> int:
            model.zero_grad(set_to_none=True)
            out = model.render(prepared, poses)
            w_v = torch.randn(out.views.shape, generator=g).to(out.views)
            w_r = torch.randn(out.regions.shape, generator=g).to(out.regions)
            loss = (out.views * w_v).mean() + (out.regions * w_r).mean() + out.depth.mean()
            loss.backward()
            return out.n_samples

        n_samples = step()  # warm-up
        times = []
        for _ in range(repeats):
            _sync(device)
            t0 = time.perf_counter()
            step()
            _sync(device)
            times.append(time.perf_counter() - t0)
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()
    return {**_stats(times), "n_samples": n_samples}


def bench_neighbor_search(
    model,
    prepared,
    poses: torch.Tensor,
    renders: dict[str, dict[str, Any]],
    repeats: int,
    threads: int,
    device: torch.device,
) -> list[dict[str, Any]]:
    """The neighbour-search stage of the ``exact`` render, done by the project and its peers.

    The queries are the kept samples of ``model.render(prepared, poses)`` (from
    :meth:`HNR.sample`), K = ``cfg.k_neighbors`` within R = ``cfg.knn_radius``. Methods: the
    project's ``radius_knn`` on the prepared grid (and ``build_hash_grid`` on its own), scipy's
    ``cKDTree`` (``query(k=K, distance_upper_bound=R, workers=threads)``) and scikit-learn's
    ``NearestNeighbors(algorithm="kd_tree", n_jobs=threads)`` (``kneighbors``, entries beyond R
    dropped). Peers get float64 numpy copies made outside the timing.

    ``renders`` maps a dtype to its ``exact`` render row (``ms_per_view`` and the stage
    breakdown); each method's row gives the render's ms per view with that method in place of
    the project's search stage: ``render - knn stage + query`` (index built once per cloud,
    as the grid is in ``model.prepare``), and the same with the index build spread over the
    batch's views (``..._with_build``, against the render plus the grid build).

    Returns:
        JSON rows (``op = "knn_view"``), the project's first.
    """
    from hnr_taichi.ops import build_hash_grid, radius_knn

    from .bench_common import (
        agree_as_sets,
        ckdtree_query,
        sklearn_neighbors,
        sklearn_query,
        time_call,
    )

    cfg = model.cfg
    k, radius = cfg.k_neighbors, cfg.knn_radius
    with torch.no_grad():
        samples = model.sample(prepared, poses)
    queries = samples.positions
    n_views = poses.shape[0]
    n_q = int(queries.shape[0])

    def synced(fn):
        def run():
            out = fn()
            _sync(device)
            return out

        return run

    ours = radius_knn(prepared.grid, queries, k, radius)
    ours_idx, ours_dist = ours.idx.cpu().numpy(), ours.dist.double().cpu().numpy()
    methods: list[tuple[str, dict, dict, tuple | None]] = [
        (
            "hnr_taichi radius_knn (hash grid)",
            time_call(synced(lambda: build_hash_grid(prepared.positions, cfg.cell_size)), repeats),
            time_call(synced(lambda: radius_knn(prepared.grid, queries, k, radius)), repeats),
            None,
        )
    ]
    pn = prepared.positions.detach().cpu().double().numpy()
    qn = queries.detach().cpu().double().numpy()
    try:
        from scipy.spatial import cKDTree

        tree = cKDTree(pn)
        methods.append(
            (
                "scipy cKDTree",
                time_call(lambda: cKDTree(pn), repeats),
                time_call(lambda: ckdtree_query(tree, qn, k, radius, threads), repeats),
                ckdtree_query(tree, qn, k, radius, threads),
            )
        )
    except ImportError as exc:  # pragma: no cover - reporting only
        print(f"scipy peer skipped: {exc}", file=sys.stderr)
    try:
        nn = sklearn_neighbors(pn, k, threads)
        methods.append(
            (
                "sklearn NearestNeighbors kd_tree",
                time_call(lambda: sklearn_neighbors(pn, k, threads), repeats),
                time_call(lambda: sklearn_query(nn, qn, radius), repeats),
                sklearn_query(nn, qn, radius),
            )
        )
    except ImportError as exc:  # pragma: no cover - reporting only
        print(f"sklearn peer skipped: {exc}", file=sys.stderr)
    ours_query = methods[0][2]["median_ms"]
    ours_build = methods[0][1]["median_ms"]
    rows = []
    for name, build, query, result in methods:
        q_view = query["median_ms"] / n_views
        bq_view = (build["median_ms"] + query["median_ms"]) / n_views
        row: dict[str, Any] = {
            "op": "knn_view",
            "method": name,
            "sizes": {
                "n_points": prepared.n_points,
                "n_queries": n_q,
                "views": n_views,
                "queries_per_view": n_q / n_views,
                "k": k,
                "radius": radius,
                "cell_size": cfg.cell_size,
            },
            "build": build,
            "query": query,
            "build_ms": build["median_ms"],
            "query_ms_per_view": q_view,
            "build_query_ms_per_view": bq_view,
            "query_ratio_to_ours": query["median_ms"] / ours_query,
            "build_query_ratio_to_ours": (build["median_ms"] + query["median_ms"])
            / (ours_build + ours_query),
            "agree": {"sets": 1.0, "ties_aside": 1.0}
            if result is None
            else agree_as_sets(ours_idx, result[0], ours_dist, result[1]),
            "threads": threads,
            "device": str(device),
        }
        render, render_b, ratio, ratio_b, stage_ms = {}, {}, {}, {}, {}
        for dname, r in renders.items():
            knn_ms = r["breakdown_ms_per_view"].get("knn", 0.0)
            base = r["ms_per_view"]
            base_b = base + ours_build / n_views
            render[dname] = base - knn_ms + q_view
            render_b[dname] = base - knn_ms + bq_view
            ratio[dname] = render[dname] / base
            ratio_b[dname] = render_b[dname] / base_b
            stage_ms[dname] = knn_ms
        row.update(
            render_ms_per_view=render,
            render_ratio_to_ours=ratio,
            render_ms_per_view_with_build=render_b,
            render_ratio_to_ours_with_build=ratio_b,
            render_knn_stage_ms_per_view=stage_ms,
        )
        rows.append(row)
    return rows


def _cos(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    c = torch.nn.functional.cosine_similarity(a.float(), b.float(), dim=-1).reshape(-1)
    return {"min": float(c.min()), "mean": float(c.mean())}


def _fmt(x: float | None, spec: str) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _cos_min(row: dict[str, Any], key: str) -> float | None:
    return row.get(key, {}).get("views", {}).get("min")


def print_knn_rows(cname: str, rows: list[dict[str, Any]]) -> None:
    """The neighbour-search rows of one config as a plain-text table."""
    if not rows:
        return
    sz = rows[0]["sizes"]
    print(
        f"neighbour search, {cname}, exact render's queries: {sz['n_queries']} "
        f"({sz['queries_per_view']:.0f} per view), {sz['n_points']} points, K {sz['k']} "
        f"within {sz['radius']:g} m"
    )
    dtypes = list(rows[0]["render_ms_per_view"])
    print(
        f"  {'method':<34} {'build ms':>8} {'query ms/view':>13} {'b+q ms/view':>11} "
        f"{'x ours':>6} {'agree':>7}  "
        + " ".join(f"{'render ' + d + ' ms/view (x)':>24}" for d in dtypes)
    )
    for r in rows:
        renders = " ".join(
            f"{r['render_ms_per_view'][d]:>16.2f} ({r['render_ratio_to_ours'][d]:.2f}x)"
            for d in dtypes
        )
        print(
            f"  {r['method']:<34} {r['build_ms']:>8.2f} {r['query_ms_per_view']:>13.3f} "
            f"{r['build_query_ms_per_view']:>11.3f} {r['query_ratio_to_ours']:>6.2f} "
            f"{r['agree']['sets']:>7.4f}  {renders}",
            flush=True,
        )


def markdown_report(rows: list[dict[str, Any]], command: str, machine_note: str = "") -> str:
    """The benchmark rows as markdown: the speed table, the neighbour-search table per
    config, then the roofline line."""
    renders = [r for r in rows if r.get("op") == "render_view"]
    knn = [r for r in rows if r.get("op") == "knn_view"]
    train = [r for r in rows if r.get("op") == "train_step"]
    roof = next((r for r in rows if r.get("op") == "matmul_2048"), None)
    first = renders[0] if renders else {}
    v = first.get("versions", roof["versions"] if roof else {})
    sz = first.get("sizes", {})
    lines = [
        "# Model benchmark",
        "",
        f"Made by `{command}` ({first.get('device', '?')}, threads: {first.get('threads', '?')}; "
        f"torch {v.get('torch')}, taichi {v.get('taichi')}, scipy {v.get('scipy')}, "
        f"scikit-learn {v.get('sklearn')}; {v.get('cpu')}"
        f"{'; ' + machine_note if machine_note else ''}). "
        f"One batch of {sz.get('views', '?')} future views (candidates: "
        f"{sz.get('candidates', '?')}, x 12 views, 7 x 7 rays each) on "
        f"{sz.get('cloud_points', '?')} features; medians "
        "over repeats, divided by the views. Timings on a shared machine vary by tens of "
        "percent between runs: compare the ratios within one run.",
        "",
        "| config | dtype | variant | ms/view | iqr | samples/ray | MLP GFLOP/s | % of roofline "
        "| non-MLP share | cos to fp32 (views, min) | cos to exact (views, min) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in renders:
        lines.append(
            f"| {r['config']} | {r['dtype']} | {r['variant']} | {r['ms_per_view']:.2f} | "
            f"{r['iqr_ms_per_view']:.2f} | {r['samples_per_ray']:.1f} | "
            f"{_fmt(r['mlp_gflops'], '.0f')} | {_fmt(100 * r['mlp_roofline_fraction'], '.0f')} | "
            f"{_fmt(100 * r['non_mlp_fraction'], '.1f')} % | "
            f"{_fmt(_cos_min(r, 'cos_to_fp32'), '.5f')} | "
            f"{_fmt(_cos_min(r, 'cos_to_exact'), '.5f')} |"
        )
    if train:
        lines += [
            "",
            "Training steps (`--train-step`): the exact fp32 render in train mode, a loss on its "
            "views, regions and depth, and the backward pass to every parameter:",
            "",
            "| config | ms/view (forward + backward) | iqr | samples/ray |",
            "|---|---:|---:|---:|",
        ]
        for r in train:
            lines.append(
                f"| {r['config']} | {r['ms_per_view']:.2f} | {r['iqr_ms_per_view']:.2f} | "
                f"{r['samples_per_ray']:.1f} |"
            )
    ert = [r for r in renders if r["variant"] == "ert"]
    if ert:
        r = ert[0]
        lines += [
            "",
            f"`ert`: kept samples evaluated front to back, {r['ert_round']} per ray per round; "
            f"a ray is dropped once its transmittance is below {r['ert_threshold']:g}. "
            "samples/ray counts the samples that went through the MLP: "
            + ", ".join(
                f"{100 * e['evaluated_fraction']:.1f} % of the kept ({e['config']}, {e['dtype']})"
                for e in ert
            )
            + ".",
        ]
    for cname in dict.fromkeys(r["config"] for r in knn):
        group = [r for r in knn if r["config"] == cname]
        s = group[0]["sizes"]
        dtypes = list(group[0]["render_ms_per_view"])
        lines += [
            "",
            f"Neighbour search, `{cname}` config: the {s['n_queries']} kept samples of the "
            f"`exact` render ({s['queries_per_view']:.0f} per view) against {s['n_points']} "
            f"points, K = {s['k']} within R = {s['radius']:g} m. Render ms/view = the "
            "`exact` render with this search in place of `radius_knn` (render - knn stage + "
            "query; the index built once per cloud as the grid is, and, in brackets, with its "
            "build spread over the views), and its ratio to the measured render.",
            "",
            "| method | build ms | query ms/view | build+query ms/view | query x ours | "
            "agree (sets) | agree (ties aside) | "
            + " | ".join(f"render {d} ms/view" for d in dtypes)
            + " |",
            "|---|---:|---:|---:|---:|---:|---:|" + "---:|" * len(dtypes),
        ]
        for r in group:
            cells = " | ".join(
                f"{r['render_ms_per_view'][d]:.2f} ({r['render_ms_per_view_with_build'][d]:.2f}) "
                f"{r['render_ratio_to_ours'][d]:.3f}x"
                for d in dtypes
            )
            lines.append(
                f"| {r['method']} | {r['build_ms']:.2f} | {r['query_ms_per_view']:.3f} | "
                f"{r['build_query_ms_per_view']:.3f} | {r['query_ratio_to_ours']:.2f}x | "
                f"{r['agree']['sets']:.4f} | {r['agree'].get('ties_aside', float('nan')):.4f} "
                f"| {cells} |"
            )
    if roof is not None:
        g = roof["gflops"]
        lines += [
            "",
            f"Roofline (2048^3 torch matrix product, same run): fp32 {g['fp32']:.0f} GFLOP/s, "
            f"bf16 {g['bf16']:.0f} GFLOP/s.",
        ]
    return "\n".join(lines) + "\n"


CONFIGS = ("small", "paper", "trained")
DTYPES = ("fp32", "bf16")


@dataclass(frozen=True)
class ModelBench(ReportOptions):
    """Milliseconds per rendered future view: the whole region-level render of candidates x 12
    views in one batch on a house-like feature cloud, per config, precision and sampling
    variant (exact: every kept sample through the MLP; cap8: the authors' cap of 8 samples per
    ray; ert: early ray termination; dense: no sparse culling), with the per-stage breakdown;
    then the exact render's neighbour search against scipy's cKDTree and scikit-learn's."""

    out: Path = Path("outputs/bench_model.json")  # JSON rows (rewritten atomically after each)
    repeats: int = 3  # timed renders per row (1 with --quick; dense rows: 1)
    steps: int = 15  # walk steps: the cloud has steps x 588 features
    candidates: int = 4  # candidates per batch, 12 future views each
    configs: str = "small,paper"  # comma list: small, paper (random weights), trained
    checkpoint: Path | None = None  # HNR checkpoint of the 'trained' config (exactly with it)
    dtypes: str = "fp32,bf16"  # comma list: fp32, bf16
    variants: str = "exact,cap8,ert"  # comma list: exact, cap8, ert, dense
    ert_threshold: float = 1e-3  # ert: drop a ray once its transmittance is below this
    ert_round: int = 16  # ert: samples per ray per round
    knn_peers: bool = True  # the neighbour-search rows (radius_knn vs scipy and sklearn)
    # also a training step per config: forward and backward of the exact fp32 render
    train_step: bool = False
    device: str = "cpu"  # torch device: cpu or cuda
    seed: int = 0  # seed of the cloud, the candidates and the random weights
    quick: bool = False  # the small config only, 1 repeat

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.number(
            "--ert-threshold", self.ert_threshold, above=0, below=1, what="a value in (0, 1)"
        )
        for flag, value in (
            ("--ert-round", self.ert_round),
            ("--steps", self.steps),
            ("--candidates", self.candidates),
        ):
            checks.integer(flag, value, minimum=1, wrong_type=ValueError)
        if ("trained" in self.config_names) != (self.checkpoint is not None):
            raise ValueError("--checkpoint: expected exactly when --configs lists 'trained'")
        _ = self.dtype_names, self.variant_names  # reading them checks the comma lists
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"--device: expected cpu or cuda, got {self.device!r}") from exc

    @property
    def config_names(self) -> list[str]:
        """The configs to run (``small`` alone with ``quick``)."""
        return ["small"] if self.quick else comma_list("--configs", self.configs, CONFIGS)

    @property
    def dtype_names(self) -> list[str]:
        """The precisions to run."""
        return comma_list("--dtypes", self.dtypes, DTYPES)

    @property
    def variant_names(self) -> list[str]:
        """The sampling variants, ``exact`` first: the others report their cosine to it."""
        names = comma_list("--variants", self.variants, VARIANTS)
        return sorted(dict.fromkeys(names), key=lambda v: v != "exact")

    @property
    def timed_repeats(self) -> int:
        """Timed renders per row."""
        return 1 if self.quick else self.repeats


class _Workload(NamedTuple):
    """What every row renders: the feature cloud and the candidates' panorama poses."""

    device: torch.device
    cloud: Any
    poses: torch.Tensor
    sizes: dict[str, int]

    @property
    def n_views(self) -> int:
        return int(self.poses.shape[0])


_HEADER = (
    f"{'config':<6} {'dtype':<5} {'variant':<6} {'ms/view':>8} {'iqr':>6} {'min':>7} "
    f"{'samp/ray':>8} "
    f"{'MLP GF/s':>8} {'roof%':>5} {'non-MLP%':>8}  breakdown ms/view"
)


def _start_backend(cfg: ModelBench) -> torch.device:
    """The device of ``cfg``, with torch's threads and Taichi's backend set for it."""
    if cfg.checkpoint is not None and not cfg.checkpoint.is_file():
        raise FileNotFoundError(
            f"--checkpoint: expected an HNR checkpoint file, got {str(cfg.checkpoint)!r}"
        )
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CommandLineError("--device cuda: torch sees no CUDA device")
    torch.set_num_threads(cfg.threads)
    os.environ.setdefault("HNR_TAICHI_ARCH", "cuda" if device.type == "cuda" else "cpu")
    import hnr_taichi as ht

    ht.init("cuda" if device.type == "cuda" else "cpu")
    return device


def _workload(cfg: ModelBench, device: torch.device) -> _Workload:
    """The house cloud of ``cfg.steps`` steps and the poses of ``cfg.candidates`` candidates;
    prints what the run measures."""
    from hnr_taichi.clip import bf16_supported

    cloud, walk = house_cloud(cfg.steps, cfg.seed, device)
    poses = candidate_poses(walk, cfg.candidates, cfg.seed).to(device)
    n_views = poses.shape[0]
    sizes = {
        "cloud_points": len(cloud),
        "candidates": cfg.candidates,
        "views": n_views,
        "rays": n_views * 49,
    }
    print(
        f"hnr-bench model: {device}, {cfg.threads} threads, {cfg.timed_repeats} repeats, "
        f"{len(cloud)} features, {n_views} views ({cfg.candidates} candidates x 12), "
        f"bf16 matrix units: {bf16_supported(device)}",
        flush=True,
    )
    return _Workload(device, cloud, poses, sizes)


def _roofline_row(cfg: ModelBench, device: torch.device, versions: dict) -> dict[str, Any]:
    """The matrix-product roofline of the run's precisions (fp32 always), printed."""
    dtypes = tuple(dict.fromkeys(["fp32", *cfg.dtype_names]))
    roof = matmul_roofline(device, cfg.timed_repeats, dtypes=dtypes)
    print(f"roofline 2048^3 matmul: fp32 {roof['fp32']:.0f} GFLOP/s, bf16 {roof['bf16']:.0f}")
    return {"op": "matmul_2048", "sizes": {"n": 2048}, "gflops": roof, "versions": versions}


def _model_for(cfg: ModelBench, cname: str, variant: str, device: torch.device):
    """The HNR of config ``cname`` for ``variant`` in eval mode, dropout off (the same random
    weights for every variant of a config)."""
    from hnr_taichi.model import HNR, HNRConfig

    overrides: dict[str, Any] = {"dropout": 0.0}
    if variant == "dense":
        overrides["sample_radius"] = 1e3  # keep every sample: no sparse culling
    if cname == "trained":
        model = HNR.load(cfg.checkpoint, map_location=device)
        model_cfg = dataclasses.replace(model.cfg, **overrides)
        if model_cfg != model.cfg:
            state = model.state_dict()
            model = HNR(model_cfg).to(device)
            model.load_state_dict(state)
        return model.eval()
    base = HNRConfig.paper if cname == "paper" else HNRConfig.small
    torch.manual_seed(cfg.seed)  # same weights for every variant
    return HNR(base(**overrides)).to(device).eval()


def _prepare(model, work: _Workload) -> tuple[Any, float]:
    """``model.prepare`` of the cloud and its milliseconds."""
    t0 = time.perf_counter()
    prepared = model.prepare(work.cloud)
    _sync(work.device)
    return prepared, 1e3 * (time.perf_counter() - t0)


def _render_row(
    cfg: ModelBench,
    cname: str,
    variant: str,
    dname: str,
    model,
    prepared,
    grid_ms: float,
    work: _Workload,
    roof: dict[str, float],
    versions: dict,
) -> tuple[Any, dict[str, Any]]:
    """Time the renders of one (config, variant, dtype); returns the last output and its row
    (timing, per-view breakdown, MLP throughput against the roofline, ert's sample counts)."""
    reps = 1 if variant == "dense" else cfg.timed_repeats
    out, st, stages = bench_one(
        model,
        prepared,
        work.poses,
        variant,
        reps,
        work.device,
        ert_threshold=cfg.ert_threshold,
        ert_round=cfg.ert_round,
    )
    n_views = work.n_views
    breakdown = {k: 1e3 * v / n_views for k, v in stages.items()}
    mlp_s = stages.get("mlp", 0.0)
    flops = mlp_flops(model.cfg, out.n_samples, len(work.cloud), n_views * model.cfg.n_regions)
    gflops = flops / mlp_s / 1e9 if mlp_s > 0 else float("nan")
    total_stage = sum(breakdown.values())
    heavy = breakdown.get("mlp", 0.0) + breakdown.get("view_encoder", 0.0)
    non_mlp = (total_stage - heavy) / total_stage if total_stage > 0 else float("nan")
    row = {
        "op": "render_view",
        "config": cname,
        "dtype": dname,
        "variant": variant,
        "sizes": work.sizes,
        **st,
        "ms_per_view": st["median_ms"] / n_views,
        "iqr_ms_per_view": st["iqr_ms"] / n_views,
        "min_ms_per_view": st["min_ms"] / n_views,
        "n_samples": out.n_samples,
        "samples_per_ray": out.n_samples / (n_views * 49),
        "breakdown_ms_per_view": breakdown,
        "mlp_gflops": gflops,
        "mlp_roofline_fraction": gflops / roof[dname],
        "non_mlp_fraction": non_mlp,
        "build_grid_ms": grid_ms,
        "device": str(work.device),
        "threads": cfg.threads,
        "versions": versions,
    }
    if variant == "ert":
        with torch.no_grad():
            kept = model.sample(prepared, work.poses).t.shape[0]
        row.update(
            ert_threshold=cfg.ert_threshold,
            ert_round=cfg.ert_round,
            kept_samples_per_ray=kept / (n_views * 49),
            evaluated_fraction=out.n_samples / kept if kept else float("nan"),
        )
    return out, row


def _cos_outputs(out, ref) -> dict[str, dict[str, float]]:
    """Cosine similarities of two renders' views, regions and rendered features."""
    return {
        "views": _cos(out.views, ref.views),
        "regions": _cos(out.regions, ref.regions),
        "rendered": _cos(out.rendered, ref.rendered),
    }


def _print_render_row(row: dict[str, Any]) -> None:
    """One line of the speed table."""
    parts = " ".join(f"{k} {v:.2f}" for k, v in row["breakdown_ms_per_view"].items() if k != "rays")
    notes = []
    cos = _cos_min(row, "cos_to_fp32")
    if cos is not None:
        notes.append(f"cos(bf16, fp32) views min {cos:.5f}")
    cos = _cos_min(row, "cos_to_exact")
    if cos is not None:
        notes.append(f"cos({row['variant']}, exact) views min {cos:.5f}")
    cos_txt = "".join("  " + n for n in notes)
    print(
        f"{row['config']:<6} {row['dtype']:<5} {row['variant']:<6} {row['ms_per_view']:>8.2f} "
        f"{row['iqr_ms_per_view']:>6.2f} {row['min_ms_per_view']:>7.2f} "
        f"{row['samples_per_ray']:>8.1f} "
        f"{row['mlp_gflops']:>8.0f} {100 * row['mlp_roofline_fraction']:>5.0f} "
        f"{100 * row['non_mlp_fraction']:>8.1f}  {parts}{cos_txt}",
        flush=True,
    )


def _bench_config(
    cfg: ModelBench,
    cname: str,
    work: _Workload,
    roof: dict[str, float],
    versions: dict,
    rows: list[dict[str, Any]],
) -> None:
    """The render rows of config ``cname`` (every variant and dtype), then its neighbour-search
    rows; each row is appended to ``rows`` and ``rows`` rewritten to ``cfg.out``."""
    print(_HEADER)
    exact_out: dict[str, Any] = {}  # dtype -> the exact render's output
    exact_rows: dict[str, dict[str, Any]] = {}  # dtype -> the exact render's row
    exact: tuple[Any, Any] | None = None  # the exact variant's model and prepared cloud
    for variant in cfg.variant_names:
        model = _model_for(cfg, cname, variant, work.device)
        prepared, grid_ms = _prepare(model, work)
        if variant == "exact":
            exact = (model, prepared)
        reference = None
        for dname in cfg.dtype_names:
            model.set_precision(dname)
            out, row = _render_row(
                cfg, cname, variant, dname, model, prepared, grid_ms, work, roof, versions
            )
            if dname == "fp32":
                reference = out
            elif reference is not None:
                row["cos_to_fp32"] = _cos_outputs(out, reference)
            if variant == "exact":
                exact_out[dname], exact_rows[dname] = out, row
            elif dname in exact_out:
                row["cos_to_exact"] = _cos_outputs(out, exact_out[dname])
            rows.append(row)
            atomic_write_json(cfg.out, rows, indent=1)
            _print_render_row(row)
    if cfg.train_step and exact is not None:
        model, prepared = exact
        model.set_precision("fp32")
        st = bench_train_step(model, prepared, work.poses, cfg.timed_repeats, work.device)
        n_views = work.n_views
        row = {
            "op": "train_step",
            "config": cname,
            "dtype": "fp32",
            "ms_per_view": st["median_ms"] / n_views,
            "iqr_ms_per_view": st["iqr_ms"] / n_views,
            "min_ms_per_view": st["min_ms"] / n_views,
            "repeats": st["repeats"],
            "samples_per_ray": st["n_samples"] / (n_views * model.cfg.n_regions),
            "versions": versions,
        }
        rows.append(row)
        atomic_write_json(cfg.out, rows, indent=1)
        print(
            f"{cname:<6} fp32  train  {row['ms_per_view']:8.2f} {row['iqr_ms_per_view']:6.2f} "
            f"{row['min_ms_per_view']:7.2f} {row['samples_per_ray']:8.1f}  forward + backward"
        )
    elif cfg.train_step:
        print(f"training-step row of {cname} skipped: it needs the exact variant")
    if not cfg.knn_peers:
        return
    if exact is None:
        print(f"neighbour search rows of {cname} skipped: they need the exact variant")
        return
    knn_rows = bench_neighbor_search(
        *exact, work.poses, exact_rows, cfg.timed_repeats, cfg.threads, work.device
    )
    for r in knn_rows:
        r.update(config=cname, versions=versions)
    rows.extend(knn_rows)
    atomic_write_json(cfg.out, rows, indent=1)
    print_knn_rows(cname, knn_rows)


def run(cfg: ModelBench, argv: Sequence[str] = ()) -> int:
    """Run the model benchmark of ``cfg``; ``argv`` (the options as typed) goes into the
    markdown report's command line. Returns 0."""
    device = _start_backend(cfg)
    load_start = os.getloadavg()[0]
    versions = machine_versions()
    work = _workload(cfg, device)
    rows: list[dict[str, Any]] = [_roofline_row(cfg, device, versions)]
    for cname in cfg.config_names:
        _bench_config(cfg, cname, work, rows[0]["gflops"], versions, rows)
    atomic_write_json(cfg.out, rows, indent=1)
    print(f"wrote {len(rows)} rows to {cfg.out}")
    if cfg.markdown is not None:
        from .bench_common import write_text

        command = "hnr-bench model " + " ".join(argv)
        load = f"load average {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end"
        write_text(cfg.markdown, markdown_report(rows, command.strip(), load))
        print(f"wrote {cfg.markdown}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``hnr-bench model``: options from :class:`ModelBench`; returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    return run_command("hnr-bench model", ModelBench, lambda cfg: run(cfg, args), args)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
