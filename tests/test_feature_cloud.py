"""FeatureCloud (PAPER.md step 1) and RGBPointCloud."""

import math

import numpy as np
import open3d as o3d
import pytest
import torch

from hnr_taichi import geometry
from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud, lift_features, pca_colours
from hnr_taichi.world import World, generate_house


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_spec(generate_house(17, 3))


@pytest.fixture(scope="module")
def pano(world):
    start = world.sample_navigable_point(np.random.default_rng(4))[0]
    return start, world.render_panorama(start, 0.25, resolution=224)


def test_lift_features_equations(pano):
    start, res = pano
    poses = geometry.panorama_poses(start, 0.25)
    feats = torch.randn(12, 7, 7, 16)
    cloud = lift_features(feats, res.depth, poses, keep_invalid=True)
    assert len(cloud) == 12 * 49 and cloud.dim == 16  # 588 per step
    d7 = geometry.downsize_depth(torch.from_numpy(res.depth), 7, 7)
    # size s = (1 / W) tan(HFOV / 2) d with W = 7, HFOV 90
    torch.testing.assert_close(cloud.size, (d7 / 7.0).reshape(-1).to(cloud.size.dtype))
    # positions lie along the region-centre rays at the region depths
    o, r = geometry.camera_rays(poses, 7, 7)
    expected = (o + r * d7[..., None]).reshape(-1, 3).to(cloud.positions.dtype)
    torch.testing.assert_close(cloud.positions, expected)
    # yaw of view 0's centre column (column 3) is the heading
    yaw = cloud.yaw.reshape(12, 7, 7)
    assert float(yaw[0, 3, 3]) == pytest.approx(0.25, abs=1e-6)
    assert float(yaw[3, 3, 3]) == pytest.approx(0.25 + math.pi / 2, abs=1e-6)
    torch.testing.assert_close(cloud.features, feats.reshape(-1, 16))


def test_lifted_points_on_mesh(world, pano):
    start, res = pano
    poses = geometry.panorama_poses(start, 0.25)
    feats = torch.randn(12, 7, 7, 8)
    cloud = lift_features(feats, res.depth, poses, depth_mode="center")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(world.mesh.vertices), o3d.core.Tensor(world.mesh.faces.astype(np.uint32))
    )
    dist = scene.compute_distance(o3d.core.Tensor(cloud.positions.numpy().astype(np.float32)))
    # centre-pixel depth sits half a pixel off the region-centre ray: close to the surface
    assert np.median(dist.numpy()) < 0.02


def test_lifting_invariant_to_rotating_scene_and_poses(pano):
    start, res = pano
    alpha = -1.1
    c, s = math.cos(alpha), math.sin(alpha)
    rz = torch.eye(4, dtype=torch.float64)
    rz[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    poses = geometry.panorama_poses(start, 0.25)
    feats = torch.randn(12, 7, 7, 4, dtype=torch.float64)
    a = lift_features(feats, res.depth, poses)
    b = lift_features(feats, res.depth, rz @ poses)  # same depth: the scene rotated with poses
    torch.testing.assert_close(b.positions, a.positions @ rz[:3, :3].T)
    torch.testing.assert_close(b.size, a.size)
    dyaw = torch.remainder(b.yaw - a.yaw - alpha + math.pi, 2 * math.pi) - math.pi
    assert float(dyaw.abs().max()) < 1e-9


def test_append_save_load(tmp_path, pano):
    start, res = pano
    poses = geometry.panorama_poses(start, 0.25)
    cloud = FeatureCloud.empty(8)
    cloud.add_views(torch.randn(12, 7, 7, 8), res.depth, poses)
    n1 = len(cloud)
    cloud.add_views(torch.randn(12, 7, 7, 8), res.depth, poses)
    assert len(cloud) == 2 * n1 and set(cloud.step.tolist()) == {0, 1}
    path = cloud.save(tmp_path / "cloud.npz")
    assert not list(tmp_path.glob("*.tmp"))  # atomic: no temporary left behind
    back = FeatureCloud.load(path)
    for name in ("features", "positions", "yaw", "size", "step"):
        torch.testing.assert_close(getattr(back, name), getattr(cloud, name))
    with pytest.raises(ValueError, match="path"):
        FeatureCloud.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="path"):
        FeatureCloud.load(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="dim"):
        cloud.append(FeatureCloud.empty(3))


def test_bad_shapes():
    with pytest.raises(ValueError, match="features"):
        lift_features(torch.randn(12, 7, 7), np.ones((12, 7, 7)), torch.eye(4).expand(12, 4, 4))
    with pytest.raises(ValueError, match="depth"):
        lift_features(torch.randn(12, 7, 7, 3), np.ones((11, 7, 7)), torch.eye(4).expand(12, 4, 4))
    with pytest.raises(ValueError, match="poses"):
        lift_features(
            torch.randn(2, 7, 7, 3), np.ones((2, 7, 7)), torch.full((2, 4, 4), float("nan"))
        )
    with pytest.raises(ValueError, match="positions"):
        FeatureCloud(torch.zeros(3, 2), torch.zeros(2, 3), torch.zeros(3), torch.zeros(3))


def test_pca_colours_and_open3d_export(pano):
    start, res = pano
    cloud = lift_features(
        torch.randn(12, 7, 7, 32), res.depth, geometry.panorama_poses(start, 0.25)
    )
    c = pca_colours(cloud.features)
    assert c.shape == (len(cloud), 3) and c.min() >= 0 and c.max() <= 1
    assert c.std(0).min() > 0.05  # three informative channels
    pc = cloud.to_open3d()
    assert len(pc.points) == len(cloud) and pc.has_colors()
    np.testing.assert_allclose(np.asarray(pc.points), cloud.positions.numpy(), atol=1e-6)
    rgb_cloud = FeatureCloud(torch.rand(5, 3), torch.rand(5, 3), torch.zeros(5), torch.zeros(5))
    np.testing.assert_allclose(
        np.asarray(rgb_cloud.to_open3d("rgb").colors), rgb_cloud.features.numpy(), atol=1e-6
    )


def test_rgb_point_cloud_from_views_lifts_strided_pixels(pano):
    start, res = pano
    poses = geometry.panorama_poses(start, 0.25)[:3]
    rgb, depth = res.rgb[:3].copy(), res.depth[:3].copy()
    depth[0, :4, :4] = np.nan  # no return: skipped like 0
    stride = 4
    pc = RGBPointCloud.from_views(rgb, depth, poses, stride=stride)
    d = torch.from_numpy(np.ascontiguousarray(depth[:, ::stride, ::stride]))
    pts, valid = geometry.lift_depth(d, poses)
    assert len(pc) == int(valid.sum()) > 0
    np.testing.assert_allclose(pc.positions.numpy(), pts[valid].numpy(), atol=1e-5)
    col = rgb[:, ::stride, ::stride][valid.numpy()] / 255.0
    np.testing.assert_allclose(pc.colours.numpy(), col, atol=1e-6)
    assert torch.isfinite(pc.positions).all()
    with pytest.raises(ValueError, match="stride"):
        RGBPointCloud.from_views(rgb, depth, poses, stride=0)
    with pytest.raises(ValueError, match="depth"):
        RGBPointCloud.from_views(rgb, depth[:, :-1], poses)


def test_rgb_point_cloud_matches_lifting(pano):
    start, res = pano
    poses = geometry.panorama_poses(start, 0.25)
    full = RGBPointCloud.from_rgbd(res.rgb[:2], res.depth[:2], poses[:2], voxel_size=None)
    pts, valid = geometry.lift_depth(torch.from_numpy(res.depth[:2]), poses[:2])
    ours = pts[valid & (torch.from_numpy(res.depth[:2]) < 10.0)].numpy()
    assert len(full) == len(ours)
    # open3d's create_from_rgbd_image puts every point where our lifting does
    a = np.sort(full.positions.numpy().astype(np.float64), axis=0)
    b = np.sort(ours, axis=0)
    np.testing.assert_allclose(a, b, atol=2e-3)
    # colours come from the image
    assert full.colours.max() <= 1.0 and full.colours.std() > 0.01
    every = RGBPointCloud.from_rgbd(res.rgb, res.depth, poses, voxel_size=None)
    down = RGBPointCloud.from_rgbd(res.rgb, res.depth, poses, voxel_size=0.1)
    # one point per occupied 10 cm voxel (the count depends a little on the grid's offset)
    occupied = len(np.unique(np.floor(every.positions.numpy() / 0.1).astype(np.int64), axis=0))
    assert 0.7 * occupied < len(down) < 1.3 * occupied < len(every)
