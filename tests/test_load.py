"""Load: memory stays flat over repeated kernel calls and HNR renders; the stress script runs.

Resident memory is measured after a warm-up (kernels compiled, allocator pools filled) and
after the repeats; the growth must stay below a generous bound (allocator noise is a few MB, a
leak of one small batch per call is tens to hundreds of MB over these repeats).
"""

from __future__ import annotations

import gc
import importlib.util
import json
import os
from pathlib import Path

import pytest
import torch

import hnr_taichi as ht
from hnr_taichi.model import HNR, HNRConfig, candidate_poses, random_feature_cloud
from hnr_taichi.workloads import indoor_cloud

REPO = Path(__file__).resolve().parents[1]
GROWTH_LIMIT_MB = 50.0
_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    """Resident set size in MiB (psutil if installed, else /proc/self/statm)."""
    try:
        import psutil
    except ImportError:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 2**20
    return psutil.Process().memory_info().rss / 2**20


def _growth(step, n_warmup: int, n_calls: int) -> tuple[float, float]:
    """(RSS before, growth in MiB) over ``n_calls`` calls of ``step(i)`` after a warm-up."""
    for i in range(n_warmup):
        step(i)
    gc.collect()
    before = rss_mb()
    for i in range(n_calls):
        step(n_warmup + i)
    gc.collect()
    return before, rss_mb() - before


def _kernel_step():
    """One round of the kernels on small inputs: grid build, radius_knn, sample_rays and packed
    compositing forward + backward on the samples (new random inputs every call)."""
    g = torch.Generator().manual_seed(0)
    points = indoor_cloud(2000, size=(8.0, 8.0, 3.0), n_boxes=4, seed=1)

    def step(i: int) -> None:
        grid = ht.build_hash_grid(points, 0.5)
        queries = torch.rand(512, 3, generator=g) * torch.tensor([8.0, 8.0, 3.0])
        nb = ht.radius_knn(grid, queries, 8, 0.5)
        assert nb.idx.shape == (512, 8)
        o = torch.tensor([3.0, 3.0, 1.2]).expand(64, 3).contiguous()
        s = ht.sample_rays(grid, o, torch.randn(64, 3, generator=g), 0.0, 5.0, 32, 0.5)
        sig = torch.rand(s.t.shape[0], generator=g).requires_grad_()
        val = torch.rand(s.t.shape[0], 8, generator=g).requires_grad_()
        out = ht.composite(sig, val, s.delta, s.ray_indices, s.n_rays, t=s.t)
        (out.values.sum() + out.depth.sum()).backward()
        assert sig.grad is not None and torch.isfinite(sig.grad).all()

    return step


def _assert_flat(step, warm: int, n: int, label: str, record_property) -> None:
    before, growth = _growth(step, warm, n)
    record_property("rss_before_mb", round(before, 1))
    record_property("rss_growth_mb", round(growth, 2))
    print(f"{label} x{n}: RSS {before:.1f} MiB, growth {growth:+.2f} MiB")
    assert growth < GROWTH_LIMIT_MB


@pytest.mark.parametrize("n_calls", [200, pytest.param(1000, marks=pytest.mark.slow)])
def test_kernel_memory_stays_flat(n_calls, record_property):
    _assert_flat(_kernel_step(), 30, n_calls, "kernels", record_property)


def _render_step():
    torch.manual_seed(0)
    model = HNR(HNRConfig.small(n_samples=24, dropout=0.0, feature_dim=64)).eval()
    cloud = random_feature_cloud(1500, dim=64, size=(8.0, 8.0, 3.0), n_boxes=4, seed=2)
    poses = candidate_poses([[2.0, 2.0, 0.0], [4.0, 3.0, 0.0]], n_views=2)

    def step(i: int) -> None:
        with torch.no_grad():
            out = model.render(cloud, poses)
        assert torch.isfinite(out.views).all()

    return step


@pytest.mark.parametrize("n_renders", [30, pytest.param(100, marks=pytest.mark.slow)])
def test_hnr_render_memory_stays_flat(n_renders, record_property):
    _assert_flat(_render_step(), 5, n_renders, "HNR renders", record_property)


def test_stress_script_smoke(tmp_path):
    spec = importlib.util.spec_from_file_location("stress", REPO / "scripts" / "stress.py")
    stress = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stress)
    out = tmp_path / "stress.json"
    argv = ["--targets", "composite", "radius_knn", "--start", "4", "--max-batch", "16"]
    assert stress.main([*argv, "--max-mb", "100000", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert [t["op"] for t in report["targets"]] == ["composite", "radius_knn"]
    for t in report["targets"]:
        assert t["largest_batch"] == 16 and [r["batch"] for r in t["rows"]] == [4, 8, 16]
        assert t["peak_rss_mb"] > 0 and "max_batch" in t["stopped_because"]
    # a limit below the current resident memory stops at the first batch
    stopped = stress.stress_target(
        "composite", start=4, max_batch=64, limit_bytes=1, max_seconds=60.0, log=lambda s: None
    )
    assert stopped["largest_batch"] == 4 and "limit" in stopped["stopped_because"]
    assert not list(tmp_path.glob(".*.tmp"))
