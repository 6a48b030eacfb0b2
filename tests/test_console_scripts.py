"""Every console script of pyproject.toml's ``[project.scripts]`` runs a tiny, real job as a
subprocess (the installed executable beside ``sys.executable``) and exits 0.

The list of scripts is read from pyproject.toml when the tests run, so a new script without a
tiny job in `JOBS` fails here. ``--help`` is no job: each runs the smallest real work of its
command (the in-process tests' settings of that command, or smaller) and writes its main output,
which is checked to exist. What the outputs hold is the business of those other tests.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers import HOUSE, TINY_PRETRAIN, copy_house, tiny_clip_config, vln_cli_argv

tomllib = pytest.importorskip("tomllib")  # Python 3.11+ (as tests/test_assets.py)

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300


def _declared_scripts() -> list[str]:
    with open(REPO / "pyproject.toml", "rb") as f:
        return sorted(tomllib.load(f)["project"]["scripts"])


def _options(settings: dict) -> list[str]:
    """``{"n_houses": 1}`` -> ``["--n-houses", "1"]``."""
    argv: list[str] = []
    for key, value in settings.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    return argv


def _tiny_clip(path: Path) -> str:
    """A random tiny CLIP checkpoint (64 px input, 2 x 2 grid, D = 512) at ``path``."""
    from hnr_taichi.clip import random_clip, save_clip

    loaded = random_clip(tiny_clip_config(), seed=0)
    return str(save_clip(path, loaded.model, loaded.config))


def _house(tmp_path: Path) -> Path:
    """The shipped 3-room house spec, copied into ``tmp_path/houses``."""
    return copy_house(tmp_path / "houses") / f"{HOUSE}.json"


# A job: (tmp_path, request) -> (the arguments after the script's name, its main output file).
# Fixtures are asked for through ``request`` so that each job builds only what it needs.
Job = Callable[[Path, pytest.FixtureRequest], tuple[list[str], Path]]


def _hnr_bench(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # the quickest real run: the composite kernel against torch, small sizes, one repeat
    out = tmp_path / "bench.json"
    argv = ["kernels", "--quick", "--only", "composite", "--repeats", "1", "--threads", "1"]
    return [*argv, "--out", str(out), "--markdown", str(tmp_path / "bench.md")], out


def _hnr_viz(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # the top-down map of a generated 2-room house with a shortest path (matplotlib, no open3d
    # window or offscreen renderer needed)
    out = tmp_path / "map.png"
    return ["map", "--seed", "2", "--rooms", "2", "--path", "--ppm", "20", "--out", str(out)], out


def _hnr_train_clip(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # the tiny model, one step on the data of one small rendered house (no evaluation)
    data = {
        "cache_dir": tmp_path / "cache",
        "n_train_houses": 1,
        "n_heldout_houses": 1,
        "min_rooms": 2,
        "max_rooms": 2,
        "views_per_house": 2,
        "resolution": 56,
        "min_object_pixels": 20,
        "store_size": 32,
        "houses_per_shard": 1,
    }
    out = tmp_path / "clip.pt"
    argv = ["train", "--run-dir", str(tmp_path / "run"), "--output", str(out), "--model", "tiny"]
    argv += ["--steps", "1", "--batch-size", "4", "--warmup-steps", "0", "--precision", "fp32"]
    argv += ["--threads", "1", "--no-evaluate", "--no-tensorboard"]
    return [*argv, *_options({f"data.{k}": v for k, v in data.items()})], out


def _hnr_pretrain(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # one step on one 2-room house with a tiny CLIP file (the "random" CLIP is full size)
    settings = {
        **TINY_PRETRAIN,
        "clip": _tiny_clip(tmp_path / "clip.pt"),
        "nodes_per_house": 4,
        "n_candidates": 1,
        "n_regions": 1,
        "render_resolution": 28,
        "rgbd_resolution": 4,
        "n_samples": 8,
        "steps": 1,
    }
    run = tmp_path / "run"
    argv = ["--run-dir", str(run), *_options(settings), "--no-progress", "--no-tensorboard"]
    return argv, run / "checkpoint.pt"


def _hnr_eval(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # a random small HNR on one held-out 2-room house, one episode, one view per bin, K = 1
    import torch

    from hnr_taichi.model import HNR, HNRConfig

    torch.manual_seed(0)
    ckpt = tmp_path / "hnr.pt"
    d = 512  # the embedding size of the random CLIP
    stats = {"mean_view_embedding": torch.randn(d), "mean_region_embedding": torch.randn(d)}
    extra = {"pretrain_config": {"train_seed": 1000, "n_houses": 1}, "clip": "random"}
    HNR(HNRConfig.small(n_samples=8)).save(ckpt, extra=extra, stats={**stats, "n_views": 1})
    settings = {
        "checkpoint": ckpt,
        # the random synthetic-size CLIP: its 7 x 7 grid is the small HNR's region grid
        "clip": "random",
        "n_houses": 1,
        "n_rooms": 2,
        "episodes_per_house": 1,
        "observe_steps": 1,
        "per_bin": 1,
        "n_regions": 2,
        "render_resolution": 56,
        "threads": 1,
        "out": tmp_path / "eval",
    }
    return [*_options(settings), "--k-values", "1"], tmp_path / "eval" / "eval.json"


def _hnr_atlas(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # the shipped 3-room house on a coarse lattice, 32 px views, a few snapping samples
    out = tmp_path / "atlas"
    settings = {
        "seeds": "",
        "houses": _house(tmp_path),
        "clip": _tiny_clip(tmp_path / "clip.pt"),
        "spacing": 3.0,
        "resolution": 32,
        "rgb_points_per_side": 4,
        "rgbd_resolution": 8,
        "snap_samples": 20,
        "out": out,
    }
    return [*_options(settings), "--no-progress"], out / "summary.json"


def _vln_make_episodes(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # one held-out 2-room house, one path, one instruction
    out = tmp_path / "episodes"
    settings = {
        "out": out,
        "splits": "val_unseen",
        "n_val_unseen_houses": 1,
        "paths_per_house": 1,
        "instructions_per_path": 1,
        "n_rooms": 2,
    }
    return [*_options(settings), "--quiet"], out / "val_unseen.json.gz"


def _vln_train(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # one iteration of imitation on one tiny episode (the `policy_train_files` inputs)
    files = request.getfixturevalue("policy_train_files")
    out = tmp_path / "policy"
    tiny = {k: v for k, v in files["tiny"].items() if k != "progress"}
    settings = {
        "episodes": files["episodes"],
        "houses_dir": files["houses"],
        "clip": files["clip"],
        "out": out,
        "iterations": 1,
        "batch_size": 1,
        **tiny,
    }
    return ["policy", *_options(settings), "--no-progress", "--no-tensorboard"], out / "policy.pt"


def _vln_navigate(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # one tiny episode, 2 decisions, no feature-cloud picture
    files = request.getfixturevalue("vln_cli_files")
    eid = files["ids"][0]
    out = tmp_path / "nav"
    argv = [*vln_cli_argv(files), "--episode-id", eid, "--out", str(out), "--quiet", "--no-cloud"]
    return argv, out / f"navigate_{eid}.json"


def _vln_eval(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[list[str], Path]:
    # the single-view variant on the first episode only
    files = request.getfixturevalue("vln_cli_files")
    out = tmp_path / "eval"
    argv = [*vln_cli_argv(files), "--variants", "single_view", "--limit", "1"]
    argv += ["--n-bootstrap", "20", "--out", str(out), "--quiet"]
    return argv, out / "results.json"


JOBS: dict[str, Job] = {
    "hnr-bench": _hnr_bench,
    "hnr-viz": _hnr_viz,
    "hnr-train-clip": _hnr_train_clip,
    "hnr-pretrain": _hnr_pretrain,
    "hnr-eval": _hnr_eval,
    "hnr-atlas": _hnr_atlas,
    "vln-make-episodes": _vln_make_episodes,
    "vln-train": _vln_train,
    "vln-navigate": _vln_navigate,
    "vln-eval": _vln_eval,
}


def _env() -> dict[str, str]:
    # as the other subprocess tests: torch on one thread, Taichi on the CPU (its offline kernel
    # cache is the default one, shared with the other processes)
    return {**os.environ, "OMP_NUM_THREADS": "1", "HNR_TAICHI_ARCH": "cpu"}


def _tail(text: str, n: int = 3000) -> str:
    return text[-n:] if text else "(empty)"


@pytest.mark.parametrize("name", _declared_scripts())
def test_console_script_runs_a_tiny_job(name, tmp_path, request):
    job = JOBS.get(name)
    if job is None:
        pytest.fail(
            f"console script {name!r} of pyproject.toml [project.scripts] has no tiny job: "
            f"add one to JOBS in {Path(__file__).name} (a real, tiny, successful run; not --help)"
        )
    exe = Path(sys.executable).parent / name
    assert exe.is_file(), f"{exe} is not installed: reinstall the package (pip install -e .)"
    argv, output = job(tmp_path, request)
    cmd = [str(exe), *map(str, argv)]
    # cwd tmp_path: a default output path of a command would land there, not in the checkout
    proc = subprocess.run(
        cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S
    )
    assert proc.returncode == 0, (
        f"{name} exited {proc.returncode} on a tiny job: {shlex.join(cmd)}\n"
        f"--- stderr (tail) ---\n{_tail(proc.stderr)}\n--- stdout (tail) ---\n{_tail(proc.stdout)}"
    )
    assert output.is_file(), (
        f"{name} exited 0 but did not write {output}\n--- stdout (tail) ---\n{_tail(proc.stdout)}"
    )


def test_every_job_is_a_declared_script():
    stale = sorted(set(JOBS) - set(_declared_scripts()))
    assert not stale, f"JOBS has jobs of scripts that pyproject.toml no longer declares: {stale}"
