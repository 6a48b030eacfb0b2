"""HNRConfig: presets, validation, dict round trip."""

import dataclasses

import pytest

from hnr_taichi.model import HNRConfig


def test_paper_preset_has_the_authors_sizes():
    cfg = HNRConfig.paper()
    assert (cfg.feature_dim, cfg.k_neighbors, cfg.knn_radius, cfg.sample_radius) == (
        512,
        4,
        1.0,
        1.0,
    )
    assert (cfg.n_samples, cfg.near, cfg.far) == (256, 0.0, 10.0)
    assert (cfg.mlp_width, cfg.mlp_layers) == (512, 8)
    assert (cfg.view_dim, cfg.view_layers, cfg.view_heads, cfg.view_ffn) == (512, 4, 8, 2048)
    assert (cfg.n_pano_views, cfg.pano_layers, cfg.rgb_neighbors) == (12, 2, 16)
    assert cfg.dropout == 0.1 and cfg.grid_size == 7 and cfg.n_regions == 49


def test_small_preset_keeps_structure_and_clip_dim():
    small, paper = HNRConfig.small(), HNRConfig.paper()
    assert small.feature_dim == paper.feature_dim == 512
    assert small.k_neighbors == paper.k_neighbors
    assert small.mlp_width < paper.mlp_width and small.view_dim < paper.view_dim
    assert HNRConfig.small(k_neighbors=2).k_neighbors == 2


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        HNRConfig.small().k_neighbors = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("field", "value", "error"),
    [
        ("k_neighbors", 0, ValueError),
        ("k_neighbors", 2.5, TypeError),
        ("knn_radius", -1.0, ValueError),
        ("far", float("nan"), ValueError),
        ("dropout", 1.0, ValueError),
        ("view_heads", 7, ValueError),
        ("precision", "fp16", ValueError),
        ("max_samples_per_ray", 0, ValueError),
        ("use_pos_embedding", 1, TypeError),
    ],
)
def test_validation_names_the_field(field, value, error):
    with pytest.raises(error, match=field):
        HNRConfig.paper(**{field: value})


def test_near_must_be_below_far():
    with pytest.raises(ValueError, match="far"):
        HNRConfig(near=5.0, far=2.0)


def test_dict_round_trip_and_unknown_keys():
    cfg = HNRConfig.small(max_samples_per_ray=8, precision="bf16")
    assert HNRConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="bogus"):
        HNRConfig.from_dict({**cfg.to_dict(), "bogus": 1})
