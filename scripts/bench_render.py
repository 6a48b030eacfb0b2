"""Benchmark: a 12-view 224 x 224 RGB-D panorama of a 6-room house (one batched raycast call).

Writes JSON rows (one per configuration) and prints them. Target: <= 60 ms on 2 CPU cores.
Each row also has the process CPU time per call and the 1-minute load average: on a shared
machine the wall-clock figure includes time spent waiting for a core.

    python scripts/bench_render.py --repeats 30 --out outputs/bench_render.json
"""

# No ``from __future__ import annotations``: the settings' annotations stay resolvable when this
# file runs as a module that sys.modules does not hold (as tests/test_load.py runs stress.py).
import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from hnr_taichi import geometry
from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_bytes
from hnr_taichi.world import World


def _time(fn, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and process CPU milliseconds ``[repeats]`` of ``fn()``."""
    wall, cpu = [], []
    for _ in range(repeats):
        c, t = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return np.asarray(wall) * 1e3, np.asarray(cpu) * 1e3


def _row(base: dict, op: str, runs: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    ms = np.concatenate([w for w, _ in runs])
    cpu = np.concatenate([c for _, c in runs])
    return {
        **base,
        "op": op,
        "median_ms": round(float(np.median(ms)), 2),
        "p10_ms": round(float(np.percentile(ms, 10)), 2),
        "p90_ms": round(float(np.percentile(ms, 90)), 2),
        "min_ms": round(float(ms.min()), 2),
        "cpu_median_ms": round(float(np.median(cpu)), 2),
        "n": len(ms),
    }


@dataclass(frozen=True)
class BenchRender:
    """A 12-view RGB-D panorama of a generated house (one batched raycast call): wall-clock and
    process CPU milliseconds per call, averaged over agent positions; JSON rows, one per
    configuration."""

    seed: int = 1  # house seed (and of the agent positions)
    rooms: int = 6  # rooms of the house (2-8)
    resolution: int = 224  # side of each of the 12 views, pixels
    repeats: int = 30  # timed calls per row, spread over the positions
    positions: int = 5  # agent positions to average over
    out: Path = Path("outputs/bench_render.json")  # JSON lines, one row each (written atomically)

    def __post_init__(self) -> None:
        for name, minimum in (("resolution", 1), ("repeats", 1), ("positions", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
                raise ValueError(f"--{name}: expected an int >= {minimum}, got {v!r}")
        r = self.rooms
        if isinstance(r, bool) or not isinstance(r, int) or not 2 <= r <= 8:
            raise ValueError(f"--rooms: expected an int from 2 to 8, got {self.rooms!r}")


def run(cfg: BenchRender) -> int:
    """Time the renders of ``cfg``, write and print the rows; returns 0."""
    t0 = time.perf_counter()
    world = World.from_seed(cfg.seed, cfg.rooms)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(cfg.seed)
    points = world.sample_navigable_point(rng, cfg.positions)
    res = cfg.resolution
    world.render_panorama(points[0], 0.0, res)  # warm-up (ray-direction cache, BVH touch)
    poses = [geometry.panorama_poses(p, 0.0).numpy() for p in points]
    base = {
        "house_seed": cfg.seed,
        "rooms": cfg.rooms,
        "n_faces": world.mesh.n_faces,
        "n_views": 12,
        "resolution": res,
        "n_rays": 12 * res * res,
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "open3d": o3d.__version__,
        "numpy": np.__version__,
        "trimesh": trimesh.__version__,
        "python": platform.python_version(),
        "world_build_s": round(build_s, 3),
    }
    rows = []
    reps = max(1, cfg.repeats // cfg.positions)
    for name, ids in (("render_panorama", True), ("render_panorama_no_ids", False)):
        runs = [
            _time(lambda p=p, ids=ids: world.renderer.render(p, res, res, ids=ids), reps)
            for p in poses
        ]
        rows.append(_row(base, name, runs))
    # the raycast alone (open3d cast_rays on the prepared rays)
    rays = []
    for p in poses:
        o, d = geometry.camera_rays(p, res, res)
        rays.append(np.concatenate([o.numpy(), d.numpy()], -1).reshape(-1, 6).astype(np.float32))
    rows.append(
        _row(
            base, "cast_rays_only", [_time(lambda r=r: world.renderer._cast(r), reps) for r in rays]
        )
    )
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(cfg.out, ("\n".join(json.dumps(r) for r in rows) + "\n").encode())
    for r in rows:
        print(
            f"{r['op']:<24} median {r['median_ms']:7.2f} ms  (min {r['min_ms']:.2f}, "
            f"p10 {r['p10_ms']:.2f}, p90 {r['p90_ms']:.2f}, n={r['n']}; "
            f"process CPU {r['cpu_median_ms']:.2f} ms)"
        )
    print(
        f"{base['n_rays']} rays, {base['n_faces']} faces, load avg {base['load_avg_1min']}; "
        f"rows written to {cfg.out}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Options from :class:`BenchRender`; returns the exit status (0; 2 for a bad value)."""
    return run_command("bench_render.py", BenchRender, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
