"""Up axis of mesh files: y-up and z-up copies of one mesh load to the same world; auto-detection
on glTF, .obj and a third-party file; bad orientations and floorless meshes are clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from hnr_taichi.world import (
    OccupancyGrid,
    World,
    assets_dir,
    detect_up_axis,
    floor_footprints,
    load_mesh,
    parse_up,
    up_rotation,
)

SIMPLE_ROOM = assets_dir() / "simple_room.glb"
PUBLIC_ROOM = Path(__file__).resolve().parents[2] / "shared" / "public-meshes" / "simple_room.glb"
DIRECTIONS = {
    "+x": (1, 0, 0),
    "-x": (-1, 0, 0),
    "+y": (0, 1, 0),
    "-y": (0, -1, 0),
    "+z": (0, 0, 1),
    "-z": (0, 0, -1),
}


def _write(vertices_world: np.ndarray, faces: np.ndarray, path: Path, up: str) -> Path:
    """Write world-frame (z-up) triangles to ``path`` with ``up`` as the file's up axis."""
    file_v = np.asarray(vertices_world, np.float64) @ up_rotation(up)  # file = R^T world
    trimesh.Trimesh(file_v, faces, process=False).export(path)
    return path


def _write_scene(src: Path, path: Path, up: str) -> Path:
    """Re-export a mesh file with its z-up coordinates turned into ``up``-up ones."""
    scene = trimesh.load(str(src), force="scene")
    t = np.eye(4)
    t[:3, :3] = up_rotation(up).T
    scene.apply_transform(t)
    scene.export(path)
    return path


def _stage(amplitude: float, n: int = 41, size: float = 20.0, wall: float | None = 3.0):
    """A square stage (z up): a heightfield floor of ``size`` m with bumps of ``amplitude`` m
    and four inward-facing walls ``wall`` m high (None: no walls).
    Returns (vertices [v, 3], faces [f, 3])."""
    s = np.linspace(-size / 2, size / 2, n)
    gx, gy = np.meshgrid(s, s, indexing="ij")
    gz = amplitude * np.sin(2 * np.pi * gx / 5.0) * np.cos(2 * np.pi * gy / 7.0)
    verts = [np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = [np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)]
    h, lo = size / 2, -1.0
    for k, (p0, p1) in enumerate(
        [((-h, -h), (h, -h)), ((h, -h), (h, h)), ((h, h), (-h, h)), ((-h, h), (-h, -h))]
    ):
        if wall is None:
            break
        base = n * n + 4 * k
        verts.append(np.array([[*p0, lo], [*p1, lo], [*p1, wall], [*p0, wall]], np.float64))
        # clockwise seen from inside, so the normals point into the stage
        faces.append(np.array([[base, base + 2, base + 1], [base, base + 3, base + 2]]))
    return np.concatenate(verts), np.concatenate(faces)


# ---------------------------------------------------------------------------------- rotations
@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_axis_names_turn_their_axis_into_world_up(name):
    r = up_rotation(name)
    np.testing.assert_array_equal(r @ np.array(DIRECTIONS[name], float), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=0)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_y_up_is_the_habitat_position_map():
    # habitat (x, y, z) -> world (x, -z, y): a y-up mesh lines up with Habitat episode files
    np.testing.assert_array_equal(up_rotation("y") @ [1.0, 2.0, 3.0], [1.0, -3.0, 2.0])
    np.testing.assert_array_equal(up_rotation("z"), np.eye(3))


@pytest.mark.parametrize(
    "bad, match",
    [
        ("w", "expected one of"),
        ("auto", "detect_up_axis"),
        (np.eye(2), r"shape \[3, 3\]"),
        (np.diag([1.0, 1.0, 2.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0]), "reflection"),
        ([[np.nan] * 3] * 3, "finite"),
    ],
)
def test_bad_up_values_are_named(bad, match):
    with pytest.raises(ValueError, match=f"up: .*{match}"):
        up_rotation(bad)


def test_parse_up_names_and_matrices():
    assert parse_up("Y") == "+y" and parse_up("auto") == "auto" and parse_up("-z") == "-z"
    np.testing.assert_array_equal(parse_up("1,0,0, 0,0,-1, 0,1,0"), up_rotation("y"))
    with pytest.raises(ValueError, match="--up: expected one of"):
        parse_up("sideways")
    with pytest.raises(ValueError, match="reflection"):
        parse_up("1,0,0,0,1,0,0,0,-1")
    with pytest.raises(ValueError, match="nine comma-separated"):
        parse_up("1,2,3")


# ---------------------------------------------------------------------------------- loading
def test_simple_room_loads_exactly_as_before():
    raw = load_mesh(SIMPLE_ROOM)
    w = World.from_file(SIMPLE_ROOM)
    assert w.up == "+z" and w.source == str(SIMPLE_ROOM)
    np.testing.assert_array_equal(w.mesh.vertices, raw.vertices)
    before = OccupancyGrid.from_mesh(raw)
    np.testing.assert_array_equal(w.occupancy.navigable, before.navigable)
    assert w.occupancy.floor_z == before.floor_z


@pytest.mark.skipif(not PUBLIC_ROOM.is_file(), reason="shared/public-meshes is not present")
def test_third_party_room_is_detected_z_up():
    # habitat-sim's test room: a .glb (so +Y by the format) whose geometry is z up
    choice = detect_up_axis(load_mesh(PUBLIC_ROOM), PUBLIC_ROOM)
    assert choice.up == "+z"
    assert choice.footprints["+z"] > 10 * choice.footprints["+y"]
    w = World.from_file(PUBLIC_ROOM)
    assert w.up == "+z" and w.occupancy.area > 80.0


def test_generated_house_with_spec_stays_z_up(tmp_path):
    glb = assets_dir() / "houses" / "house_s0_r3.glb"
    w = World.from_file(glb)
    assert w.spec is not None and w.up == "+z"
    np.testing.assert_array_equal(w.mesh.vertices, load_mesh(glb).vertices)
    with pytest.raises(ValueError, match="up: expected 'auto' or 'z' for the generated house"):
        World.from_file(glb, up="y")
    # the mesh alone (no spec beside it) is detected z up by its geometry
    alone = tmp_path / "house.glb"
    alone.write_bytes(glb.read_bytes())
    assert World.from_file(alone).up == "+z"


@pytest.mark.parametrize("src", [SIMPLE_ROOM, assets_dir() / "houses" / "house_s0_r3.glb"])
def test_same_mesh_written_y_up_and_z_up_loads_to_the_same_world(tmp_path, src):
    z_file = _write_scene(src, tmp_path / "room_z.glb", "z")  # no spec beside: by geometry
    y_file = _write_scene(src, tmp_path / "room_y.glb", "y")
    assert not np.allclose(load_mesh(y_file).bounds, load_mesh(z_file).bounds)  # it did turn
    wz, wy = World.from_file(z_file), World.from_file(y_file)
    assert (wz.up, wy.up) == ("+z", "+y")
    np.testing.assert_allclose(wy.mesh.vertices, wz.mesh.vertices, atol=1e-5, rtol=0)
    np.testing.assert_array_equal(wy.occupancy.navigable, wz.occupancy.navigable)
    assert wy.floor_z == pytest.approx(wz.floor_z, abs=1e-5)
    p = wz.sample_navigable_point(np.random.default_rng(0))[0]
    dz = wz.render_panorama(p, 0.4, resolution=16, ids=False).depth
    dy = wy.render_panorama(p, 0.4, resolution=16, ids=False).depth
    np.testing.assert_allclose(dy, dz, atol=1e-4, rtol=0)
    # explicit values give the same
    np.testing.assert_allclose(
        World.from_file(y_file, up="y").mesh.vertices, wy.mesh.vertices, atol=0, rtol=0
    )
    np.testing.assert_allclose(
        World.from_file(y_file, up=up_rotation("y")).mesh.vertices, wy.mesh.vertices, atol=0
    )


def test_y_up_stage_with_uneven_floor_is_detected_and_navigable(tmp_path):
    # the case: a public y-up glTF stage, 20 x 20 m, uneven floor
    bumpy = _write(*_stage(amplitude=0.2), tmp_path / "bumpy_stage.glb", up="y")
    choice = detect_up_axis(load_mesh(bumpy), bumpy)
    assert choice.up == "+y" and choice.footprints["+y"] > 350.0
    vz, fz = _stage(amplitude=0.01)
    wy = World.from_file(_write(vz, fz, tmp_path / "stage_y.glb", up="y"))
    wz = World.from_file(_write(vz, fz, tmp_path / "stage_z.glb", up="z"))
    assert (wy.up, wz.up) == ("+y", "+z")
    assert wy.occupancy.area > 300.0
    assert wy.occupancy.area == pytest.approx(wz.occupancy.area, abs=1e-9)


def test_obj_and_ply_are_decided_by_geometry(tmp_path):
    v, f = _stage(amplitude=0.0, n=5, size=8.0)
    for ext in ("obj", "ply"):
        for up in ("y", "z"):
            w = World.from_file(_write(v, f, tmp_path / f"stage_{up}.{ext}", up=up))
            assert w.up == f"+{up}"
            np.testing.assert_allclose(w.mesh.vertices.max(0), [4.0, 4.0, 3.0], atol=1e-5)


# ---------------------------------------------------------------------------------- bad input
def _export(mesh: trimesh.Trimesh, path: Path) -> Path:
    mesh.export(path)
    return path


def test_mesh_with_no_floor_in_any_axis(tmp_path):
    # an octahedron: every face normal is 55 degrees from every axis
    octa = trimesh.Trimesh(
        vertices=[[5, 0, 0], [-5, 0, 0], [0, 5, 0], [0, -5, 0], [0, 0, 5], [0, 0, -5]],
        faces=[[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4]]
        + [[2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
    )
    path = _export(octa, tmp_path / "octahedron.glb")
    assert max(floor_footprints(load_mesh(path), tuple(DIRECTIONS)).values()) == 0.0
    with pytest.raises(ValueError) as err:
        World.from_file(path)
    msg = str(err.value)
    assert "octahedron.glb" in msg and "no axis has a floor" in msg and "--up" in msg


def test_floor_in_another_axis_is_suggested(tmp_path):
    v, f = _stage(amplitude=0.0, n=3, size=6.0, wall=None)  # a bare floor
    upside_down = _write(v, f, tmp_path / "upside_down.obj", up="-z")
    with pytest.raises(ValueError, match=r"upside_down\.obj.*pass --up -z"):
        World.from_file(upside_down)
    assert World.from_file(upside_down, up="-z").occupancy.area > 20.0
    y_up = _write(v, f, tmp_path / "floor_y.glb", up="y")
    with pytest.raises(ValueError, match=r"floor_y\.glb.*with up \+z.*pass --up \+y"):
        World.from_file(y_up, up="z")


def test_floor_error_of_a_loaded_world_names_its_file():
    v = np.array([[0, 0, 0], [4, 0, 0], [0, 0, 3]], np.float32)  # one wall, facing -y
    from hnr_taichi.world import mesh_data_from_trimesh

    data = mesh_data_from_trimesh(trimesh.Trimesh(v, [[0, 1, 2]], process=False))
    with pytest.raises(ValueError, match=r"'my_scan\.ply' \(loaded with up \+y\).*--up"):
        _ = World(data, source="my_scan.ply", up="+y").occupancy


def test_explicit_up_against_the_geometry_warns(tmp_path, caplog):
    y_file = _write_scene(SIMPLE_ROOM, tmp_path / "room_y.glb", "y")
    with caplog.at_level("WARNING", logger="hnr_taichi.world.world"):
        w = World.from_file(y_file, up="z")
    assert w.up == "+z"
    assert "room_y.glb" in caplog.text and "is --up right?" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hnr_taichi.world.world"):
        World.from_file(y_file, up="y")
    assert "is --up right?" not in caplog.text


def test_atlas_house_takes_the_up_axis_of_a_mesh_file(tmp_path):
    from hnr_taichi.atlas import AtlasHouse

    house = AtlasHouse(path=str(tmp_path / "stage.glb"), up="y")
    assert house.describe()["up"] == "y"
    with pytest.raises(ValueError, match="up: only a mesh file"):
        AtlasHouse(seed=3, up="y")
    with pytest.raises(ValueError, match="up: only a mesh file"):
        AtlasHouse(path=str(tmp_path / "house.json"), up="z")
    with pytest.raises(ValueError, match="up: expected an axis name"):
        AtlasHouse(path=str(tmp_path / "stage.glb"), up="")
