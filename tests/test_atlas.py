"""The feature atlas: entries equal live render-and-encode, snapping, integrity, resume, CLI.

Tiny settings: the random tiny CLIP of the agent tests (64 px input, 2 x 2 grid, D = 512) saved
to files, the shipped 3-room house, 32 px views, 1.5 m lattice spacing.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import ASSETS, HOUSE, tiny_clip_config
from hypothesis import given
from hypothesis import strategies as st

from hnr_taichi import atlas as atlas_mod
from hnr_taichi import geometry
from hnr_taichi.atlas import (
    MANIFEST_NAME,
    STORES,
    AtlasConfig,
    AtlasEntryError,
    AtlasHouse,
    HouseAtlas,
    build_atlas,
    build_house_atlas,
    clip_provenance,
    house_provenance,
    parse_seeds,
)
from hnr_taichi.cli import atlas as atlas_cli
from hnr_taichi.clip import ClipEncoder, grid_cell_boxes, load_clip, random_clip, save_clip
from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
from hnr_taichi.world import World
from vln_policy.agent import lift_observation

REPO = Path(__file__).resolve().parents[1]
TINY = {"spacing": 1.5, "resolution": 32, "rgb_points_per_side": 8, "rgbd_resolution": 8}
F16 = {"rtol": 2e-3, "atol": 2e-3}  # float16 storage


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("atlas")


@pytest.fixture(scope="module")
def clips(root) -> tuple[str, str]:
    """Two different tiny CLIP checkpoint files."""
    paths = []
    for seed in (0, 1):
        loaded = random_clip(tiny_clip_config(), seed=seed)
        paths.append(str(save_clip(root / f"clip{seed}.pt", loaded.model, loaded.config)))
    return paths[0], paths[1]


@pytest.fixture(scope="module")
def house_file(root) -> Path:
    dst = root / "houses" / f"{HOUSE}.json"
    dst.parent.mkdir()
    shutil.copy(ASSETS / "houses" / f"{HOUSE}.json", dst)
    return dst


@pytest.fixture(scope="module")
def house(house_file) -> AtlasHouse:
    return AtlasHouse(path=str(house_file))


@pytest.fixture(scope="module")
def world(house) -> World:
    return house.build_world()


@pytest.fixture(scope="module")
def cfg(clips) -> AtlasConfig:
    return AtlasConfig(clip=clips[0], stores=STORES, **TINY)


@pytest.fixture(scope="module")
def encoder(cfg) -> ClipEncoder:
    return ClipEncoder(load_clip(cfg.clip))


@pytest.fixture(scope="module")
def built(root, house, cfg) -> Path:
    out = root / "atlas"
    (result,) = build_atlas([house], cfg, out)
    assert result.status == "built" and result.n_points > 5
    return out


@pytest.fixture(scope="module")
def atlas(built, house, cfg, world) -> HouseAtlas:
    return HouseAtlas.open(built, house, cfg, world=world)


def _digests(entry: Path) -> dict[str, str]:
    manifest = json.loads((entry / MANIFEST_NAME).read_text())
    return {name: info["sha256"] for name, info in manifest["arrays"].items()}


def _fault_cfg(clip: str, **kw) -> AtlasConfig:
    """The default stores (no region crops), for the cheaper integrity tests."""
    return AtlasConfig(clip=clip, **{**TINY, **kw})


# ----------------------------------------------------------------------------- (a) equal to live


@pytest.mark.parametrize("index_frac, heading_index", [(0.0, 0), (0.5, 5), (1.0, 23)])
def test_entry_equals_live_render_and_encode(atlas, world, cfg, encoder, index_frac, heading_index):
    index = round(index_frac * (atlas.n_points - 1))
    point = atlas.points[index]
    heading = float(atlas.headings[heading_index])
    live = world.render_panorama(point, heading, resolution=cfg.resolution, ids=False)
    rgb = torch.from_numpy(live.rgb)
    feats = encoder.encode_views(rgb)
    pano = atlas.panorama(index, heading_index)
    gh, gw = encoder.grid_size
    torch.testing.assert_close(pano.embedding, feats.embedding, **F16)
    torch.testing.assert_close(pano.grid, feats.grid, **F16)
    depth = geometry.downsize_depth(torch.from_numpy(live.depth), gh, gw)
    torch.testing.assert_close(pano.depth, depth, rtol=0, atol=1e-5)
    poses = geometry.panorama_poses(
        torch.as_tensor(point)[None], torch.tensor([heading], dtype=torch.float64)
    )[0]
    torch.testing.assert_close(pano.poses, poses, rtol=0, atol=0)
    s = cfg.rgb_stride
    assert s == 4 and pano.rgb_points.shape == (12, 8, 8, 3)
    # a ray may graze an edge differently at a yaw one rounding error away: allow a pixel or so
    assert (pano.rgb_points.numpy() != live.rgb[:, ::s, ::s]).any(-1).mean() < 0.01
    q = cfg.rgbd_resolution
    target_rgb = F.interpolate(rgb.permute(0, 3, 1, 2).float() / 255, size=(q, q), mode="area")
    torch.testing.assert_close(pano.rgbd_rgb, target_rgb.permute(0, 2, 3, 1), **F16)
    target_depth = geometry.downsize_depth(torch.from_numpy(live.depth), q, q)
    torch.testing.assert_close(pano.rgbd_depth, target_depth, rtol=0, atol=1e-4)
    boxes = grid_cell_boxes(cfg.resolution, cfg.resolution, gh, gw).repeat(12, 1)
    crops = encoder.crop_embeddings(rgb, boxes, torch.arange(12).repeat_interleave(gh * gw))
    torch.testing.assert_close(pano.regions, crops.reshape(12, gh * gw, -1), **F16)


def test_feature_cloud_from_atlas_equals_live_lift(atlas, world, cfg, encoder):
    """The agent's lift_observation of a live panorama and the atlas's clouds agree."""
    index, heading_index = atlas.n_points // 3, 7
    point = atlas.points[index]
    heading = float(atlas.headings[heading_index])
    live = world.render_panorama(point, heading, resolution=cfg.resolution, ids=False)
    grid = encoder.encode_views(torch.from_numpy(live.rgb)).grid
    cloud, rgb_cloud = FeatureCloud.empty(grid.shape[-1]), RGBPointCloud.empty()
    lift_observation(cloud, rgb_cloud, grid, live.rgb, live.depth, point, heading, 3, 8)
    mine = atlas.feature_cloud(index, heading_index, step=3)
    assert len(mine) == len(cloud) > 0
    torch.testing.assert_close(mine.positions, cloud.positions, rtol=0, atol=1e-4)
    torch.testing.assert_close(mine.yaw, cloud.yaw, rtol=0, atol=1e-6)
    torch.testing.assert_close(mine.size, cloud.size, rtol=0, atol=1e-6)
    torch.testing.assert_close(mine.features, cloud.features, **F16)
    assert torch.equal(mine.step, cloud.step)
    rgb = atlas.rgb_cloud(index, heading_index)
    assert abs(len(rgb) - len(rgb_cloud)) <= 0.01 * len(rgb_cloud)
    if len(rgb) == len(rgb_cloud):
        torch.testing.assert_close(rgb.positions, rgb_cloud.positions, rtol=0, atol=1e-3)


def test_panorama_directions_follow_the_view_convention(atlas):
    """View k of the panorama at heading index h is direction (h + 2k) mod 24, i.e. heading +
    k * 30 deg; its pose is that of views() of the same direction."""
    for h in (0, 1, 13, 23):
        dirs = atlas.panorama_directions(h)
        assert dirs.tolist() == [(h + 2 * k) % 24 for k in range(12)]
        views = atlas.views(2, dirs)
        torch.testing.assert_close(views.poses, atlas.panorama_poses(2, h), rtol=0, atol=1e-12)
        torch.testing.assert_close(views.embedding, atlas.panorama(2, h).embedding)


# ----------------------------------------------------------------------------- (b) snapping


def test_snap_is_navigable_near_and_within_half_a_heading_step(atlas, world):
    rng = np.random.default_rng(0)
    pos = world.sample_navigable_point(rng, 400)
    heading = rng.uniform(-3 * math.pi, 3 * math.pi, 400)
    snap = atlas.snap(pos, heading)
    assert world.is_navigable(snap.point).all()
    assert np.allclose(snap.point, atlas.points[snap.index])
    assert (snap.heading_error <= math.pi / 24 + 1e-9).all()
    diff = (heading - snap.heading_index * math.pi / 12 + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(np.abs(diff), snap.heading_error, atol=1e-9)
    np.testing.assert_allclose(
        snap.position_error, np.linalg.norm(snap.point[:, :2] - pos[:, :2], axis=1)
    )
    # a position that sees the centre of its own lattice square is within half a diagonal
    s = atlas.spacing
    centre = (np.floor(pos[:, :2] / s) + 0.5) * s
    covered = np.array(
        [
            world.is_navigable(c) and world.occupancy.segment_navigable(p, c)
            for p, c in zip(pos[:, :2], centre, strict=True)
        ]
    )
    assert covered.mean() > 0.5
    assert (snap.position_error[covered] <= s * math.sqrt(2) / 2 + 1e-9).all()
    single = atlas.snap(pos[0], float(heading[0]))
    assert single.index == snap.index[0] and single.heading_index == snap.heading_index[0]


@given(st.floats(-50.0, 50.0, allow_nan=False))
def test_heading_snaps_to_the_nearest_15_degrees(atlas, heading):
    snap = atlas.snap(atlas.points[0], heading)
    assert 0 <= snap.heading_index < 24
    assert snap.heading_error <= math.pi / 24 + 1e-9
    assert math.isclose(math.cos(heading - snap.heading), math.cos(snap.heading_error))


def test_snap_rejects_bad_poses(atlas):
    with pytest.raises(ValueError, match="position"):
        atlas.snap([1.0, 2.0, 3.0, 4.0], 0.0)
    with pytest.raises(ValueError, match="finite"):
        atlas.snap([float("nan"), 1.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="heading: expected 2 headings"):
        atlas.snap(np.zeros((2, 3)), [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="heading_index"):
        atlas.panorama(0, 24)


# ----------------------------------------------------------------------------- (c) corruption


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _flip_bit(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) - 7] ^= 0x10
    p.write_bytes(bytes(data))


DAMAGE = {
    "truncate grid": ("grid.npy", _truncate),
    "flip a bit of the embeddings": ("embedding.npy", _flip_bit),
    "flip a bit of the manifest": (MANIFEST_NAME, _flip_bit),
    "delete the depth": ("depth.npy", lambda p: p.unlink()),
}


SEED_HOUSE = AtlasHouse(seed=7, n_rooms=2)


@pytest.fixture(scope="module")
def fault_atlas(root, house, clips) -> Path:
    """The reference atlas of the integrity tests: the tiny house and a generated one."""
    out = root / "fault_reference"
    build_atlas([house, SEED_HOUSE], _fault_cfg(clips[0]), out)
    return out


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_corrupted_entry_is_refused_then_rebuilt(
    fault_atlas, tmp_path, house, world, clips, damage
):
    cfg = _fault_cfg(clips[0])
    out = tmp_path / "atlas"
    shutil.copytree(fault_atlas, out)
    entry = out / house.key
    reference = _digests(entry)
    name, hurt = DAMAGE[damage]
    hurt(entry / name)
    with pytest.raises(AtlasEntryError, match=name.replace(".", r"\.")) as info:
        HouseAtlas.open(out, house, cfg, world=world)
    assert info.value.reason == "corrupted"
    (result,) = build_atlas([house], cfg, out)
    assert result.status == "rebuilt" and name in result.problem
    assert _digests(entry) == reference
    HouseAtlas.open(out, house, cfg, world=world)  # usable again


def test_reader_without_verify_still_catches_a_truncated_file(
    fault_atlas, tmp_path, house, world, clips
):
    out = tmp_path / "atlas"
    shutil.copytree(fault_atlas, out)
    _truncate(out / house.key / "grid.npy")
    with pytest.raises(AtlasEntryError, match="truncated"):
        HouseAtlas.open(out, house, _fault_cfg(clips[0]), world=world, verify=False)


def test_missing_entry_is_refused(tmp_path, house, world, clips):
    with pytest.raises(AtlasEntryError, match="is missing") as info:
        HouseAtlas.open(tmp_path, house, _fault_cfg(clips[0]), world=world)
    assert info.value.reason == "missing"


# ----------------------------------------------------------------------------- (d) stale


def test_other_clip_makes_the_entry_stale(fault_atlas, tmp_path, house, world, clips):
    out = tmp_path / "atlas"
    shutil.copytree(fault_atlas, out)
    cfg_a, cfg_b = _fault_cfg(clips[0]), _fault_cfg(clips[1])
    sha_a, sha_b = (clip_provenance(c)["sha256"] for c in clips)
    assert sha_a != sha_b
    with pytest.raises(AtlasEntryError) as info:
        HouseAtlas.open(out, house, cfg_b, world=world)
    assert info.value.reason == "stale"
    assert sha_a in str(info.value) and sha_b in str(info.value)
    # the command refuses it when told to, naming both, and leaves the entry alone
    before = (out / house.key / MANIFEST_NAME).read_bytes()
    with pytest.raises(AtlasEntryError, match=sha_b):
        build_atlas([house], cfg_b, out, on_stale="refuse")
    assert (out / house.key / MANIFEST_NAME).read_bytes() == before
    (result,) = build_atlas([house], cfg_b, out)
    assert result.status == "rebuilt" and sha_a in result.problem and sha_b in result.problem
    new = HouseAtlas.open(out, house, cfg_b, world=world)
    old = HouseAtlas.open(fault_atlas, house, cfg_a, world=world)
    assert not torch.allclose(new.panorama(0, 0).embedding, old.panorama(0, 0).embedding)
    with pytest.raises(AtlasEntryError, match="stale"):
        HouseAtlas.open(out, house, cfg_a, world=world)


def test_changed_house_or_settings_make_the_entry_stale(fault_atlas, tmp_path, house_file, clips):
    out = tmp_path / "atlas"
    shutil.copytree(fault_atlas, out)
    cfg = _fault_cfg(clips[0])
    spec = json.loads(house_file.read_text())
    spec["objects"][0]["rgb"] = [0, 255, 0]
    changed = tmp_path / house_file.name
    changed.write_text(json.dumps(spec))
    house = AtlasHouse(path=str(changed))
    assert house.key == AtlasHouse(path=str(house_file)).key
    world = house.build_world()
    old_sha = json.loads((out / house.key / MANIFEST_NAME).read_text())["provenance"]["house"][
        "sha256"
    ]
    new_sha = house_provenance(house, world)["sha256"]
    assert old_sha != new_sha
    with pytest.raises(AtlasEntryError) as info:
        HouseAtlas.open(out, house, cfg, world=world)
    assert (
        info.value.reason == "stale" and old_sha in str(info.value) and new_sha in str(info.value)
    )
    with pytest.raises(AtlasEntryError, match="spacing: recorded 1.5, asked 2.0"):
        HouseAtlas.open(out, AtlasHouse(path=str(house_file)), _fault_cfg(clips[0], spacing=2.0))
    (result,) = build_atlas([house], cfg, out)
    assert result.status == "rebuilt" and "the house changed" in result.problem
    HouseAtlas.open(out, house, cfg, world=world)


# ----------------------------------------------------------------------------- (e) resume


def test_build_that_crashed_midway_resumes_to_the_same_atlas(
    fault_atlas, tmp_path, house, clips, monkeypatch
):
    cfg = _fault_cfg(clips[0])
    houses = [house, SEED_HOUSE]
    real, calls = atlas_mod._encode_views, []

    def crash_on_third_block(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("simulated crash")
        return real(*args, **kw)

    out = tmp_path / "atlas"
    monkeypatch.setattr(atlas_mod, "_encode_views", crash_on_third_block)
    with pytest.raises(RuntimeError, match="simulated crash"):
        build_atlas(houses, cfg, out)
    monkeypatch.setattr(atlas_mod, "_encode_views", real)
    assert not (out / houses[0].key / MANIFEST_NAME).exists()  # the first house broke
    assert (out / houses[1].key / MANIFEST_NAME).exists()  # the second still got built
    assert not list(out.glob("*/.*.tmp"))
    results = build_atlas(houses, cfg, out)
    assert [r.status for r in results] == ["built", "skipped"]
    for h in houses:
        assert _digests(out / h.key) == _digests(fault_atlas / h.key)


KILLED_BUILD = """
from hnr_taichi.atlas import AtlasConfig, AtlasHouse, build_atlas
houses = [AtlasHouse(path={path!r}), AtlasHouse(seed=7, n_rooms=2)]
build_atlas(houses, AtlasConfig(**{cfg!r}), {out!r}, workers={workers})
"""


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_sigkilled_build_resumes_to_the_same_atlas(fault_atlas, tmp_path, house, clips, workers):
    """SIGKILL a build (in one process, or with two spawn workers: slow, as every worker imports
    torch and loads CLIP) mid-write; the resumed build, in this process, ends with the bytes of
    an uninterrupted one."""
    houses = [house, SEED_HOUSE]
    out = tmp_path / "killed"
    script = KILLED_BUILD.format(
        path=house.path, cfg={**TINY, "clip": clips[0]}, out=str(out), workers=workers
    )
    with open(tmp_path / "stderr.txt", "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", script], cwd=REPO, stderr=err, start_new_session=True
        )
        deadline = time.monotonic() + 120
        killed = False
        while proc.poll() is None and time.monotonic() < deadline:
            if list(out.glob("*/.*.tmp")):
                os.killpg(proc.pid, signal.SIGKILL)
                killed = True
                break
            time.sleep(0.005)
        if not killed:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert killed, f"the build ended before it was killed: {(tmp_path / 'stderr.txt').read_text()}"
    assert list(out.glob("*/.*.tmp"))  # SIGKILL left half-written temporaries
    assert not all((out / h.key / MANIFEST_NAME).exists() for h in houses)
    resumed = build_atlas(houses, _fault_cfg(clips[0]), out)
    assert "rebuilt" in {r.status for r in resumed}
    assert not list(out.glob("*/.*.tmp"))
    for h in houses:
        assert _digests(out / h.key) == _digests(fault_atlas / h.key)
    if workers > 1:  # an uninterrupted parallel build writes the same bytes as one process
        whole = tmp_path / "parallel"
        results = build_atlas(houses, _fault_cfg(clips[0]), whole, workers=workers)
        assert [r.status for r in results] == ["built", "built"]
        for h in houses:
            assert _digests(whole / h.key) == _digests(fault_atlas / h.key)


def test_one_build_per_folder_at_a_time(tmp_path, house, clips):
    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / ".atlas.lock", "a+b") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ValueError, match="another atlas build"):
            build_atlas([house], _fault_cfg(clips[0]), tmp_path)


# ----------------------------------------------------------------------------- (f) bad input


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("spacing", 0.0, "spacing: expected metres"),
        ("spacing", float("nan"), "spacing: expected metres"),
        ("spacing", "1", "spacing: expected metres"),
        ("n_headings", 12, "n_headings: expected a positive multiple of 24"),
        ("n_headings", 36, "got 36"),
        ("n_headings", True, "n_headings"),
        ("resolution", 0, "resolution: expected an int >= 1, got 0"),
        ("stores", (), "stores: expected a non-empty subset"),
        ("stores", ("grid", "colour"), "unknown \\['colour'\\]"),
        ("stores", ("grid", "grid"), "no repeated"),
        ("dtype", "int8", "dtype: expected one of"),
        ("rgbd_resolution", 7, "rgbd_resolution: expected a positive divisor of resolution = 32"),
        ("clip", "", "clip: expected a non-empty"),
    ],
)
def test_atlas_config_names_bad_arguments(field, value, message):
    with pytest.raises(ValueError, match=message):
        AtlasConfig(**{**TINY, field: value})


def test_atlas_config_defaults_and_canonical_stores():
    cfg = AtlasConfig()
    assert (cfg.spacing, cfg.n_headings, cfg.resolution, cfg.dtype) == (0.5, 24, 224, "float16")
    assert cfg.rgb_stride == 8 and "regions" not in cfg.stores
    assert AtlasConfig(stores=("grid", "embedding")).stores == ("embedding", "grid")


def test_bad_houses_and_build_arguments(tmp_path, house, clips):
    with pytest.raises(ValueError, match="exactly one of seed or path"):
        AtlasHouse()
    with pytest.raises(ValueError, match="exactly one of seed or path"):
        AtlasHouse(seed=1, path="x.json")
    with pytest.raises(ValueError, match="n_rooms: expected an int from 2 to 8, got 9"):
        AtlasHouse(seed=1, n_rooms=9)
    with pytest.raises(ValueError, match="path: expected an existing house file"):
        AtlasHouse(path=str(tmp_path / "none.json")).build_world()
    cfg = _fault_cfg(clips[0])
    with pytest.raises(ValueError, match="houses: expected distinct houses"):
        build_atlas([house, house], cfg, tmp_path)
    with pytest.raises(ValueError, match="workers: expected an int >= 1, got 0"):
        build_atlas([house], cfg, tmp_path, workers=0)
    with pytest.raises(ValueError, match="on_stale"):
        build_atlas([house], cfg, tmp_path, on_stale="ignore")
    with pytest.raises(TypeError, match="houses: expected AtlasHouse"):
        build_atlas([3], cfg, tmp_path)
    with pytest.raises(ValueError, match="resolution: expected a multiple of the CLIP grid 2 x 2"):
        build_house_atlas(house, _fault_cfg(clips[0], resolution=33, rgbd_resolution=11), tmp_path)


@pytest.mark.parametrize(
    "text, expected",
    [("2000-2003", [2000, 2001, 2002, 2003]), ("5, 7,9-10", [5, 7, 9, 10]), ("", [])],
)
def test_parse_seeds(text, expected):
    assert parse_seeds(text) == expected


@pytest.mark.parametrize("text", ["5-3", "a", "1-2-3", "-4", "1,1"])
def test_parse_seeds_refuses_bad_text(text):
    with pytest.raises(ValueError, match="seeds"):
        parse_seeds(text)


# ----------------------------------------------------------------------------- (g) command line


def _cli_args(out: Path, house_file: Path, clip: str) -> list[str]:
    return [
        "--seeds",
        "",
        "--houses",
        str(house_file),
        "--clip",
        clip,
        "--spacing",
        "1.5",
        "--resolution",
        "32",
        "--rgb-points-per-side",
        "8",
        "--rgbd-resolution",
        "8",
        "--snap-samples",
        "200",
        "--no-progress",
        "--out",
        str(out),
    ]


def test_cli_builds_and_summarises(tmp_path, house_file, clips, capsys):
    out = tmp_path / "atlas"
    assert atlas_cli.main(_cli_args(out, house_file, clips[0])) == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((out / "summary.json").read_text())
    assert printed["houses"] == summary["houses"]
    (row,) = summary["houses"]
    assert row["status"] == "built" and row["n_views"] == 24 * row["n_points"] > 0
    assert row["bytes"] == sum(p.stat().st_size for p in (out / row["key"]).iterdir())
    snap = row["snap"]
    assert 0 < snap["position_error_m"]["mean"] <= snap["position_error_m"]["p95"]
    assert snap["heading_error_deg"]["max"] <= 7.5 + 1e-9
    assert summary["config"]["spacing"] == 1.5 and summary["clip"]["kind"] == "file"
    assert atlas_cli.main(_cli_args(out, house_file, clips[0])) == 0
    again = json.loads((out / "summary.json").read_text())
    assert again["houses"][0]["status"] == "skipped"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--spacing", "-1"], "spacing: expected metres"),
        (["--seeds", "9-3"], "seeds: expected an ascending range"),
        (["--workers", "0"], "workers: expected an int >= 1"),
        (["--on-stale", "keep"], "on_stale: expected 'rebuild' or 'refuse'"),
    ],
)
def test_cli_bad_arguments_are_one_clear_line(tmp_path, house_file, clips, capsys, extra, message):
    assert atlas_cli.main(_cli_args(tmp_path, house_file, clips[0]) + extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hnr-atlas: error:") and message in err and "\n" not in err


def test_cli_refuses_a_stale_entry_naming_both_clips(tmp_path, house_file, clips, capsys):
    out = tmp_path / "atlas"
    assert atlas_cli.main(_cli_args(out, house_file, clips[0]) + ["--snap-samples", "0"]) == 0
    capsys.readouterr()
    args = _cli_args(out, house_file, clips[1]) + ["--on-stale", "refuse"]
    assert atlas_cli.main(args) == 2
    err = capsys.readouterr().err
    for clip in clips:
        assert clip_provenance(clip)["sha256"] in err


def test_cli_without_houses_is_refused(capsys):
    assert atlas_cli.main(["--seeds", ""]) == 2
    assert "expected at least one house" in capsys.readouterr().err
