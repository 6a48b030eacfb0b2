"""Camera conventions and frame conversions (hnr_taichi.geometry)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hnr_taichi import geometry


def test_intrinsics_from_hfov_90():
    k = geometry.intrinsics_from_hfov(224)
    # tan(45 deg) = 1: focal length is half the width
    torch.testing.assert_close(k[0, 0], torch.tensor(112.0, dtype=torch.float64))
    torch.testing.assert_close(k[1, 1], k[0, 0])
    assert k[0, 2] == 112.0 and k[1, 2] == 112.0


def test_intrinsics_bad_input():
    with pytest.raises(ValueError, match="width"):
        geometry.intrinsics_from_hfov(0)
    with pytest.raises(ValueError, match="hfov_deg"):
        geometry.intrinsics_from_hfov(10, hfov_deg=180)
    with pytest.raises(TypeError, match="width"):
        geometry.intrinsics_from_hfov(2.5)


def test_ray_directions_through_pixel_centres():
    d = geometry.ray_directions_camera(2, 2, 90.0)
    # 2 x 2 image with HFOV 90: centres at +-0.5 of the half-width -> +-0.5 in normalised coords
    expected = torch.tensor(
        [[[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0]], [[-0.5, 0.5, 1.0], [0.5, 0.5, 1.0]]],
        dtype=torch.float64,
    )
    torch.testing.assert_close(d, expected)
    # edge rays of a wide image approach the 45 deg field-of-view boundary
    e = geometry.ray_directions_camera(1, 1000, 90.0)
    assert abs(float(e[0, -1, 0]) - 1.0) < 2e-3


def test_camera_to_world_axes_z_up_ccw_yaw():
    m = geometry.camera_to_world([1.0, 2.0, 1.25], math.pi / 2)
    # forward (camera z) is +y for yaw 90 deg, camera y (image down) is world -z
    torch.testing.assert_close(m[:3, 2], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(m[:3, 1], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    # image right (camera x) is world +x when facing +y with z up
    torch.testing.assert_close(m[:3, 0], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    r = m[:3, :3]
    torch.testing.assert_close(r @ r.T, torch.eye(3, dtype=torch.float64))
    assert torch.det(r) > 0.999  # proper rotation
    torch.testing.assert_close(m[:3, 3], torch.tensor([1.0, 2.0, 1.25], dtype=torch.float64))


def test_pitch_tilts_forward_up():
    m = geometry.camera_to_world([0.0, 0.0, 1.0], 0.0, pitch=math.radians(30))
    torch.testing.assert_close(
        m[:3, 2], torch.tensor([math.cos(math.radians(30)), 0.0, 0.5], dtype=torch.float64)
    )
    # the image-down axis stays perpendicular to forward and right
    r = m[:3, :3]
    torch.testing.assert_close(r.T @ r, torch.eye(3, dtype=torch.float64))


def test_right_axis_is_clockwise_of_forward():
    # the right-hand side of a camera looking along +x is -y (z up, CCW yaw)
    m = geometry.camera_to_world([0.0, 0.0, 0.0], 0.0)
    torch.testing.assert_close(m[:3, 0], torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    _, d = geometry.camera_rays(m, 1, 3)
    # rightmost pixel ray points to -y
    assert float(d[0, 2, 1]) < 0 and float(d[0, 0, 1]) > 0


def test_panorama_view_k_looks_at_heading_plus_k30_ccw():
    heading = 0.4
    poses = geometry.panorama_poses([0.0, 0.0, 0.0], heading)
    assert poses.shape == (12, 4, 4)
    for k in range(12):
        f = poses[k, :3, 2]
        yaw = math.atan2(float(f[1]), float(f[0]))
        expected = heading + k * math.radians(30.0)
        assert abs(math.remainder(yaw - expected, 2 * math.pi)) < 1e-9
        assert float(poses[k, 2, 3]) == pytest.approx(geometry.CAMERA_HEIGHT)


def test_panorama_batched():
    poses = geometry.panorama_poses(torch.zeros(5, 3), torch.linspace(0, 1, 5))
    assert poses.shape == (5, 12, 4, 4)
    single = geometry.panorama_poses(torch.zeros(3), 0.5)
    torch.testing.assert_close(poses[2], single)


def test_nan_pose_rejected():
    with pytest.raises(ValueError, match="position"):
        geometry.camera_to_world([float("nan"), 0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="heading"):
        geometry.panorama_poses([0.0, 0.0, 0.0], float("nan"))


def test_lift_depth_known_plane():
    # a camera at the origin looking along +x at a wall 3 m away: z-depth 3 everywhere
    pose = geometry.camera_to_world([0.0, 0.0, 1.0], 0.0)
    depth = torch.full((8, 8), 3.0, dtype=torch.float64)
    pts, valid = geometry.lift_depth(depth, pose)
    assert valid.all()
    torch.testing.assert_close(pts[..., 0], torch.full((8, 8), 3.0, dtype=torch.float64))
    # the top rows are above the camera (image y down = world -z)
    assert float(pts[0, 0, 2]) > 1.0 > float(pts[-1, 0, 2])
    # HFOV 90: the extreme columns reach +-(3 * (1 - 1/8)) sideways
    assert float(pts[0, 0, 1]) == pytest.approx(3.0 * (1 - 1 / 8))


def test_lift_depth_gradients_flow():
    pose = geometry.camera_to_world([0.0, 0.0, 1.0], 0.3).requires_grad_(True)
    depth = torch.rand(4, 4, dtype=torch.float64, requires_grad=True)
    pts, _ = geometry.lift_depth(depth, pose)
    pts.sum().backward()
    assert depth.grad is not None and pose.grad is not None
    assert torch.isfinite(depth.grad).all()


@settings(max_examples=25, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-3.0, 3.0))
def test_lift_rotation_invariance(alpha, yaw):
    """Rotating poses about z rotates lifted points by the same angle."""
    rng = np.random.default_rng(0)
    depth = torch.as_tensor(rng.uniform(0.5, 5.0, (2, 3, 3)))
    poses = torch.stack(
        [
            geometry.camera_to_world([1.0, 2.0, 1.25], yaw),
            geometry.camera_to_world([-1.0, 0.5, 1.25], yaw + 1.0),
        ]
    )
    c, s = math.cos(alpha), math.sin(alpha)
    rz = torch.eye(4, dtype=torch.float64)
    rz[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    p0, _ = geometry.lift_depth(depth, poses)
    p1, _ = geometry.lift_depth(depth, rz @ poses)
    torch.testing.assert_close(p1, p0 @ rz[:3, :3].T, atol=1e-9, rtol=0)
    y0 = geometry.ray_yaws(poses, 3, 3)
    y1 = geometry.ray_yaws(rz @ poses, 3, 3)
    diff = torch.remainder(y1 - y0 - alpha + math.pi, 2 * math.pi) - math.pi
    assert float(diff.abs().max()) < 1e-9


def test_downsize_depth_modes():
    d = torch.zeros(4, 4, dtype=torch.float64)
    d[:2, :2] = torch.tensor([[1.0, 2.0], [3.0, 10.0]])
    d[2:, 2:] = torch.tensor([[0.0, 0.0], [0.0, 5.0]])  # only a quarter valid -> no return
    med = geometry.downsize_depth(d, 2, 2)
    assert float(med[0, 0]) in (2.0, 3.0)  # torch.nanmedian picks the lower middle
    assert float(med[1, 1]) == 0.0
    assert float(geometry.downsize_depth(d, 2, 2, "mean")[0, 0]) == pytest.approx(4.0)
    with pytest.raises(ValueError, match="multiples"):
        geometry.downsize_depth(torch.ones(5, 5), 2, 2)
    with pytest.raises(ValueError, match="mode"):
        geometry.downsize_depth(d, 2, 2, "max")


def test_habitat_position_mapping():
    # Habitat: y up, -z forward. A point 1 m up and 2 m "ahead" (-z) of the origin.
    p = geometry.habitat_to_world_position([0.5, 1.0, -2.0])
    torch.testing.assert_close(p, torch.tensor([0.5, 2.0, 1.0], dtype=torch.float64))
    back = geometry.world_to_habitat_position(p)
    torch.testing.assert_close(back, torch.tensor([0.5, 1.0, -2.0], dtype=torch.float64))
    assert np.linalg.det(geometry.HABITAT_TO_WORLD) == pytest.approx(1.0)


def test_habitat_quaternion_to_yaw():
    # identity: the agent faces Habitat -z, which is world +y -> yaw 90 deg
    assert float(geometry.habitat_quaternion_to_yaw([0, 0, 0, 1])) == pytest.approx(math.pi / 2)
    # 90 deg about Habitat +y (turn left): faces Habitat -x = world -x -> yaw 180 deg
    q = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]
    assert abs(abs(float(geometry.habitat_quaternion_to_yaw(q))) - math.pi) < 1e-9
    # wxyz order gives the same answer
    qw = [q[3], q[0], q[1], q[2]]
    assert abs(abs(float(geometry.habitat_quaternion_to_yaw(qw, order="wxyz"))) - math.pi) < 1e-9
    with pytest.raises(ValueError, match="order"):
        geometry.habitat_quaternion_to_yaw(q, order="zyx")
    with pytest.raises(ValueError, match="rotation"):
        geometry.habitat_quaternion_to_yaw([0, 0, 0, 0])


@settings(max_examples=30, deadline=None)
@given(st.floats(-math.pi, math.pi))
def test_yaw_quaternion_round_trip(yaw):
    q = geometry.yaw_to_habitat_quaternion(yaw)
    back = float(geometry.habitat_quaternion_to_yaw(q))
    assert abs(math.remainder(back - yaw, 2 * math.pi)) < 1e-9
    # the forward vector mapped through the position function agrees with the yaw
    x, y, z, w = (float(v) for v in q)
    fwd_h = np.array([-(2 * (x * z + w * y)), -(2 * (y * z - w * x)), -(1 - 2 * (x * x + y * y))])
    fwd_w = geometry.habitat_to_world_position(fwd_h).numpy()
    assert fwd_w[0] == pytest.approx(math.cos(yaw), abs=1e-9)
    assert fwd_w[1] == pytest.approx(math.sin(yaw), abs=1e-9)


def test_wrap_angle_is_half_open_and_keeps_the_kind_of_its_input():
    wrap = geometry.wrap_angle
    assert wrap(math.pi) == wrap(-math.pi) == -math.pi  # [-pi, pi): +pi maps to -pi
    assert wrap(0) == 0.0 and isinstance(wrap(np.float32(1.0)), float)
    assert wrap(7.0) == pytest.approx(7.0 - 2 * math.pi)
    arr = wrap([3 * math.pi, -7.0])
    assert isinstance(arr, np.ndarray) and arr.dtype == np.float64
    np.testing.assert_allclose(arr, [-math.pi, 2 * math.pi - 7.0])
    t = wrap(torch.tensor([math.pi, 4.0], dtype=torch.float32))
    assert t.dtype == torch.float32
    torch.testing.assert_close(t, torch.tensor([-math.pi, 4.0 - 2 * math.pi]))
    with pytest.raises(TypeError, match="angle"):
        wrap("north")
    assert geometry.N_VIEWS * geometry.VIEW_STEP == pytest.approx(2 * math.pi)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e4, 1e4))
def test_wrap_angle_agrees_for_floats_numpy_and_float64_tensors(a):
    w = geometry.wrap_angle(a)
    assert -math.pi <= w < math.pi and abs(math.remainder(w - a, 2 * math.pi)) < 1e-9
    assert geometry.wrap_angle(np.array([a]))[0] == w
    assert float(geometry.wrap_angle(torch.tensor([a], dtype=torch.float64))[0]) == w
