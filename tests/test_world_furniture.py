"""Furniture meshes: every builder stays in its catalog box, and categories that share a size
range differ in shape."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hnr_taichi.world import World, generate_house, load_catalog
from hnr_taichi.world.furniture import FURNITURE_SHAPES, furniture_parts
from hnr_taichi.world.houses import MESH_VERSION, cached_house

TOLERANCE = 0.015  # handles and door panels may stand up to 1.5 cm proud of the box


def _catalog_sizes() -> list[tuple[str, tuple[float, float, float]]]:
    """(shape, size) at the corners and the middle of every catalog category's size range."""
    out = []
    for cat in load_catalog().categories.values():
        lo, hi = np.asarray(cat.size_min), np.asarray(cat.size_max)
        for size in (lo, hi, (lo + hi) / 2, np.array([lo[0], hi[1], lo[2]])):
            out.append((cat.shape, tuple(float(x) for x in size)))
    return out


@pytest.mark.parametrize(("shape", "size"), _catalog_sizes())
def test_parts_stay_in_the_box(shape, size):
    d, w, h = size
    parts = furniture_parts(shape, d, w, h, (200, 100, 50))
    assert parts, shape
    lo = np.min([m.bounds[0] for m, _ in parts], axis=0)
    hi = np.max([m.bounds[1] for m, _ in parts], axis=0)
    top = max(1.0, h) if shape == "bed" else h  # the headboard is 1 m high
    assert lo[0] >= -d / 2 - TOLERANCE and hi[0] <= d / 2 + TOLERANCE, (shape, lo, hi)
    assert lo[1] >= -w / 2 - TOLERANCE and hi[1] <= w / 2 + TOLERANCE, (shape, lo, hi)
    assert lo[2] >= -1e-9 and hi[2] <= top + TOLERANCE, (shape, lo, hi)
    for mesh, colour in parts:
        assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all()
        assert np.asarray(colour).shape == (3,)


def test_every_shape_builds():
    for shape in FURNITURE_SHAPES:
        assert furniture_parts(shape, 0.6, 1.2, 1.0, (1, 2, 3)), shape


def test_body_is_drawn_in_the_object_colour():
    # the colour a caption names must be what most of the object shows
    for shape in FURNITURE_SHAPES:
        parts = furniture_parts(shape, 0.6, 1.0, 1.0, (10, 200, 30))
        area = {}
        for mesh, colour in parts:
            key = tuple(int(c) for c in colour)
            area[key] = area.get(key, 0.0) + float(mesh.area)
        if shape in ("bed", "plant", "tv", "shelf", "shoe_rack"):
            continue  # wooden frame, pot, black screen, books and shoes take most of the area
        own = sum(a for c, a in area.items() if c == (10, 200, 30) or _is_shade(c, (10, 200, 30)))
        assert own >= 0.4 * sum(area.values()), (shape, area)


def _is_shade(colour: tuple[int, ...], base: tuple[int, ...]) -> bool:
    c, b = np.asarray(colour, float), np.asarray(base, float)
    ratio = c[b > 0] / b[b > 0]
    return bool(np.ptp(ratio) < 0.05 and 0.5 <= ratio.mean() <= 1.3)


def test_categories_of_similar_size_differ_in_shape():
    catalog = load_catalog()
    for a, b in itertools.combinations(catalog.categories.values(), 2):
        if a.shape != b.shape:
            continue
        lo = np.maximum(a.size_min, b.size_min)
        hi = np.minimum(a.size_max, b.size_max)
        assert (lo > hi).any(), f"{a.name} and {b.name} share shape {a.shape!r} and size range"


def test_unknown_shape_is_named():
    with pytest.raises(ValueError, match="shape"):
        furniture_parts("spaceship", 1.0, 1.0, 1.0, (1, 2, 3))


def test_cache_key_carries_the_mesh_version(tmp_path):
    glb, js = cached_house(5, 3, cache_dir=tmp_path)
    assert f"m{MESH_VERSION}" in glb.name
    # a world built from the cache is the world built from the spec
    a = World.from_file(glb).mesh
    b = World.from_spec(generate_house(5, 3)).mesh
    assert a.n_faces == b.n_faces
    np.testing.assert_allclose(np.sort(a.vertices, axis=0), np.sort(b.vertices, axis=0), atol=1e-5)


def test_mesh_version_1_is_kept_for_older_specs():
    import dataclasses

    spec = generate_house(7, 3)
    assert spec.mesh_version == MESH_VERSION == 2
    old = dataclasses.replace(spec, mesh_version=1)
    # a spec file without the field was written against version 1
    data = spec.to_dict()
    del data["mesh_version"]
    assert type(spec).from_dict(data).mesh_version == 1
    a, b = World.from_spec(spec).mesh, World.from_spec(old).mesh
    assert a.n_faces > b.n_faces  # version 2 furniture has its parts
    # version 1 builds every cabinet-like category as one box with a front panel
    parts = furniture_parts("washing_machine", 0.6, 0.6, 0.9, (1, 2, 3), version=1)
    assert len(parts) == 2 and np.array_equal(parts[0][1], (1, 2, 3))
    with pytest.raises(ValueError, match="version"):
        furniture_parts("box", 1.0, 1.0, 1.0, (1, 2, 3), version=3)
    with pytest.raises(ValueError, match="mesh_version"):
        from hnr_taichi.world.houses import validate_spec

        validate_spec(dataclasses.replace(spec, mesh_version=9))
