"""Bad input gets a clear error naming the argument; never a crash or garbage."""

import math

import pytest
import torch

import hnr_taichi as ht


@pytest.fixture(scope="module")
def grid():
    return ht.build_hash_grid(torch.rand(50, 3), 0.5)


@pytest.mark.parametrize(
    ("points", "cell", "exc", "match"),
    [
        (
            torch.rand(5, 2),
            0.5,
            ValueError,
            r"points: expected shape \[n_points, 3\], got \(5, 2\)",
        ),
        (torch.rand(5), 0.5, ValueError, r"points: expected shape"),
        (torch.rand(5, 3).long(), 0.5, TypeError, r"points: expected dtype float32 or float64"),
        (torch.tensor([[0.0, math.nan, 0.0]]), 0.5, ValueError, r"points: expected finite"),
        (torch.tensor([[0.0, math.inf, 0.0]]), 0.5, ValueError, r"points: expected finite"),
        ([[0.0, 0.0, 0.0]], 0.5, TypeError, r"points: expected a torch.Tensor"),
        (torch.rand(5, 3), 0.0, ValueError, r"cell_size: expected a positive finite"),
        (torch.rand(5, 3), math.nan, ValueError, r"cell_size: expected a positive finite"),
        (torch.rand(5, 3), "1", TypeError, r"cell_size"),
        (
            torch.tensor([[1e300, 0.0, 0.0]], dtype=torch.float64),
            0.5,
            ValueError,
            r"points: .*too large",
        ),
    ],
)
def test_build_errors(points, cell, exc, match):
    with pytest.raises(exc, match=match):
        ht.build_hash_grid(points, cell)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"k": 0}, ValueError, r"k: expected an int >= 1, got 0"),
        ({"k": 1000}, ValueError, r"k: expected an int <= 64"),
        ({"k": 2.5}, TypeError, r"k: expected an int"),
        ({"radius": math.inf}, ValueError, r"radius: expected a positive finite number"),
        ({"radius": -1.0}, ValueError, r"radius: expected a positive finite number"),
        (
            {"queries": torch.rand(4, 3, dtype=torch.float64)},
            TypeError,
            r"queries: expected dtype torch.float32",
        ),
        ({"queries": torch.rand(4, 4)}, ValueError, r"queries: expected shape \[n_queries, 3\]"),
        (
            {"queries": torch.tensor([[math.nan, 0.0, 0.0]])},
            ValueError,
            r"queries: expected finite",
        ),
        ({"grid": torch.rand(3, 3)}, TypeError, r"grid: expected a HashGrid"),
    ],
)
def test_knn_errors(grid, kwargs, exc, match):
    args = {"grid": grid, "queries": torch.rand(4, 3), "k": 4, "radius": 0.5} | kwargs
    with pytest.raises(exc, match=match):
        ht.radius_knn(**args)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"near": 2.0, "far": 1.0}, ValueError, r"far: expected far > near"),
        ({"near": 1.0, "far": 1.0}, ValueError, r"far: expected far > near"),
        ({"near": -1.0}, ValueError, r"near: expected a value >= 0"),
        ({"far": math.nan}, ValueError, r"far: expected a finite number"),
        ({"n_samples": 0}, ValueError, r"n_samples: expected an int >= 1, got 0"),
        ({"radius": 0.0}, ValueError, r"radius: expected a positive finite"),
        ({"max_per_ray": 0}, ValueError, r"max_per_ray: expected an int >= 1"),
        ({"directions": torch.zeros(2, 3)}, ValueError, r"directions: expected non-zero"),
        (
            {"directions": torch.rand(3, 3)},
            ValueError,
            r"directions: expected shape \[n_rays, 3\] with n_rays = 2",
        ),
        (
            {"origins": torch.tensor([[0.0, math.nan, 0.0]] * 2)},
            ValueError,
            r"origins: expected finite",
        ),
        ({"origins": torch.rand(2, 3, dtype=torch.float64)}, TypeError, r"origins: expected dtype"),
    ],
)
def test_sample_rays_errors(grid, kwargs, exc, match):
    args = {
        "grid": grid,
        "origins": torch.rand(2, 3),
        "directions": torch.rand(2, 3) + 0.1,
        "near": 0.0,
        "far": 4.0,
        "n_samples": 8,
        "radius": 0.5,
    } | kwargs
    with pytest.raises(exc, match=match):
        ht.sample_rays(**args)


def _packed():
    return {
        "sigmas": torch.rand(6),
        "values": torch.rand(6, 3),
        "deltas": torch.full((6,), 0.1),
        "ray_indices": torch.tensor([0, 0, 1, 1, 1, 2]),
        "n_rays": 3,
    }


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        (
            {"values": torch.rand(5, 3)},
            ValueError,
            r"values: expected shape \[n_samples, c\] with n_samples = 6",
        ),
        ({"sigmas": -torch.rand(6)}, ValueError, r"sigmas: expected finite values >= 0"),
        (
            {"sigmas": torch.full((6,), math.nan)},
            ValueError,
            r"sigmas: expected finite values >= 0",
        ),
        ({"deltas": torch.rand(5)}, ValueError, r"deltas: expected shape \[n_samples\] = \[6\]"),
        (
            {"ray_indices": torch.tensor([0, 1, 0, 1, 1, 2])},
            ValueError,
            r"ray_indices: expected a non-decreasing",
        ),
        (
            {"ray_indices": torch.tensor([0, 0, 1, 1, 1, 3])},
            ValueError,
            r"ray_indices: expected values in \[0, n_rays = 3\)",
        ),
        ({"ray_indices": torch.rand(6)}, TypeError, r"ray_indices: expected dtype int32 or int64"),
        ({"n_rays": None}, ValueError, r"n_rays: expected an int >= 0"),
        (
            {"values": torch.rand(6, 3, dtype=torch.float64)},
            TypeError,
            r"values: expected dtype torch.float32",
        ),
        ({"t": torch.rand(4)}, ValueError, r"t: expected shape \[n_samples\] = \[6\]"),
    ],
)
def test_composite_errors(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        ht.composite(**(_packed() | kwargs))


def test_composite_dense_shape_errors():
    with pytest.raises(ValueError, match=r"values: expected shape \[n_rays, n_samples, c\]"):
        ht.composite(torch.rand(2, 4), torch.rand(2, 5, 3), torch.tensor(0.1))
    with pytest.raises(ValueError, match=r"deltas: expected shape broadcastable"):
        ht.composite(torch.rand(2, 4), torch.rand(2, 4, 3), torch.rand(3))
    with pytest.raises(ValueError, match=r"n_rays: expected 2"):
        ht.composite(torch.rand(2, 4), torch.rand(2, 4, 3), torch.tensor(0.1), n_rays=3)


def test_wrong_device_is_a_clear_error(grid):
    meta = torch.rand(4, 3, device="meta")
    with pytest.raises(ValueError, match=r"queries: expected a tensor on 'cpu'"):
        ht.radius_knn(grid, meta, 4, 0.5)
    with pytest.raises(ValueError, match=r"points: expected a tensor on 'cpu'"):
        ht.build_hash_grid(meta, 0.5)


def test_indoor_cloud_too_small_names_size():
    from hnr_taichi.workloads import indoor_cloud

    with pytest.raises(ValueError, match="size: expected at least 8 m"):
        indoor_cloud(100, size=(6.0, 6.0, 3.0))
    assert indoor_cloud(100, size=(8.0, 8.0, 3.0)).shape == (100, 3)
