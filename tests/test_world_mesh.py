"""Meshes the project did not write: simple_room.glb, .obj / .ply files, bad files."""

import numpy as np
import pytest
import trimesh

from hnr_taichi.world import World, assets_dir, load_mesh

SIMPLE_ROOM = assets_dir() / "simple_room.glb"


@pytest.fixture(scope="module")
def simple_room() -> World:
    return World.from_file(SIMPLE_ROOM)


def test_simple_room_shipped_with_licence():
    assert SIMPLE_ROOM.is_file()
    note = (assets_dir() / "simple_room.README.md").read_text()
    assert "MIT" in note and "Meta Platforms" in note


def test_simple_room_loads(simple_room):
    m = simple_room.mesh
    assert m.n_faces == 84
    assert len(m.geometry_names) == 7
    lo, hi = m.bounds
    np.testing.assert_allclose(hi - lo, [10.53, 10.85, 2.21], atol=0.05)
    assert simple_room.spec is None


def test_simple_room_renders_rgbd_with_its_materials(simple_room):
    p = np.array([-3.0, -3.0, simple_room.floor_z])
    res = simple_room.render_panorama(p, 0.3, resolution=96)
    hit = res.depth > 0
    assert 0.2 < hit.mean() < 1.0  # floor and objects return; the open sky does not
    colours = np.unique(res.rgb[hit].reshape(-1, 3), axis=0)
    assert len(colours) >= 3  # colour varies over the surfaces
    assert res.rgb[~hit].max() == 0
    # shading separates differently oriented faces: several grey levels on screen
    grey = np.unique(res.rgb[hit].astype(int).mean(1))
    assert len(grey) >= 3 and grey.max() - grey.min() > 30
    # the PBR material's base colour 0.8 (204) was read; the one mesh without a material
    # (Cube.003) gets the loader's default grey
    base = set(np.unique(simple_room.mesh.face_colors[:, 0]).tolist())
    assert base == {204, 180}


def test_simple_room_has_navigable_region(simple_room):
    grid = simple_room.occupancy
    assert grid.floor_z == pytest.approx(0.145, abs=0.02)
    assert 80.0 < grid.area < 115.0  # ~10.5 x 10.8 m minus the boxes and the table
    # the table (centre ~ (0.25, 0.25)) and the tall box (~ (2.37, -1.39)) are obstacles
    assert not grid.is_navigable([0.25, 0.25])
    assert not grid.is_navigable([2.37, -1.39])
    assert grid.is_navigable([-3.0, -3.0])
    d = simple_room.geodesic_distance([-3.0, -3.0, 0], [3.0, 3.0, 0])
    assert np.hypot(6, 6) <= d < np.hypot(6, 6) * 1.05


@pytest.mark.parametrize("ext", ["obj", "ply"])
def test_other_formats_load_and_render(tmp_path, ext):
    m = trimesh.creation.box(extents=(4, 4, 3))
    m.apply_translation((0, 0, 1.5))
    m.invert()
    m.visual.vertex_colors = np.tile([[10, 200, 30, 255]], (len(m.vertices), 1))
    path = tmp_path / f"room.{ext}"
    m.export(path)
    w = World.from_file(path)
    res = w.render_panorama([0.0, 0.0, 0.0], 0.0, resolution=16)
    assert (res.depth > 0).all()
    assert res.rgb[..., 1].mean() > res.rgb[..., 0].mean()  # green walls
    assert w.occupancy.is_navigable([0.0, 0.0])


def test_missing_and_unparseable_files(tmp_path):
    with pytest.raises(ValueError, match="path.*not found"):
        load_mesh(tmp_path / "nope.glb")
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"this is not a mesh")
    with pytest.raises(ValueError, match="path"):
        load_mesh(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="path"):
        load_mesh(empty)
