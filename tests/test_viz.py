"""Headless pictures: open3d offscreen PNG, top-down map, hnr-viz command line."""

import numpy as np
import pytest
import torch
from PIL import Image

from hnr_taichi.cli.viz import main
from hnr_taichi.feature_cloud import FeatureCloud
from hnr_taichi.world import World, generate_house
from hnr_taichi.world.visualize import _explain, panorama_strip, render_scene_png


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_spec(generate_house(2, 3))


def _cloud() -> FeatureCloud:
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(400, 3, generator=g) * torch.tensor([4.0, 3.0, 2.0])
    return FeatureCloud(torch.randn(400, 16, generator=g), pos, torch.zeros(400), torch.zeros(400))


def test_offscreen_png_not_blank(tmp_path):
    out = render_scene_png(
        [_cloud().to_open3d("pca")], tmp_path / "cloud.png", 160, 120, background=(1.0, 1.0, 1.0)
    )
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape == (120, 160, 3)
    bg = np.array([255, 255, 255])
    differs = np.abs(img - bg).sum(-1) > 30
    assert 0.02 < differs.mean() < 0.9  # the cloud covers part of the frame
    # the cloud is in the middle (automatic viewpoint), the corners are background
    assert differs[40:80, 50:110].mean() > differs[:10, :10].mean()
    assert len(np.unique(img[differs].reshape(-1, 3), axis=0)) > 20  # PCA colours vary


def test_missing_library_message():
    from hnr_taichi.cli.viz import _import_error_message

    err = ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
    assert "install libusb-1.0-0" in _import_error_message(err)
    msg = _explain(RuntimeError("Failed to load vulkan library!"))
    assert "libvulkan1" in msg and "mesa-vulkan-drivers" in msg
    assert "libegl1" in _explain(RuntimeError("EGL: cannot open display"))


def test_panorama_strip(world):
    p = world.sample_navigable_point(np.random.default_rng(1))[0]
    res = world.render_panorama(p, 0.0, resolution=16)
    img = np.asarray(panorama_strip(res.rgb, res.depth))
    assert img.shape == (32, 16 * 12, 3)


def test_cli_map_and_cloud(tmp_path, capsys):
    assert (
        main(["map", "--seed", "2", "--rooms", "3", "--path", "--out", str(tmp_path / "map.png")])
        == 0
    )
    assert (tmp_path / "map.png").stat().st_size > 1000
    path = _cloud().save(tmp_path / "c.npz")
    assert (
        main(
            [
                "cloud",
                str(path),
                "--width",
                "96",
                "--height",
                "72",
                "--out",
                str(tmp_path / "c.png"),
            ]
        )
        == 0
    )
    img = np.asarray(Image.open(tmp_path / "c.png").convert("RGB")).astype(int)
    assert (np.abs(img - img[0, 0]).sum(-1) > 30).any()
    assert main(["cloud", str(tmp_path / "missing.npz")]) == 1
    assert "cloud" in capsys.readouterr().err


def test_paths_with_repeated_points_and_empty_geometries_render(tmp_path):
    from hnr_taichi.world.visualize import path_to_open3d

    # a turn in place repeats the position: zero-length segments are dropped, not drawn
    path = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [1.0, 0.0, 0.1], [1.0, 0.0, 0.1]])
    ls = path_to_open3d(path)
    assert len(ls.lines) == 1
    assert len(path_to_open3d(path[:2]).lines) == 0  # a path that never moved
    out = render_scene_png(
        [_cloud().to_open3d("pca"), path_to_open3d(path[:2]), ls], tmp_path / "p.png", 64, 48
    )
    assert Image.open(out).size == (64, 48)
    with pytest.raises(ValueError, match="non-empty"):
        render_scene_png([path_to_open3d(path[:1])], tmp_path / "e.png", 64, 48)
    with pytest.raises(ValueError, match="finite"):
        path_to_open3d([[0.0, np.nan, 0.0], [1.0, 0.0, 0.0]])
