"""Procedural houses: determinism, catalog, placement rules, .glb + .json round trip."""

import copy
import json

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hnr_taichi.world import (
    HouseSpec,
    World,
    cached_house,
    generate_house,
    load_catalog,
    load_house_spec,
    save_house,
    validate_spec,
)
from hnr_taichi.world.houses import _door_zone, _polys_overlap


@pytest.fixture(scope="module")
def catalog():
    return load_catalog()


def test_catalog_has_20_categories_with_fields(catalog):
    assert len(catalog.categories) >= 20
    for c in catalog.categories.values():
        assert c.colours and c.rooms
        assert all(a <= b for a, b in zip(c.size_min, c.size_max, strict=True))
    # every room type can be furnished
    for rt in ("bedroom", "kitchen", "living room", "bathroom", "office", "hallway", "dining room"):
        assert catalog.for_room(rt), rt


def test_same_seed_same_house(catalog):
    a = generate_house(7, 5, catalog)
    b = generate_house(7, 5, catalog)
    assert a.to_json() == b.to_json()
    c = generate_house(8, 5, catalog)
    assert c.to_json() != a.to_json()


@pytest.mark.parametrize("n_rooms", [2, 5, 8])
def test_generator_rules(catalog, n_rooms):
    spec = generate_house(n_rooms * 13, n_rooms, catalog)
    assert len(spec.rooms) == n_rooms
    assert len(spec.doors) >= n_rooms - 1  # a spanning tree at least
    types = {r.type for r in spec.rooms}
    assert types <= set(catalog.room_types)
    assert len(spec.objects) >= n_rooms  # furnished
    validate_spec(spec, catalog)  # the generator's own output respects the catalog
    fps = [o.footprint() for o in spec.objects]
    for i in range(len(fps)):
        for j in range(i + 1, len(fps)):
            assert not _polys_overlap(fps[i], fps[j]), (spec.objects[i], spec.objects[j])
        for d in spec.doors:
            assert not _polys_overlap(fps[i], _door_zone(d, pad=0.0))
    # objects lie inside their rooms and have the rgb of their catalog colour
    for o in spec.objects:
        lo, hi = spec.rooms[o.room].bounds
        fp = o.footprint()
        assert (fp >= lo - 1e-6).all() and (fp <= hi + 1e-6).all()
        assert tuple(o.rgb) == catalog.colours[o.colour]


def test_doorways_unblocked_and_all_rooms_reachable(catalog):
    spec = generate_house(21, 6, catalog)
    world = World.from_spec(spec, catalog)
    grid = world.occupancy
    for d in spec.doors:
        assert grid.is_navigable(np.array([*d.centre, 0.0])), d
    # every room has navigable floor in the single navigable component
    cells = np.argwhere(grid.navigable)
    xy = grid.cell_centre(cells)
    rooms_reached = set(spec.room_at(xy).tolist())
    assert rooms_reached >= {r.id for r in spec.rooms}
    # rooms on both sides of a door are connected through it
    d = spec.doors[0]
    a, b = (spec.rooms[i] for i in d.rooms)
    pa = np.array([*grid.cell_centre(cells[spec.room_at(xy) == a.id][0]), 0.0])
    pb = np.array([*grid.cell_centre(cells[spec.room_at(xy) == b.id][0]), 0.0])
    assert np.isfinite(grid.geodesic_distance(pa, pb))


def test_spec_violating_catalog_raises(catalog):
    spec = generate_house(3, 3, catalog)
    obj = spec.objects[0]

    bad = copy.deepcopy(spec)
    bad.objects[0].category = "spaceship"
    with pytest.raises(ValueError, match="category"):
        validate_spec(bad, catalog)

    bad = copy.deepcopy(spec)
    bad.objects[0].colour = "ultraviolet"
    with pytest.raises(ValueError, match="colour"):
        validate_spec(bad, catalog)

    bad = copy.deepcopy(spec)
    bad.objects[0].size = [s * 5 for s in obj.size]
    with pytest.raises(ValueError, match="size"):
        validate_spec(bad, catalog)

    bad = copy.deepcopy(spec)
    wrong_room = next(r for r in bad.rooms if r.type not in catalog.categories[obj.category].rooms)
    bad.objects[0].room = wrong_room.id
    with pytest.raises(ValueError, match="allowed in"):
        validate_spec(bad, catalog)

    bad = copy.deepcopy(spec)
    bad.objects.append(copy.deepcopy(bad.objects[0]))
    bad.objects[-1].id = 99
    with pytest.raises(ValueError, match="overlaps"):
        validate_spec(bad, catalog)

    bad = copy.deepcopy(spec)
    bad.objects[0].position = [*bad.doors[0].centre, 0.0]
    with pytest.raises(ValueError, match="door|leaves"):
        validate_spec(bad, catalog)

    with pytest.raises(ValueError, match="n_rooms"):
        generate_house(0, 9, catalog)
    with pytest.raises(TypeError, match="seed"):
        generate_house("zero", 3, catalog)


def test_glb_json_round_trip(tmp_path, catalog):
    spec = generate_house(5, 3, catalog)
    glb, js = save_house(spec, tmp_path / "h5", catalog)
    assert glb.is_file() and js.is_file()
    assert load_house_spec(js).to_json() == spec.to_json()
    loaded = World.from_file(glb)  # picks up h5.json beside it
    built = World.from_spec(spec, catalog)
    assert loaded.spec is not None
    np.testing.assert_allclose(loaded.mesh.bounds, built.mesh.bounds, atol=1e-5)
    assert loaded.mesh.n_faces == built.mesh.n_faces
    # per-face colours and object ids survive the .glb
    assert set(np.unique(loaded.mesh.face_object)) == set(np.unique(built.mesh.face_object))
    p = built.sample_navigable_point(np.random.default_rng(0))[0]
    a = built.render_panorama(p, 0.0, resolution=32)
    b = loaded.render_panorama(p, 0.0, resolution=32)
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-4)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max() <= 2
    np.testing.assert_array_equal(a.object_id, b.object_id)


def test_cache(tmp_path, catalog):
    glb, js = cached_house(4, 2, cache_dir=tmp_path, catalog=catalog)
    mtime = glb.stat().st_mtime_ns
    glb2, _ = cached_house(4, 2, cache_dir=tmp_path, catalog=catalog)
    assert glb2 == glb and glb.stat().st_mtime_ns == mtime  # reused, not rewritten
    assert json.loads(js.read_text())["seed"] == 4
    w = World.from_seed(4, 2, catalog=catalog, cache=True, cache_dir=tmp_path)
    assert w.spec is not None and w.spec.seed == 4 and glb.stat().st_mtime_ns == mtime
    assert w.mesh.n_faces == World.from_seed(4, 2, catalog=catalog).mesh.n_faces


def test_shipped_houses_load():
    from hnr_taichi.world import assets_dir

    files = sorted((assets_dir() / "houses").glob("*.glb"))
    assert len(files) >= 2
    total = sum(f.stat().st_size for f in (assets_dir() / "houses").iterdir())
    assert total < 2_000_000
    for f in files:
        w = World.from_file(f)
        assert w.spec is not None and f.with_suffix(".json").is_file()
        # the shipped spec is what the generator makes for that seed (no drift)
        spec = generate_house(w.spec.seed, len(w.spec.rooms))
        assert spec.to_json() == w.spec.to_json()


@pytest.mark.parametrize("seed,n_rooms", [(1, 6), (3, 8)])
def test_walls_block_and_doors_pass(catalog, seed, n_rooms):
    """Every wall piece is an obstacle in the mesh-derived grid; every doorway is passable."""
    from hnr_taichi.world.houses import _wall_pieces

    spec = generate_house(seed, n_rooms, catalog)
    grid = World.from_spec(spec, catalog).occupancy
    for axis, line, lo, hi in _wall_pieces(spec):
        t = np.linspace(lo + 0.03, hi - 0.03, 12)
        pts = np.stack([t, np.full_like(t, line)] if axis == "x" else [np.full_like(t, line), t], 1)
        ij = grid.cell_of(pts)
        assert not grid.free[ij[:, 0], ij[:, 1]].any(), (axis, line, lo, hi)
    for d in spec.doors:
        assert grid.is_navigable(np.array(d.centre)), d
    # across a wall (away from doors) the way round is much longer than the straight line
    checked = 0
    for axis, line, lo, hi in _wall_pieces(spec):
        mid = 0.5 * (lo + hi)
        c = np.array([mid, line]) if axis == "x" else np.array([line, mid])
        off = np.array([0.0, 0.3]) if axis == "x" else np.array([0.3, 0.0])
        a, b = c - off, c + off
        near_door = any(np.linalg.norm(np.array(d.centre) - c) < 2.0 for d in spec.doors)
        if hi - lo < 1.5 or near_door or not (grid.is_navigable(a) and grid.is_navigable(b)):
            continue
        assert grid.geodesic_distance(a, b) > 1.5, (axis, line, lo, hi)
        checked += 1
    assert checked >= 1


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8))
@example(519, 8)  # a room too small for a sampled size once crashed the generator
def test_any_seed_gives_a_valid_reproducible_house(seed, n_rooms):
    catalog = load_catalog()
    spec = generate_house(seed, n_rooms, catalog)
    validate_spec(spec, catalog)
    assert len(spec.rooms) == n_rooms
    again = HouseSpec.from_dict(json.loads(spec.to_json()))
    assert again.to_json() == generate_house(seed, n_rooms, catalog).to_json()
    # rooms tile the footprint: their areas add up to the bounding rectangle
    lo, hi = spec.bounds
    assert sum(r.area for r in spec.rooms) == pytest.approx(float(np.prod(hi - lo)), rel=1e-6)
