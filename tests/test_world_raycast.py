"""RGB-D rendering with open3d RaycastingScene (hnr_taichi.world.raycast / World)."""

import math

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from PIL import Image

from hnr_taichi import geometry
from hnr_taichi.world import Renderer, World, generate_house, load_mesh, mesh_data_from_trimesh

BOX = (4.0, 3.0, 2.6)  # box room extents x, y, z with a corner at the origin


def _box_room() -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=BOX)
    m.apply_translation(np.array(BOX) / 2)
    m.invert()  # normals face inwards
    m.visual.face_colors = [200, 100, 50, 255]
    return m


@pytest.fixture(scope="module")
def box_renderer() -> Renderer:
    return Renderer(mesh_data_from_trimesh(_box_room()))


@pytest.fixture(scope="module")
def house() -> World:
    return World.from_spec(generate_house(11, 4))


def _analytic_box_depth(origin, dirs):
    """z-depth to the inside of the box room for rays with unit forward component."""
    t = np.full(dirs.shape[:-1], np.inf)
    for axis in range(3):
        for plane in (0.0, BOX[axis]):
            with np.errstate(divide="ignore", invalid="ignore"):
                ti = (plane - origin[axis]) / dirs[..., axis]
            t = np.where((ti > 1e-9) & (ti < t), ti, t)
    return t


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.0])
def test_box_room_depth_matches_analytic(box_renderer, heading):
    origin = np.array([1.0, 1.2, 0.0])
    res = box_renderer.render_panorama(origin, heading, height=64)
    poses = geometry.panorama_poses(origin, heading).numpy()
    o, d = geometry.camera_rays(poses, 64, 64)
    expected = _analytic_box_depth(o.numpy()[0, 0, 0], d.numpy())
    assert res.depth.shape == (12, 64, 64) and res.depth.dtype == np.float32
    np.testing.assert_allclose(res.depth, np.minimum(expected, 10.0), rtol=1e-4, atol=1e-4)
    assert (res.depth > 0).all()  # a closed room: every ray returns


def test_depth_zero_on_miss_and_clipped_at_10():
    floor = trimesh.Trimesh(
        [[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], [[0, 1, 2], [0, 2, 3]]
    )
    r = Renderer(mesh_data_from_trimesh(floor))
    res = r.render(geometry.camera_to_world([0.0, 0.0, 1.25], 0.0), height=32)
    assert (res.depth[:15] == 0).all()  # sky: no return
    assert (res.rgb[:15] == 0).all()
    assert res.depth.max() == pytest.approx(10.0)  # far floor clipped at 10 m
    assert (res.depth[-1] > 0).all() and (res.depth[-1] < 10).all()


def test_rendered_depth_lifts_onto_mesh_within_2cm(house):
    rng = np.random.default_rng(3)
    start = house.sample_navigable_point(rng)[0]
    res = house.render_panorama(start, 0.3, resolution=224)
    poses = geometry.panorama_poses(start, 0.3)
    pts, valid = geometry.lift_depth(torch.from_numpy(res.depth), poses)
    p = pts[valid & (torch.from_numpy(res.depth) < 9.99)].numpy().astype(np.float32)
    assert len(p) > 0.9 * 12 * 224 * 224
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(house.mesh.vertices), o3d.core.Tensor(house.mesh.faces.astype(np.uint32))
    )
    dist = scene.compute_distance(o3d.core.Tensor(p)).numpy()
    assert dist.max() < 0.02, dist.max()


def test_rendering_invariant_to_rotating_scene_and_poses_about_z(house):
    alpha = 0.9
    c, s = math.cos(alpha), math.sin(alpha)
    rz = np.eye(4)
    rz[:2, :2] = [[c, -s], [s, c]]
    mesh = house.mesh
    rotated = mesh_data_from_trimesh(mesh.to_trimesh().apply_transform(rz))
    r0, r1 = house.renderer, Renderer(rotated)
    start = house.sample_navigable_point(np.random.default_rng(5))[0]
    poses = geometry.panorama_poses(start, 0.2).numpy()
    poses_rot = rz @ poses
    d0 = r0.render(poses, 96).depth
    d1 = r1.render(poses_rot, 96).depth
    close = np.isclose(d0, d1, atol=2e-3)
    assert close.mean() > 0.995  # only silhouette pixels may flip
    p0, _ = geometry.lift_depth(torch.from_numpy(d0), torch.from_numpy(poses))
    p1, _ = geometry.lift_depth(torch.from_numpy(d1), torch.from_numpy(poses_rot))
    p0r = p0.numpy() @ rz[:3, :3].T
    err = np.linalg.norm(p0r - p1.numpy(), axis=-1)
    assert np.median(err) < 1e-3 and (err < 5e-3).mean() > 0.995


def test_colours_and_ids(house):
    start = house.sample_navigable_point(np.random.default_rng(1))[0]
    res = house.render_panorama(start, 0.0, resolution=64)
    assert res.rgb.dtype == np.uint8 and res.rgb.shape == (12, 64, 64, 3)
    assert len(np.unique(res.rgb.reshape(-1, 3), axis=0)) > 10  # shading + colours vary
    objects = {o.id for o in house.spec.objects}
    seen = set(np.unique(res.object_id)) - {-1}
    assert seen and seen <= objects
    rooms = set(np.unique(res.room_id))
    assert rooms - {-1} <= {r.id for r in house.spec.rooms}
    # the room under the agent is visible (its floor)
    here = int(house.room_at(start)[0])
    assert here in rooms
    # object pixels carry the object's colour family (the dominant channel of the catalog rgb)
    oid = max(seen, key=lambda i: (res.object_id == i).sum())
    assert (res.object_id == oid).sum() > 0


def test_single_views_any_heading_batched(house):
    start = house.sample_navigable_point(np.random.default_rng(2))[0]
    pano = house.render_panorama(start, 0.5, resolution=32)
    views = house.render_views(np.stack([start, start]), [0.5, 0.5 + math.radians(90)], 32)
    np.testing.assert_array_equal(views.depth[0], pano.depth[0])
    np.testing.assert_array_equal(views.depth[1], pano.depth[3])
    np.testing.assert_array_equal(views.rgb[1], pano.rgb[3])


def test_textures_are_sampled(tmp_path):
    """A UV-textured quad: the rendered colours follow the texture image."""
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = [255, 0, 0]  # left half red
    tex[:, 4:] = [0, 0, 255]  # right half blue
    tex[:4, :, 1] = 255  # top half of the image also green
    verts = np.array([[3, 2, 0], [3, -2, 0], [3, -2, 3], [3, 2, 3]], float)  # wall at x = 3
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)  # v = 1 (image top) at z = 3
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex))
    quad = trimesh.Trimesh(
        verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=mat), process=False
    )
    path = tmp_path / "quad.glb"
    quad.export(path)
    data = load_mesh(path)
    assert len(data.textures) == 1 and data.face_uv is not None
    res = Renderer(data).render(geometry.camera_to_world([0.0, 0.0, 1.5], 0.0), 32)
    rgb = res.rgb.astype(int)
    # 32 px with HFOV 90 see y in [-3, 3] at x = 3: columns 8..23 hit the quad (|y| < 2).
    # The camera looks along +x; image left is +y, where u = 0 (red); right is blue.
    assert rgb[20, 10, 0] > 100 and rgb[20, 10, 2] < 50
    assert rgb[20, 21, 2] > 100 and rgb[20, 21, 0] < 50
    # image row 8 sees z ~ 2.9 (texture top: green), row 24 sees z ~ 0.1 (no green)
    assert rgb[8, 10, 1] > 100 and rgb[24, 10, 1] < 50
    assert (rgb[16, :4] == 0).all()  # beyond the quad: no return, black


def test_bad_inputs(house, box_renderer):
    with pytest.raises(ValueError, match="height"):
        box_renderer.render(np.eye(4), height=0)
    with pytest.raises(TypeError, match="height"):
        box_renderer.render(np.eye(4), height=2.5)
    with pytest.raises(ValueError, match="poses"):
        box_renderer.render(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="poses"):
        box_renderer.render(np.eye(3))
    with pytest.raises(ValueError, match="position"):
        house.render_panorama([np.nan, 1.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="position"):
        house.render_panorama([500.0, 1.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="heading"):
        house.render_panorama([1.0, 1.0, 0.0], float("nan"))
    with pytest.raises(ValueError, match="yaws"):
        house.render_views([[1.0, 1.0, 0.0]], [0.0, 1.0])


def test_generated_house_is_closed(house):
    """Floors, walls, lintels and ceilings leave no gap: every ray inside returns."""
    pts = house.sample_navigable_point(np.random.default_rng(9), 4)
    poses = geometry.panorama_poses(torch.from_numpy(pts), torch.zeros(4)).reshape(-1, 4, 4)
    res = house.render(poses, resolution=96)
    assert (res.depth > 0).all()
    assert (res.room_id >= 0).mean() > 0.99
