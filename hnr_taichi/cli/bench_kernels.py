"""Kernel benchmark (``hnr-bench kernels``): the ops against peers on HNR-shaped workloads.

Writes JSON rows (op, workload, sizes, backend, versions, median and spread over repeats,
first-call time separately, agreement with the peer) and prints a table. CPU backend; the
thread count is fixed (default 2) for Taichi, torch, scipy and open3d alike.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_json
from hnr_taichi.provenance import machine_versions

from .bench_common import (
    ReportOptions,
    agree,
    ckdtree_query,
    sklearn_neighbors,
    sklearn_query,
    time_call,
    write_text,
)


class Bench:
    def __init__(self, repeats: int, threads: int):
        self.rows: list[dict] = []
        self.repeats = repeats
        self.threads = threads
        self.versions = machine_versions()
        self._bandwidth: tuple[dict[str, float], int, float] | None = None

    def add(self, op: str, workload: str, method: str, sizes: dict, timing: dict, **extra) -> dict:
        row = {
            "op": op,
            "workload": workload,
            "method": method,
            "sizes": sizes,
            "backend": "cpu",
            "threads": self.threads,
            **timing,
            **extra,
            "versions": self.versions,
        }
        self.rows.append(row)
        ratio = extra.get("agree")
        note = f" agree={ratio:.4f}" if ratio is not None else ""
        print(
            f"{op:<14} {workload:<22} {method:<28} {timing['median_ms']:>10.2f} ms "
            f"(iqr {timing['iqr_ms']:.2f}, first {timing['first_call_ms']:.1f}){note}",
            flush=True,
        )
        return row


def _ray_queries(origins, directions, n_samples, far=10.0):
    from hnr_taichi.ops.sampling import sample_times

    t = sample_times(0.0, far, n_samples, dtype=origins.dtype, device=origins.device)
    return (origins[:, None] + t[None, :, None] * directions[:, None]).reshape(-1, 3).contiguous()


def bench_knn(
    b: Bench,
    name: str,
    pts: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    radius: float,
    *,
    cell: float,
    peers: bool,
    sklearn_peer: bool,
    ref_subset: int,
) -> None:
    import hnr_taichi as ht
    from hnr_taichi import reference

    sizes = {
        "n_points": pts.shape[0],
        "n_queries": queries.shape[0],
        "k": k,
        "radius": radius,
        "cell_size": cell,
    }
    grid = ht.build_hash_grid(pts, cell)
    ours = ht.radius_knn(grid, queries, k, radius)
    ours_idx = ours.idx.numpy()
    b.add(
        "build_hash_grid",
        name,
        "taichi",
        sizes,
        time_call(lambda: ht.build_hash_grid(pts, cell), b.repeats),
    )
    b.add(
        "radius_knn",
        name,
        "taichi query",
        sizes,
        time_call(lambda: ht.radius_knn(grid, queries, k, radius), b.repeats),
    )
    total = b.add(
        "radius_knn",
        name,
        "taichi build+query",
        sizes,
        time_call(
            lambda: ht.radius_knn(ht.build_hash_grid(pts, cell), queries, k, radius), b.repeats
        ),
        layout=grid.layout,
    )
    # launch overhead: the same calls on 8 points and 8 queries
    tiny_p, tiny_q = pts[:8].contiguous(), queries[:8].contiguous()
    launch = b.add(
        "radius_knn",
        f"{name} (launch overhead)",
        "taichi build+query, 8 points and 8 queries",
        {**sizes, "n_points": 8, "n_queries": 8},
        time_call(
            lambda: ht.radius_knn(ht.build_hash_grid(tiny_p, cell), tiny_q, k, radius),
            max(b.repeats, 25),
        ),
    )
    tcopy, copy_bytes, gbs = memory_bandwidth(b, "radius_knn")
    moved = knn_bytes(pts.shape[0], queries.shape[0], k, pts.element_size())
    scale = moved / copy_bytes
    floor = b.add(
        "radius_knn",
        name,
        f"bytes-moved floor of build+query ({moved / 1e6:.1f} MB)",
        {**sizes, "bytes": moved},
        {key: v * scale if key.endswith("_ms") else v for key, v in tcopy.items()},
        bandwidth_gbs=gbs,
    )
    total.update(
        floor_ms=floor["median_ms"],
        over_floor=total["median_ms"] / floor["median_ms"],
        launch_overhead_ms=launch["median_ms"],
    )
    if not peers:
        return
    from scipy.spatial import cKDTree

    pn, qn = pts.numpy().astype(np.float64), queries.numpy().astype(np.float64)

    def ckd():
        return ckdtree_query(cKDTree(pn), qn, k, radius, b.threads)

    i, _ = ckd()
    row = b.add(
        "radius_knn",
        name,
        "scipy cKDTree build+query",
        sizes,
        time_call(ckd, b.repeats),
        agree=agree(ours_idx, i),
    )
    row["speedup_taichi"] = row["median_ms"] / total["median_ms"]
    tree = cKDTree(pn)
    b.add(
        "radius_knn",
        name,
        "scipy cKDTree query",
        sizes,
        time_call(lambda: ckdtree_query(tree, qn, k, radius, b.threads), b.repeats),
    )
    try:
        import open3d as o3d

        p3 = o3d.core.Tensor(pts.numpy())
        q3 = o3d.core.Tensor(queries.numpy())

        def o3d_run():
            nns = o3d.core.nns.NearestNeighborSearch(p3)
            nns.hybrid_index(radius)
            return nns.hybrid_search(q3, radius, k)

        oi = o3d_run()[0].numpy().astype(np.int64)
        row = b.add(
            "radius_knn",
            name,
            "open3d hybrid build+query",
            sizes,
            time_call(o3d_run, max(1, b.repeats // 2)),
            agree=agree(ours_idx, oi),
        )
        row["speedup_taichi"] = row["median_ms"] / total["median_ms"]
    except Exception as exc:  # pragma: no cover - reporting only
        print(f"open3d peer skipped: {exc}", file=sys.stderr)
    if sklearn_peer:
        try:

            def skl():
                return sklearn_query(sklearn_neighbors(pn, k, b.threads), qn, radius)[0]

            si = skl()
            row = b.add(
                "radius_knn",
                name,
                "sklearn kd_tree build+query",
                sizes,
                time_call(skl, 1),
                agree=agree(ours_idx, si),
            )
            row["speedup_taichi"] = row["median_ms"] / total["median_ms"]
        except Exception as exc:  # pragma: no cover
            print(f"sklearn peer skipped: {exc}", file=sys.stderr)
    sub = queries[:ref_subset]
    ref = reference.radius_knn(pts, sub, k, radius)
    tref = time_call(lambda: reference.radius_knn(pts, sub, k, radius), 1)
    b.add(
        "radius_knn",
        name,
        f"torch reference ({len(sub)} queries)",
        {**sizes, "n_queries": len(sub)},
        tref,
        agree=agree(ours_idx[: len(sub)], ref.idx.numpy()),
    )


def memory_bandwidth(b: Bench, op: str) -> tuple[dict[str, float], int, float]:
    """The timing of a torch copy of a 128 MiB tensor, its bytes (read + written) and GB/s,
    measured once per run (a row under ``op`` the first time)."""
    if b._bandwidth is not None:
        return b._bandwidth
    src = torch.rand(32 * 2**20)
    dst = torch.empty_like(src)
    copy_bytes = 2 * src.numel() * src.element_size()
    tcopy = time_call(lambda: dst.copy_(src), b.repeats)
    gbs = copy_bytes / (tcopy["median_ms"] * 1e-3) / 1e9
    b.add(
        op,
        "memory bandwidth",
        f"torch copy of a {copy_bytes // 2**21} MiB tensor (bytes read + written)",
        {"bytes": copy_bytes},
        tcopy,
        bandwidth_gbs=gbs,
    )
    b._bandwidth = (tcopy, copy_bytes, gbs)
    return b._bandwidth


def knn_bytes(n_points: int, n_queries: int, k: int, elem: int) -> int:
    """Bytes that a build + query must move at least: the points and queries read once, the
    sorted points written once, and the results (int64 index, distance per neighbour, int64
    count per query) written once."""
    return n_points * 3 * elem * 2 + n_queries * (3 * elem + k * (8 + elem) + 8)


def bench_knn_batched(
    b: Bench, name: str, clouds: list[torch.Tensor], queries: list[torch.Tensor], k: int,
    radius: float, cell: float,
) -> None:  # fmt: skip
    """One build and one query launch for a batch of clouds against a build and a query per
    cloud (the environments of a training batch, each with its own feature cloud)."""
    import hnr_taichi as ht
    from hnr_taichi import reference

    n_b = len(clouds)
    plen = torch.tensor([len(c) for c in clouds])
    qlen = torch.tensor([len(q) for q in queries])
    pad_p = torch.zeros(n_b, int(plen.max()), 3)
    pad_q = torch.zeros(n_b, int(qlen.max()), 3)
    for i, (c, q) in enumerate(zip(clouds, queries, strict=True)):
        pad_p[i, : len(c)], pad_q[i, : len(q)] = c, q
    sizes = {
        "batch": n_b,
        "n_points": int(plen.sum()),
        "n_queries": int(qlen.sum()),
        "k": k,
        "radius": radius,
        "cell_size": cell,
    }

    def per_cloud():
        return [
            ht.radius_knn(ht.build_hash_grid(c, cell), q, k, radius)
            for c, q in zip(clouds, queries, strict=True)
        ]

    def batched():
        grid = ht.build_batched_grid(pad_p, cell, plen)
        return ht.radius_knn_batched(grid, pad_q, k, radius, qlen)

    out = batched()
    ref = reference.radius_knn_batched(pad_p[:2], pad_q[:2], k, radius, plen[:2], qlen[:2])
    same = agree(out.idx[:2].reshape(-1, k).numpy(), ref.idx.reshape(-1, k).numpy())
    loop = b.add(
        "radius_knn", name, f"taichi {n_b} x (build+query)", sizes, time_call(per_cloud, b.repeats)
    )
    row = b.add(
        "radius_knn",
        name,
        "taichi batched build+query (one launch each)",
        sizes,
        time_call(batched, b.repeats),
        agree=same,
    )
    loop["speedup_taichi"] = loop["median_ms"] / row["median_ms"]


def composite_bytes(
    n: int, n_rays: int, c: int, elem: int, index_elem: int, grads: tuple[str, ...]
) -> dict[str, int]:
    """Bytes that compositing forward + backward must read and write at least: every input
    and output once (the backward re-reads what it needs), no scratch traffic. ``grads``
    names the per-ray outputs that get upstream gradients (here values and depth)."""
    per_ray = len(grads) + (c - 1 if "values" in grads else 0)
    fwd = n * (3 * elem + c * elem + index_elem) + n * 2 * elem + n_rays * (c + 2) * elem
    # backward: values (if values get a gradient), deltas, t, weights, transmittance in;
    # d_sigma, d_values out; the upstream per-ray gradients in
    bwd = n * (4 * elem + c * elem) + n * (1 + c) * elem + n_rays * per_ray * elem
    return {"forward": fwd, "backward": bwd, "total": fwd + bwd}


def bench_composite(b: Bench, n_rays: int, n_samples: int, c: int) -> None:
    import hnr_taichi as ht
    from hnr_taichi import reference

    def inputs(n_rays: int, n_samples: int, seed: int):
        g = torch.Generator().manual_seed(seed)
        n = n_rays * n_samples
        ri = torch.arange(n_rays).repeat_interleave(n_samples)
        sig = (torch.rand(n, generator=g) * 2).requires_grad_()
        val = torch.rand(n, c, generator=g).requires_grad_()
        delta = torch.full((n,), 10.0 / n_samples)
        t = torch.arange(n_samples, dtype=torch.float32).repeat(n_rays) * (10.0 / n_samples)
        up = torch.rand(n_rays, c, generator=g)
        return sig, val, delta, ri, n_rays, t, up

    def fwd(fn, x):
        sig, val, delta, ri, n_r, t, _ = x
        with torch.no_grad():
            return fn(sig, val, delta, ri, n_r, t=t)

    def fwd_bwd(fn, x):
        sig, val, delta, ri, n_r, t, up = x
        out = fn(sig, val, delta, ri, n_r, t=t)
        torch.autograd.grad((out.values * up).sum() + out.depth.sum(), (sig, val))

    x = inputs(n_rays, n_samples, 0)
    n = n_rays * n_samples
    sizes = {"n_rays": n_rays, "n_samples": n, "c": c}
    workload = f"packed {n // 2**20}M" if n >= 2**20 else f"packed {n // 2**10}k"
    a = fwd(ht.composite, x).values
    r = fwd(reference.composite, x).values
    err = float((a - r).abs().max())
    rows = {}
    for label, fn in (("taichi", ht.composite), ("torch reference", reference.composite)):
        rows[(label, "fwd")] = b.add(
            "composite",
            workload,
            f"{label} forward",
            sizes,
            time_call(lambda fn=fn: fwd(fn, x), b.repeats),
            max_abs_diff=err,
        )
        rows[(label, "fb")] = b.add(
            "composite",
            workload,
            f"{label} forward+backward",
            sizes,
            time_call(lambda fn=fn: fwd_bwd(fn, x), b.repeats),
        )
    for key in ("fwd", "fb"):
        rows[("torch reference", key)]["speedup_taichi"] = (
            rows[("torch reference", key)]["median_ms"] / rows[("taichi", key)]["median_ms"]
        )
    # launch overhead: the same calls on 2 rays of 4 samples
    tiny = inputs(2, 4, 1)
    tiny_sizes = {"n_rays": 2, "n_samples": 8, "c": c}
    launch = {}
    for key, label, fn in (("fwd", "forward", fwd), ("fb", "forward+backward", fwd_bwd)):
        launch[key] = b.add(
            "composite",
            "packed 8 (launch overhead)",
            f"taichi {label}",
            tiny_sizes,
            time_call(lambda fn=fn: fn(ht.composite, tiny), max(b.repeats, 25)),
        )
    # bytes-moved floor: the bytes forward + backward must move over the bandwidth of a
    # torch copy of a large tensor (bytes read + written), measured in this run
    tcopy, copy_bytes, gbs = memory_bandwidth(b, "composite")
    moved = composite_bytes(n, n_rays, c, 4, x[3].element_size(), ("values", "depth"))
    scale = moved["total"] / copy_bytes
    floor = b.add(
        "composite",
        workload,
        f"bytes-moved floor of forward+backward ({moved['total'] / 1e6:.1f} MB)",
        {**sizes, "bytes": moved["total"]},
        {k: v * scale if k.endswith("_ms") else v for k, v in tcopy.items()},
        bandwidth_gbs=gbs,
        bytes_forward=moved["forward"],
        bytes_backward=moved["backward"],
    )
    fb = rows[("taichi", "fb")]
    floor["speedup_taichi"] = floor["median_ms"] / fb["median_ms"]
    fb.update(
        floor_ms=floor["median_ms"],
        over_floor=fb["median_ms"] / floor["median_ms"],
        launch_overhead_ms=launch["fb"]["median_ms"],
    )
    rows[("taichi", "fwd")]["launch_overhead_ms"] = launch["fwd"]["median_ms"]
    print(
        f"composite: forward+backward {fb['median_ms']:.2f} ms = "
        f"{fb['over_floor']:.2f}x its bytes-moved floor ({moved['total'] / 1e6:.1f} MB at "
        f"{gbs:.1f} GB/s = {floor['median_ms']:.2f} ms); launch overhead (2 x 4 samples) "
        f"forward {launch['fwd']['median_ms']:.2f} ms, forward+backward "
        f"{launch['fb']['median_ms']:.2f} ms; torch reference / taichi "
        f"{rows[('torch reference', 'fb')]['speedup_taichi']:.2f}x",
        flush=True,
    )


def bench_sparse(b: Bench, pts: torch.Tensor, mlp_dtype: torch.dtype) -> None:
    """One 7 x 7 future view: sparse vs dense sampling, neighbours and the paper's MLP."""
    import hnr_taichi as ht
    from hnr_taichi import workloads

    o, d = workloads.panorama_rays(n_views=1, grid=7, position=(2.5, 2.5, 1.25))
    grid = ht.build_hash_grid(pts, 1.0)
    sizes = {
        "n_points": pts.shape[0],
        "n_rays": 49,
        "n_samples_per_ray": 256,
        "k": 4,
        "radius": 1.0,
    }
    s = ht.sample_rays(grid, o, d, 0.0, 10.0, 256, 1.0)
    kept = s.t.shape[0]
    dense_q = _ray_queries(o, d, 256)
    frac = kept / dense_q.shape[0]

    def sparse():
        ss = ht.sample_rays(grid, o, d, 0.0, 10.0, 256, 1.0)
        return ht.radius_knn(grid, ss.positions, 4, 1.0)

    def dense():
        return ht.radius_knn(grid, dense_q, 4, 1.0)

    tsp = b.add(
        "sparse_sampling",
        "one 7x7 view",
        "sample_rays + radius_knn (sparse)",
        sizes,
        time_call(sparse, b.repeats),
        kept_samples=kept,
        kept_fraction=frac,
    )
    tde = b.add(
        "sparse_sampling",
        "one 7x7 view",
        "radius_knn on all samples (dense)",
        sizes,
        time_call(dense, b.repeats),
        kept_samples=dense_q.shape[0],
        kept_fraction=1.0,
    )
    tde["slowdown_vs_sparse"] = tde["median_ms"] / tsp["median_ms"]
    # downstream: the paper's MLP_feature (4 x 512 -> 512, 8 hidden layers of 512, 513 out)
    layers: list[torch.nn.Module] = [torch.nn.Linear(2048, 512), torch.nn.LayerNorm(512)]
    for _ in range(8):
        layers += [torch.nn.Linear(512, 512), torch.nn.ReLU()]
    layers.append(torch.nn.Linear(512, 513))
    mlp = torch.nn.Sequential(*layers).eval()
    for label, n in (("sparse", kept), ("dense", dense_q.shape[0])):
        x = torch.randn(n, 2048)

        def run(x=x):
            with (
                torch.no_grad(),
                torch.autocast("cpu", dtype=mlp_dtype, enabled=mlp_dtype != torch.float32),
            ):
                return mlp(x)

        row = b.add(
            "sparse_sampling",
            "one 7x7 view",
            f"paper MLP_feature on {label} samples",
            {**sizes, "mlp_rows": n, "mlp_dtype": str(mlp_dtype)},
            time_call(run, max(2, b.repeats // 2)),
        )
        if label == "sparse":
            mlp_sparse = row
        else:
            row["slowdown_vs_sparse"] = row["median_ms"] / mlp_sparse["median_ms"]
            whole_sparse = tsp["median_ms"] + mlp_sparse["median_ms"]
            whole_dense = tde["median_ms"] + row["median_ms"]
            b.rows.append(
                {
                    "op": "sparse_sampling",
                    "workload": "one 7x7 view",
                    "method": "summary: sampling + neighbours + MLP",
                    "sparse_ms": whole_sparse,
                    "dense_ms": whole_dense,
                    "dense_over_sparse": whole_dense / whole_sparse,
                    "kept_fraction": frac,
                    "versions": b.versions,
                }
            )
            print(
                f"sparse sampling: kept {kept}/{dense_q.shape[0]} samples ({100 * frac:.1f} %), "
                f"view {whole_sparse:.1f} ms sparse vs {whole_dense:.1f} ms dense "
                f"({whole_dense / whole_sparse:.1f}x)",
                flush=True,
            )


_COMPILE_SCRIPT = r"""
import json, time, torch
torch.set_num_threads({threads})
t0 = time.perf_counter()
import hnr_taichi as ht
ht.init('cpu')
times = {{'import_init_s': time.perf_counter() - t0}}
pts = torch.rand(1000, 3)
def clock(name, fn):
    t = time.perf_counter(); fn(); times[name] = time.perf_counter() - t
g = None
def build():
    global g
    g = ht.build_hash_grid(pts, 0.2)
clock('build_hash_grid_s', build)
clock('radius_knn_s', lambda: ht.radius_knn(g, torch.rand(100, 3), 4, 0.2))
o, d = torch.rand(4, 3), torch.rand(4, 3) + 0.1
clock('sample_rays_s', lambda: ht.sample_rays(g, o, d, 0.0, 1.0, 16, 0.2))
s = torch.rand(8, requires_grad=True)
def comp():
    ri = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2])
    out = ht.composite(s, torch.rand(8, 3), torch.full((8,), 0.1), ri, 3)
    out.values.sum().backward()
clock('composite_fwd_bwd_s', comp)
print(json.dumps(times))
"""


def bench_compile(b: Bench) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, HNR_TAICHI_CACHE=tmp, HNR_TAICHI_ARCH="cpu")
        script = _COMPILE_SCRIPT.format(threads=b.threads)
        for label in ("cold (empty offline cache)", "second process (offline cache)"):
            res = subprocess.run(
                [sys.executable, "-c", script], env=env, capture_output=True, text=True
            )
            if res.returncode != 0:
                print(res.stderr, file=sys.stderr)
                continue
            times = json.loads(res.stdout.strip().splitlines()[-1])
            b.rows.append(
                {
                    "op": "compile",
                    "workload": "first call of each op",
                    "method": label,
                    **times,
                    "versions": b.versions,
                }
            )
            print(
                f"compile {label}: " + ", ".join(f"{k} {v:.2f}" for k, v in times.items()),
                flush=True,
            )


Part = Literal["knn", "composite", "sparse", "compile"]
PARTS: tuple[Part, ...] = ("knn", "composite", "sparse", "compile")
#: ``--only knn --only composite``: one part per ``--only`` (tyro would take ``--only knn sparse``)
Parts = Annotated[tuple[Part, ...], tyro.conf.UseAppendAction]


@dataclass(frozen=True)
class KernelBench(ReportOptions):
    """The ops against peers on HNR-shaped workloads: JSON rows (median and spread over
    repeats, first call apart, agreement with the peer) and a table. CPU backend; the thread
    count is the same for Taichi, torch, scipy and open3d."""

    out: Path = Path("outputs/bench_kernels.json")  # JSON rows (written atomically)
    repeats: int | None = None  # timed repeats per row (None: 3 with --quick, else 9)
    quick: bool = False  # small sizes, few repeats (about a minute)
    only: Parts = ()  # run only this part (none given: every part)

    def __post_init__(self) -> None:
        super().__post_init__()
        bad = [p for p in self.only if p not in PARTS]
        if bad:
            raise ValueError(f"--only: expected parts among {PARTS}, got {bad}")

    @property
    def timed_repeats(self) -> int:
        """``repeats``, or its default."""
        return self.repeats or (3 if self.quick else 9)

    @property
    def parts(self) -> set[str]:
        """The parts to run."""
        return set(self.only or PARTS)


def run(cfg: KernelBench, argv: Sequence[str] = ()) -> int:
    """Run the kernel benchmark of ``cfg``; ``argv`` (the options as typed) goes into the
    markdown report's command line. Returns 0."""
    os.environ.setdefault("HNR_TAICHI_ARCH", "cpu")
    torch.set_num_threads(cfg.threads)
    os.environ["OMP_NUM_THREADS"] = str(cfg.threads)
    import hnr_taichi as ht
    from hnr_taichi import workloads

    ht.init("cpu")
    quick, repeats, parts = cfg.quick, cfg.timed_repeats, cfg.parts
    load_start = os.getloadavg()[0]
    b = Bench(repeats, cfg.threads)
    print(f"hnr-bench: cpu, {cfg.threads} threads, {repeats} repeats, quick={quick}", flush=True)
    if "knn" in parts:
        o12, d12 = workloads.panorama_rays(n_views=12, grid=7)
        q_feat = _ray_queries(o12, d12, 256)
        sizes = [10_000] if quick else [10_000, 100_000]
        for n in sizes:
            pts = workloads.indoor_cloud(n, seed=0)
            bench_knn(
                b,
                f"feature cloud {n // 1000}k",
                pts,
                q_feat,
                4,
                1.0,
                cell=1.0,
                peers=True,
                sklearn_peer=not quick,
                ref_subset=256 if quick else 512,
            )
        n_rgb = 100_000 if quick else 1_000_000
        n_rays = 512 if quick else 4096
        o, d = workloads.random_rays(n_rays, seed=1)
        bench_knn(
            b,
            f"RGB cloud {n_rgb // 1000}k",
            workloads.indoor_cloud(n_rgb, seed=2),
            _ray_queries(o, d, 256),
            16,
            0.2,
            cell=0.2,
            peers=True,
            sklearn_peer=False,
            ref_subset=64 if quick else 128,
        )
        # a training batch: 16 environments, each its own 3,000-point feature cloud and the
        # samples of 4 x 12 future views of 7 x 7 rays
        n_env = 4 if quick else 16
        o48, d48 = workloads.panorama_rays(n_views=48, grid=7)
        q48 = _ray_queries(o48, d48, 16)
        bench_knn_batched(
            b,
            f"{n_env} feature clouds 3k",
            [workloads.indoor_cloud(3000, seed=10 + e) for e in range(n_env)],
            [q48 + 0.01 * e for e in range(n_env)],
            4,
            1.0,
            1.0,
        )
    if "composite" in parts:
        bench_composite(b, 512 if quick else 4096, 256, 3)
    if "sparse" in parts:
        from hnr_taichi.clip import bf16_supported

        dtype = torch.bfloat16 if bf16_supported() else torch.float32
        bench_sparse(b, workloads.indoor_cloud(10_000 if quick else 100_000, seed=0), dtype)
    if "compile" in parts:
        bench_compile(b)
    atomic_write_json(cfg.out, b.rows, indent=1)
    print(f"wrote {len(b.rows)} rows to {cfg.out}")
    if cfg.markdown is not None:
        command = "hnr-bench kernels " + " ".join(argv)
        load = f"load average {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end"
        write_text(cfg.markdown, markdown_report(b.rows, command.strip(), load))
        print(f"wrote {cfg.markdown}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``hnr-bench kernels``: options from :class:`KernelBench`; returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    return run_command("hnr-bench kernels", KernelBench, lambda cfg: run(cfg, args), args)


def markdown_report(rows: list[dict], command: str, machine_note: str = "") -> str:
    """The benchmark rows as markdown: timing tables per op, then speed-up ratios."""
    v = rows[0]["versions"] if rows else {}
    lines = [
        "# Kernel benchmark",
        "",
        f"Made by `{command}` (CPU backend, {rows[0].get('threads', '?') if rows else '?'} "
        f"threads; torch {v.get('torch')}, taichi {v.get('taichi')}, scipy {v.get('scipy')}, "
        f"open3d {v.get('open3d')}; {v.get('cpu')}{'; ' + machine_note if machine_note else ''})."
        " Medians over repeats; first calls (compilation "
        "included) apart. Timings on a shared machine vary by tens of percent between runs:",
        "compare the ratios within one run.",
        "",
        "| op | workload | method | median ms | iqr ms | first call ms | agrees | peer / taichi |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if "median_ms" not in r:
            continue
        agree = f"{r['agree']:.4f}" if "agree" in r else ""
        ratio = f"{r['speedup_taichi']:.2f}x" if "speedup_taichi" in r else ""
        lines.append(
            f"| {r['op']} | {r['workload']} | {r['method']} | {r['median_ms']:.2f} | "
            f"{r['iqr_ms']:.2f} | {r['first_call_ms']:.1f} | {agree} | {ratio} |"
        )
    for r in rows:
        if r.get("method", "").startswith("summary"):
            lines += [
                "",
                f"Sparse sampling, one 7 x 7 view: {100 * r['kept_fraction']:.1f} % of the "
                f"samples kept; sampling + neighbours + the paper's MLP_feature take "
                f"{r['sparse_ms']:.1f} ms sparse vs {r['dense_ms']:.1f} ms dense "
                f"({r['dense_over_sparse']:.2f}x).",
            ]
    compile_rows = [r for r in rows if r.get("op") == "compile"]
    if compile_rows:
        lines += [
            "",
            "| compile | " + " | ".join(k for k in compile_rows[0] if k.endswith("_s")) + " |",
        ]
        lines.append("|---|" + "---:|" * sum(1 for k in compile_rows[0] if k.endswith("_s")))
        for r in compile_rows:
            vals = " | ".join(f"{r[k]:.2f}" for k in r if k.endswith("_s"))
            lines.append(f"| {r['method']} | {vals} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
