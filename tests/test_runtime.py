"""Runtime selection and the offline cache."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hnr_taichi.kernels import _runtime


def test_resolve_arch_order(monkeypatch):
    monkeypatch.setenv("HNR_TAICHI_ARCH", "vulkan")
    assert _runtime.resolve_arch("cpu") == "cpu"  # the argument wins
    assert _runtime.resolve_arch(None) == "vulkan"  # then the environment
    monkeypatch.delenv("HNR_TAICHI_ARCH")
    expected = "cuda" if _runtime.torch.cuda.is_available() else "cpu"
    assert _runtime.resolve_arch(None) == expected


def test_bad_arch_names(monkeypatch):
    with pytest.raises(ValueError, match=r"arch: expected one of .*got 'tpu'"):
        _runtime.resolve_arch("tpu")
    monkeypatch.setenv("HNR_TAICHI_ARCH", "gpu9")
    with pytest.raises(ValueError, match=r"arch: .*'gpu9'"):
        _runtime.resolve_arch(None)


def test_reinit_with_other_arch_is_refused():
    import hnr_taichi

    assert hnr_taichi.init("cpu") == "cpu"
    assert hnr_taichi.init() == "cpu"  # no argument: keep the current one
    with pytest.raises(RuntimeError, match="already initialised"):
        hnr_taichi.init("vulkan")


_SCRIPT = """
import torch
import hnr_taichi as ht
ht.init('cpu')
g = ht.build_hash_grid(torch.rand(100, 3), 0.3)
ht.radius_knn(g, torch.rand(10, 3), 4, 0.3)
ht.sample_rays(g, torch.rand(2, 3), torch.rand(2, 3) + 0.1, 0.0, 1.0, 8, 0.3)
s = torch.rand(6, requires_grad=True)
out = ht.composite(s, torch.rand(6, 2), torch.full((6,), 0.1), torch.tensor([0, 0, 1, 1, 1, 2]), 3)
out.values.sum().backward()
"""


def _kernel_files(cache: Path) -> dict[str, tuple[bytes, int]]:
    """The compiled kernels in Taichi's offline cache (``*.tic``): name -> (bytes, mtime); a
    kernel compiled again is written again (a new mtime) even when its bytes are the same."""
    return {
        str(p.relative_to(cache)): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(cache.rglob("*.tic"))
    }


def test_second_process_uses_offline_cache(tmp_path):
    """The first process compiles its kernels into the cache; the second finds every one of
    them there: it writes no kernel file and rewrites none."""
    cache = tmp_path / "cache"
    env = dict(os.environ, HNR_TAICHI_CACHE=str(cache), HNR_TAICHI_ARCH="cpu")
    first = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    compiled = _kernel_files(cache)
    assert compiled, f"the offline cache holds no compiled kernel: {list(cache.rglob('*'))}"
    files_before = sorted(p.relative_to(cache) for p in cache.rglob("*"))
    second = subprocess.run(
        [sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True
    )
    assert second.returncode == 0, second.stderr
    assert sorted(p.relative_to(cache) for p in cache.rglob("*")) == files_before
    assert _kernel_files(cache) == compiled  # loaded, not compiled again
