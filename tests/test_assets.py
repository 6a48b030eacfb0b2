"""The assets locator (hnr_taichi.assets) and the wheel: one environment variable, the
checkout's folder, and the shipped assets in a built wheel found from an install elsewhere."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import pytest

from hnr_taichi import assets
from hnr_taichi.assets import ASSETS_ENV, ASSETS_PACKAGE, assets_dir

REPO = Path(__file__).resolve().parents[1]
#: what the code reads from the shipped assets (a sample of each kind)
SHIPPED = (
    "catalog.json",
    "instruction_templates.json",
    "clip/synthetic_clip.pt",
    "hnr/hnr_small.pt",
    "policy/waypoints.pt",
    "episodes/val_unseen.json.gz",
    "episodes/val_unseen_gt.json.gz",
    "episodes/houses/house_s1000_r6.json",
    "episodes_v2/val_unseen.json.gz",
    "simple_room.glb",
)


@pytest.fixture
def no_assets_env(monkeypatch):
    monkeypatch.delenv(ASSETS_ENV, raising=False)
    monkeypatch.delenv("HNR_ASSETS", raising=False)


def test_environment_variable_names_the_folder(no_assets_env, monkeypatch, tmp_path):
    monkeypatch.setenv(ASSETS_ENV, str(tmp_path))
    assert ASSETS_ENV == "HNR_TAICHI_ASSETS" and assets_dir() == tmp_path
    monkeypatch.setenv(ASSETS_ENV, "")  # empty: unset
    assert assets_dir() == REPO / "assets"


def test_old_variable_is_read_with_a_deprecation_warning(no_assets_env, monkeypatch, tmp_path):
    monkeypatch.setenv("HNR_ASSETS", str(tmp_path / "old"))
    with pytest.warns(DeprecationWarning, match="HNR_TAICHI_ASSETS"):
        assert assets_dir() == tmp_path / "old"
    monkeypatch.setenv(ASSETS_ENV, str(tmp_path / "new"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new name wins, quietly
        assert assets_dir() == tmp_path / "new"


def test_checkout_folder_by_default_and_every_caller_uses_it(no_assets_env):
    from hnr_taichi.clip import synthetic_clip_path
    from hnr_taichi.world import assets_dir as world_assets_dir
    from vln_policy.cli import common

    assert assets_dir() == REPO / "assets" and world_assets_dir is assets_dir
    assert synthetic_clip_path() == REPO / "assets" / "clip" / "synthetic_clip.pt"
    assert common.DEFAULT_EPISODES == REPO / "assets" / "episodes_v2" / "val_unseen.json.gz"
    for name in SHIPPED:
        assert (assets_dir() / name).is_file(), name


def test_without_a_checkout_the_installed_copy_and_then_the_expected_path(
    no_assets_env, monkeypatch, tmp_path
):
    monkeypatch.setattr(assets, "_CHECKOUT", tmp_path / "site-packages")
    monkeypatch.setattr(assets, "_installed_assets", lambda: tmp_path / "installed")
    assert assets_dir() == tmp_path / "installed"
    monkeypatch.setattr(assets, "_installed_assets", lambda: None)
    assert assets_dir() == tmp_path / "site-packages" / "assets"


def _code_packages() -> set[str]:
    """Dotted names of the folders of hnr_taichi/ and vln_policy/ that hold Python files."""
    found = set()
    for top in ("hnr_taichi", "vln_policy"):
        for path in (REPO / top).rglob("*.py"):
            parts = path.parent.relative_to(REPO).parts
            if not any(p.startswith((".", "__")) for p in parts):
                found.add(".".join(parts))
    return found


def test_pyproject_lists_every_code_package_and_maps_the_assets():
    tomllib = pytest.importorskip("tomllib")
    setuptools_cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert set(setuptools_cfg["packages"]) == _code_packages() | {ASSETS_PACKAGE}
    assert setuptools_cfg["package-dir"] == {ASSETS_PACKAGE: "assets"}


def _tree_files() -> list[str]:
    """The checkout's files that a build sees: tracked or untracked, not git-ignored."""
    if shutil.which("git") is None:
        pytest.skip("needs git to list the checkout's files")
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=False,
    )
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    return [f for f in listed.stdout.decode().split("\0") if f and (REPO / f).is_file()]


def test_wheel_carries_the_shipped_assets_and_finds_them_installed(tmp_path):
    """Build a wheel of a copy of the checkout (no network, no build isolation), check that it
    holds exactly the checkout's assets/ and Python files, unzip it outside the checkout and
    resolve an asset from there in a fresh interpreter."""
    files = [
        f
        for f in _tree_files()
        if f in ("pyproject.toml", "README.md")
        or f.startswith(("hnr_taichi/", "vln_policy/"))
        or f.startswith("assets/")
    ]
    src = tmp_path / "src"
    for f in files:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, src / f)
    dist = tmp_path / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index"]
        + ["--quiet", "-w", str(dist), str(src)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    assert "absent from the `packages` configuration" not in build.stderr
    (wheel,) = dist.glob("hnr_taichi-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {n.replace(ASSETS_PACKAGE + "/", "assets/", 1) for n in names}
    shipped = {n for n in shipped if n.startswith("assets/")}
    assert shipped == {f for f in files if f.startswith("assets/")}
    assert {f"assets/{name}" for name in SHIPPED} <= shipped
    code = {f for f in files if f.endswith(".py")}
    assert code <= names, sorted(code - names)

    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in (ASSETS_ENV, "HNR_ASSETS")}
    env.update(PYTHONPATH=str(site), OMP_NUM_THREADS="1")
    probe = (
        "import hnr_taichi; from hnr_taichi.assets import assets_dir; "
        "print(hnr_taichi.__file__); print(assets_dir() / 'clip' / 'synthetic_clip.pt')"
    )
    run = subprocess.run(
        [sys.executable, "-c", probe],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    package_file, clip = map(Path, run.stdout.split())
    assert package_file.is_relative_to(site)  # the installed copy, not the checkout
    assert clip == site / ASSETS_PACKAGE / "clip" / "synthetic_clip.pt" and clip.is_file()
