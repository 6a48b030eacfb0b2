"""Fuzzing of the public ops and loaders with hypothesis.

Inputs: shapes (empty, one element, wrong rank or trailing size), dtypes (float16/32/64, int,
bool), NaN / inf, huge (1e30) and tiny values, non-contiguous (transposed, strided) tensors,
bad scalars; for the loaders random bytes, random JSON, mutated valid files.

The property everywhere: the process never crashes, and every call either returns a result that
satisfies the op's invariants (checked against the pure-torch reference where there is one) or
raises ValueError / TypeError whose message starts with the name of the offending argument (the
loaders: names the file).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import os
import tempfile
from pathlib import Path

import pytest
import torch
from helpers import tiny_episodes, tiny_world
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import hnr_taichi as ht
from hnr_taichi import reference
from hnr_taichi.checkpoint import load_checkpoint, save_checkpoint
from hnr_taichi.feature_cloud import FeatureCloud

# HNR_FUZZ_EXAMPLES=500 for a longer, randomised hunt; by default 40 derandomised examples
_EXAMPLES = int(os.environ.get("HNR_FUZZ_EXAMPLES", "0"))
FUZZ = settings(
    max_examples=_EXAMPLES or 40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    derandomize=not _EXAMPLES,
    database=None,
)
SPECIALS = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, -0.0, 1e-30, 3e38]
# valid dtypes drawn more often, so that the success path is exercised too
DTYPES = [torch.float32] * 3 + [torch.float64] * 2 + [torch.float16, torch.int64, torch.bool]
LAYOUTS = ["contiguous", "contiguous", "transposed", "strided"]
BAD_SCALARS = [math.nan, math.inf, -math.inf, -1.0, 0.0, 1e30, 1e-30, True, "1", None, 2.5]


def _expect_named(error: Exception, names: tuple[str, ...]) -> None:
    """The error is ValueError or TypeError and its message starts with one of ``names``."""
    assert isinstance(error, (ValueError, TypeError)), repr(error)
    head = str(error).split(":", 1)[0]
    assert head in names, f"message does not name one of {names}: {error}"


def _layout(x: torch.Tensor, layout: str, requires_grad: bool = False) -> torch.Tensor:
    """``x``'s values as a contiguous, transposed or strided (every other row) tensor."""
    rg = requires_grad and x.is_floating_point()
    if layout == "transposed" and x.ndim == 2:
        base = x.t().contiguous().requires_grad_(rg)
        return base.t()
    if layout == "strided" and x.ndim >= 1:
        base = torch.zeros((2 * x.shape[0], *x.shape[1:]), dtype=x.dtype)
        base[::2] = x
        return base.requires_grad_(rg)[::2]
    return x.clone().requires_grad_(rg)


@st.composite
def tensors(draw, shape, dtypes=DTYPES, scales=(1.0, 3.0, 1e3), specials=True, grad=False):
    """A tensor of ``shape`` (a tuple or a strategy): uniform values in [-scale, scale], a few
    special values, one of ``dtypes`` and a layout."""
    shape = draw(shape) if isinstance(shape, st.SearchStrategy) else shape
    dtype = draw(st.sampled_from(dtypes))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    x = (torch.rand(shape, generator=g, dtype=torch.float64) * 2 - 1) * draw(
        st.sampled_from(scales)
    )
    if specials and x.numel():
        for _ in range(draw(st.sampled_from([0, 0, 1, 2]))):
            x.view(-1)[draw(st.integers(0, x.numel() - 1))] = draw(st.sampled_from(SPECIALS))
    if dtype == torch.bool:
        x = x > 0
    elif not dtype.is_floating_point:
        x = torch.nan_to_num(x, nan=0.0, posinf=1e9, neginf=-1e9).clamp(-1e9, 1e9).round().to(dtype)
    else:
        x = x.to(dtype)
    return _layout(x, draw(st.sampled_from(LAYOUTS)), grad)


def point_shapes(max_n: int = 40):
    good = st.tuples(st.integers(0, max_n), st.just(3))
    bad = st.one_of(
        st.tuples(st.integers(0, 4), st.integers(0, 5)),
        st.tuples(st.integers(0, 4)),
        st.tuples(st.integers(0, 3), st.integers(1, 3), st.just(3)),
        st.just(()),
    )
    return st.one_of(good, good, good, bad)


scalars = st.one_of(
    st.sampled_from([0.05, 0.3, 1.0, 2.5]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(BAD_SCALARS),
)
ints = st.one_of(st.integers(-2, 70), st.sampled_from([2**40, 1.5, True, "4", None]))


def _grid_or_none(points: torch.Tensor, cell: float):
    try:
        return ht.build_hash_grid(points, cell)
    except (ValueError, TypeError) as error:
        _expect_named(error, ("points", "cell_size"))
        return None


def _finite(x: torch.Tensor) -> bool:
    return bool(torch.isfinite(x).all()) if x.numel() else True


# ----------------------------------------------------------------------------- neighbours


@FUZZ
@given(points=tensors(point_shapes()), cell=scalars)
def test_fuzz_build_hash_grid(points, cell):
    grid = _grid_or_none(points, cell)
    if grid is None:
        return
    n = points.shape[0]
    assert grid.n_points == n and grid.layout in ("dense", "hash")
    if grid.layout == "hash":
        assert grid.table_size & (grid.table_size - 1) == 0
    assert int(grid.cell_count.sum()) == n
    order = grid.order.long()
    assert torch.equal(torch.sort(order).values, torch.arange(n))
    assert torch.equal(grid.sorted_points, points.detach()[order])


@FUZZ
@given(
    points=tensors(
        st.tuples(st.integers(0, 30), st.just(3)), dtypes=[torch.float32, torch.float64]
    ),
    queries=tensors(point_shapes(20)),
    cell=st.sampled_from([0.1, 0.5, 1.0, 1e-3]),
    k=ints,
    radius=scalars,
)
def test_fuzz_radius_knn(points, queries, cell, k, radius):
    grid = _grid_or_none(points, cell)
    assume(grid is not None)
    try:
        nb = ht.radius_knn(grid, queries, k, radius)
    except (ValueError, TypeError) as error:
        _expect_named(error, ("queries", "k", "radius"))
        return
    n_q, n_p = queries.shape[0], points.shape[0]
    assert nb.idx.shape == (n_q, k) and nb.idx.dtype == torch.int64
    assert ((nb.idx >= -1) & (nb.idx < n_p)).all()
    valid = nb.idx >= 0
    assert torch.equal(nb.counts, valid.sum(1))
    assert torch.isinf(nb.dist[~valid]).all()
    assert (nb.dist[valid] <= radius * (1 + 1e-6)).all()
    want = reference.radius_knn(
        points.detach().contiguous(), queries.detach().contiguous(), k, radius
    )
    assert torch.equal(nb.idx, want.idx)


@FUZZ
@given(
    points=tensors(
        st.tuples(st.integers(0, 30), st.just(3)), dtypes=[torch.float32, torch.float64]
    ),
    queries=tensors(point_shapes(20)),
    radius=scalars,
)
def test_fuzz_any_within(points, queries, radius):
    grid = _grid_or_none(points, 0.5)
    assume(grid is not None)
    try:
        hit = ht.any_within(grid, queries, radius)
    except (ValueError, TypeError) as error:
        _expect_named(error, ("queries", "radius"))
        return
    assert hit.shape == (queries.shape[0],) and hit.dtype == torch.bool
    want = reference.radius_knn(
        points.detach().contiguous(), queries.detach().contiguous(), 1, radius
    )
    assert torch.equal(hit, want.counts > 0)


# ----------------------------------------------------------------------------- sampling

ray_shapes = st.one_of(
    st.tuples(st.integers(0, 6), st.just(3)),
    st.tuples(st.integers(0, 6), st.just(3)),
    st.tuples(st.integers(0, 3), st.integers(0, 4)),
)


@FUZZ
@given(
    origins=tensors(ray_shapes, scales=(1.0, 3.0, 1e6)),
    directions=tensors(ray_shapes),
    near=st.one_of(st.sampled_from([0.0, 0.5]), scalars),
    far=st.one_of(st.sampled_from([3.0, 8.0]), scalars),
    n_samples=st.one_of(st.integers(1, 40), ints),
    radius=st.one_of(st.sampled_from([0.3, 1.0]), scalars),
    max_per_ray=st.one_of(st.none(), st.integers(-1, 5), st.sampled_from([1.5, True])),
)
def test_fuzz_sample_rays(origins, directions, near, far, n_samples, radius, max_per_ray):
    g = torch.Generator().manual_seed(3)
    dtype = origins.dtype if origins.dtype in (torch.float32, torch.float64) else torch.float32
    points = (torch.rand(60, 3, generator=g, dtype=torch.float64) * 6 - 3).to(dtype)
    grid = ht.build_hash_grid(points, 1.0)
    try:
        s = ht.sample_rays(grid, origins, directions, near, far, n_samples, radius, max_per_ray)
    except (ValueError, TypeError) as error:
        _expect_named(
            error, ("origins", "directions", "near", "far", "n_samples", "radius", "max_per_ray")
        )
        return
    n_rays = origins.shape[0]
    ri = s.ray_indices
    assert s.n_rays == n_rays and ri.dtype == torch.int64
    assert ((ri >= 0) & (ri < n_rays)).all() and (ri[1:] >= ri[:-1]).all()
    assert ((s.t >= near) & (s.t <= far)).all()
    same = ri[1:] == ri[:-1]
    assert (s.t[1:][same] >= s.t[:-1][same]).all()
    torch.testing.assert_close(s.delta, torch.full_like(s.t, (far - near) / n_samples))
    if max_per_ray is not None:
        assert (torch.bincount(ri, minlength=n_rays) <= max_per_ray).all()
    assert _finite(s.positions)
    want = reference.sample_rays(
        points, origins.detach(), directions.detach(), near, far, n_samples, radius, max_per_ray
    )
    scale = directions.detach().abs().amax(1)
    if bool(((scale > 1e-15) & (scale < 1e15)).all()):
        # the reference normalises without scaling: compare where its norm does not overflow
        assert torch.equal(ri, want.ray_indices) and torch.equal(s.t, want.t)


@FUZZ
@given(
    near=scalars,
    far=scalars,
    n_samples=ints,
    dtype=st.sampled_from([torch.float32, torch.float64, torch.float16, torch.int64, "float32"]),
)
def test_fuzz_sample_times(near, far, n_samples, dtype):
    try:
        t = ht.ops.sample_times(near, far, n_samples, dtype=dtype, device=torch.device("cpu"))
    except (ValueError, TypeError) as error:
        _expect_named(error, ("near", "far", "n_samples", "dtype"))
        return
    assert t.shape == (n_samples,) and t.dtype == dtype
    # increasing up to the dtype's resolution
    assert ((t >= near) & (t <= far)).all() and (t[1:] >= t[:-1]).all()


# ----------------------------------------------------------------------------- compositing


@st.composite
def packed_inputs(draw):
    n = draw(st.integers(0, 24))
    c = draw(st.integers(0, 4))
    n_rays = draw(st.one_of(st.integers(0, 6), st.integers(0, 6), ints))
    flt = [torch.float32] * 3 + [torch.float64] * 2 + [torch.float16, torch.int64]
    sigmas = draw(tensors((n,), dtypes=flt, scales=(1.0, 10.0, 1e4), grad=True))
    if sigmas.is_floating_point() and draw(st.booleans()):  # mostly valid (>= 0) densities
        sigmas = sigmas.detach().abs().requires_grad_()
    vshape = st.sampled_from([(n, c), (n, c), (max(n - 1, 0), c), (n,)])
    values = draw(tensors(vshape, dtypes=flt, grad=True))
    deltas = draw(tensors(st.sampled_from([(n,), (n,), (n + 1,)]), dtypes=flt, scales=(0.1, 1.0)))
    if deltas.is_floating_point():
        deltas = deltas.abs()
    hi = (
        n_rays
        if isinstance(n_rays, int) and not isinstance(n_rays, bool) and 0 < n_rays < 100
        else 3
    )
    g = torch.Generator().manual_seed(draw(st.integers(0, 1000)))
    ri = torch.randint(0, hi, (n,), generator=g)
    kind = draw(
        st.sampled_from(
            ["sorted", "sorted", "sorted", "unsorted", "out_of_range", "float", "int32"]
        )
    )
    if kind != "unsorted":
        ri = torch.sort(ri).values
    if kind == "out_of_range" and n:
        ri[-1] = hi + draw(st.integers(0, 3))
    if kind == "float":
        ri = ri.float()
    if kind == "int32":
        ri = ri.int()
    ri = _layout(ri, draw(st.sampled_from(LAYOUTS)))
    t = draw(st.one_of(st.none(), tensors((n,), dtypes=flt, scales=(1.0, 5.0))))
    return sigmas, values, deltas, ri, n_rays, t


def _check_composite(out, sigmas, values, deltas, ray_indices, n_rays, t):
    w, trans = out.weights, out.transmittance
    if not (_finite(sigmas) and _finite(values) and _finite(deltas) and (t is None or _finite(t))):
        return
    f64 = [None if x is None else x.detach().double() for x in (sigmas, values, deltas, t)]
    want = reference.composite(f64[0], f64[1], f64[2], ray_indices, n_rays, f64[3])
    assert ((w >= 0) & (w <= 1 + 1e-6)).all() and ((trans >= 0) & (trans <= 1 + 1e-6)).all()
    assert (out.opacity <= 1 + 1e-5).all()
    tol = (
        {"rtol": 1e-4, "atol": 1e-4}
        if sigmas.dtype == torch.float32
        else {"rtol": 1e-9, "atol": 1e-9}
    )
    # the cumsum reference cancels catastrophically once sum(sigma * delta) is huge (1e30):
    # compare where it is accurate (the kernel's running product is exact there too)
    accurate = float((f64[0] * f64[2]).abs().sum()) < 1e3 and float(f64[1].abs().sum()) < 1e6
    if accurate:
        torch.testing.assert_close(out.values.double(), want.values, **tol)
        torch.testing.assert_close(out.opacity.double(), want.opacity, **tol)
    loss = out.values.sum() + out.opacity.sum() + (out.depth.sum() if out.depth is not None else 0)
    if loss.requires_grad:
        loss.backward()
        for x in (sigmas, values):
            if x.grad_fn is None and x.requires_grad:
                assert x.grad is None or _finite(x.grad)


@FUZZ
@given(inputs=packed_inputs())
def test_fuzz_composite_packed(inputs):
    sigmas, values, deltas, ri, n_rays, t = inputs
    try:
        out = ht.composite(sigmas, values, deltas, ri, n_rays, t=t)
    except (ValueError, TypeError) as error:
        _expect_named(error, ("sigmas", "values", "deltas", "ray_indices", "n_rays", "t"))
        return
    assert out.values.shape == (n_rays, values.shape[1]) and out.weights.shape == sigmas.shape
    assert (out.depth is None) == (t is None)
    _check_composite(out, sigmas, values, deltas, ri, n_rays, t)


@st.composite
def dense_inputs(draw):
    n_r, n_s, c = draw(st.integers(0, 5)), draw(st.integers(0, 8)), draw(st.integers(0, 3))
    flt = [torch.float32] * 3 + [torch.float64] * 2 + [torch.float16, torch.bool]
    sigmas = draw(tensors(st.sampled_from([(n_r, n_s), (n_r, n_s), (n_s,)]), dtypes=flt, grad=True))
    if sigmas.is_floating_point() and draw(st.booleans()):
        sigmas = sigmas.detach().abs().requires_grad_()
    values = draw(
        tensors(st.sampled_from([(n_r, n_s, c), (n_r, n_s, c), (n_r, n_s)]), dtypes=flt, grad=True)
    )
    bshape = st.sampled_from([(n_r, n_s), (n_s,), (1,), (), (n_r, 1), (n_s + 1,), (2, n_r, n_s)])
    deltas = draw(
        tensors(bshape, dtypes=flt, scales=(0.1, 1.0)).map(
            lambda x: x.abs() if x.is_floating_point() else x
        )
    )
    t = draw(st.one_of(st.none(), tensors(bshape, dtypes=flt, scales=(1.0, 5.0))))
    n_rays = draw(st.one_of(st.none(), st.none(), st.just(n_r), ints))
    return sigmas, values, deltas, n_rays, t


@FUZZ
@given(inputs=dense_inputs())
def test_fuzz_composite_dense(inputs):
    sigmas, values, deltas, n_rays, t = inputs
    try:
        out = ht.composite(sigmas, values, deltas, None, n_rays, t=t)
    except (ValueError, TypeError) as error:
        _expect_named(error, ("sigmas", "values", "deltas", "n_rays", "t"))
        return
    n_r, n_s = sigmas.shape
    assert out.values.shape == (n_r, values.shape[2]) and out.weights.shape == (n_r, n_s)
    d = deltas.detach().expand(n_r, n_s)
    tt = None if t is None else t.detach().expand(n_r, n_s)
    _check_composite(out, sigmas, values, d, None, n_r, tt)


# ----------------------------------------------------------------------------- feature cloud


@FUZZ
@given(
    n=st.integers(0, 6),
    d=st.integers(0, 4),
    data=st.data(),
)
def test_fuzz_feature_cloud(n, d, data):
    def shape_of(good):
        return st.sampled_from([good, good, good, (n + 1, *good[1:]), good[:-1] or (2, 2)])

    features = data.draw(tensors(shape_of((n, d))))
    positions = data.draw(tensors(shape_of((n, 3))))
    yaw = data.draw(tensors(shape_of((n,))))
    size = data.draw(tensors(shape_of((n,))))
    step = data.draw(
        st.one_of(
            st.none(),
            tensors(shape_of((n,)), dtypes=[torch.int64, torch.int32, torch.float32, torch.bool]),
            st.just([0] * n),
        )
    )
    try:
        cloud = FeatureCloud(features, positions, yaw, size, step)
    except (ValueError, TypeError) as error:
        _expect_named(error, ("features", "positions", "yaw", "size", "step"))
        return
    m = features.shape[0]
    assert len(cloud) == m and cloud.dim == d >= 1 and cloud.step.dtype == torch.int64
    assert len(cloud.to(dtype=torch.float64).append(cloud)) == 2 * m


# ----------------------------------------------------------------------------- episode files


def _valid_episode_files() -> tuple[dict, dict]:
    from vln_policy.episodes import GroundTruth, write_episodes, write_ground_truth

    world = tiny_world()
    eps = tiny_episodes(world, 2, seed=4)
    with tempfile.TemporaryDirectory() as d:
        write_episodes(Path(d) / "e.json.gz", eps, frame="habitat")
        gts = [GroundTruth(e.episode_id, e.reference_path, 3, (1, 1, 1, 0)) for e in eps]
        write_ground_truth(Path(d) / "g.json.gz", gts, frame="habitat")
        return (
            json.loads(gzip.decompress((Path(d) / "e.json.gz").read_bytes())),
            json.loads(gzip.decompress((Path(d) / "g.json.gz").read_bytes())),
        )


VALID_EPISODES, VALID_GT = _valid_episode_files()

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**30), 10**30)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=12,
)


@st.composite
def mutated(draw, doc):
    """A deep copy of ``doc`` with a few values replaced, keys deleted or lists emptied."""
    doc = json.loads(json.dumps(doc))
    for _ in range(draw(st.integers(1, 4))):
        node, parent, key = doc, None, None
        for _depth in range(draw(st.integers(0, 5))):
            if isinstance(node, dict) and node:
                k = draw(st.sampled_from(sorted(node)))
            elif isinstance(node, list) and node:
                k = draw(st.integers(0, len(node) - 1))
            else:
                break
            parent, key, node = node, k, node[k]
        if parent is None:
            continue
        action = draw(st.sampled_from(["replace", "replace", "delete", "huge", "nan"]))
        if action == "delete":
            del parent[key]
        elif action == "huge":
            parent[key] = draw(st.sampled_from([10**400, -(10**400), 1e308, [1e308] * 3]))
        elif action == "nan":
            parent[key] = draw(st.sampled_from([math.nan, math.inf, [math.nan, 0, 0]]))
        else:
            parent[key] = draw(json_values)
    return doc


def _file_bytes(kind: str, draw) -> bytes:
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "gzip_bytes":
        return gzip.compress(draw(st.binary(max_size=300)))
    if kind == "gzip_json":
        return gzip.compress(json.dumps(draw(json_values)).encode())
    doc = VALID_EPISODES if kind == "episodes" else VALID_GT
    raw = gzip.compress(json.dumps(draw(mutated(doc))).encode())
    if draw(st.booleans()):  # and damage the compressed bytes too
        raw = bytearray(raw)
        for _ in range(draw(st.integers(0, 2))):
            raw[draw(st.integers(0, len(raw) - 1))] ^= draw(st.integers(1, 255))
        raw = bytes(raw[: draw(st.integers(0, len(raw)))])
    return raw


def _check_loader(load, path: Path):
    try:
        return load(path)
    except ValueError as error:  # EpisodeFileError is a ValueError
        assert str(path) in str(error), error
        return None


@FUZZ
@given(
    data=st.data(),
    kind=st.sampled_from(["bytes", "gzip_bytes", "gzip_json", "episodes", "episodes"]),
    strict=st.booleans(),
)
def test_fuzz_read_episodes(data, kind, strict):
    from vln_policy.episodes import Episode, read_episodes

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "eps.json.gz"
        path.write_bytes(_file_bytes(kind, data.draw))
        result = _check_loader(lambda p: read_episodes(p, strict=strict), path)
    if result is not None:
        assert all(isinstance(e, Episode) for e in result)
        assert len(set(result.ids)) == len(result)
        for e in result:
            assert all(math.isfinite(v) for v in e.start_position) and math.isfinite(e.start_yaw)


@FUZZ
@given(data=st.data(), kind=st.sampled_from(["bytes", "gzip_json", "gt", "gt"]))
def test_fuzz_read_ground_truth(data, kind):
    from vln_policy.episodes import read_ground_truth

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "gt.json.gz"
        path.write_bytes(_file_bytes(kind, data.draw))
        result = _check_loader(read_ground_truth, path)
    if result is not None:
        for eid in result.records:
            assert math.isfinite(float(result.get(eid).locations_array.sum()))


def test_deeply_nested_json_is_a_file_error(tmp_path):
    from vln_policy.episodes import EpisodeFileError, read_episodes, read_ground_truth

    path = tmp_path / "deep.json.gz"
    path.write_bytes(gzip.compress(b"[" * 200_000 + b"]" * 200_000))
    for load in (read_episodes, read_ground_truth):
        with pytest.raises(EpisodeFileError, match="deep.json.gz"):
            load(path)


# ----------------------------------------------------------------------------- checkpoints


def _checkpoint_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c.pt"
        save_checkpoint(p, "hnr", {"a": 1}, {"model": {"w": torch.arange(40.0)}, "step": 3})
        return p.read_bytes()


VALID_CKPT = _checkpoint_bytes()
VALID_EXPECTED = ("hnr", {"a": 1}, None)  # state: checked field by field
HEADER = 8 + 32


def _with_digest(payload: bytes) -> bytes:
    return b"HNRCKPT1" + hashlib.sha256(payload).digest() + payload


def _same_json(a, b) -> bool:
    """Equality of JSON-like values, NaN equal to NaN and bools apart from ints."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


@st.composite
def checkpoint_files(draw):
    """``(file bytes, expected)``: ``expected`` is the ``(model_name, config, state)`` that a
    load must return, or None where the load must fail with a ValueError naming the file."""
    kind = draw(st.sampled_from(["flip", "truncate", "random_payload", "object_payload", "bytes"]))
    if kind == "bytes":  # no magic bytes and digest: never a checkpoint
        return draw(st.binary(max_size=200)), None
    if kind == "random_payload":  # a correct digest of garbage: the unpickler must refuse it
        return _with_digest(draw(st.binary(max_size=200))), None
    if kind == "object_payload":  # a well-formed torch file of any structure
        obj = draw(json_values)
        expected = None  # a bare JSON value: keys of at most 6 characters, no "model_name"
        if draw(st.booleans()):
            obj = {
                "model_name": draw(st.sampled_from(["hnr", "vln_policy", "x"])),
                "state": obj,
                "config": draw(json_values),
            }
            # save_checkpoint writes a str model name, a dict state and a dict config: a
            # payload with another state or config must be refused
            if isinstance(obj["state"], dict) and isinstance(obj["config"], dict):
                expected = (obj["model_name"], obj["config"], obj["state"])
        buffer = io.BytesIO()
        torch.save(obj, buffer)
        return _with_digest(buffer.getvalue()), expected
    raw = bytearray(VALID_CKPT)
    if kind == "truncate":
        return bytes(raw[: draw(st.integers(0, len(raw) - 1))]), None
    for _ in range(draw(st.integers(1, 3))):
        raw[draw(st.integers(0, len(raw) - 1))] ^= draw(st.integers(1, 255))
    # flips of one byte can cancel out: the file is the valid one again
    return bytes(raw), (VALID_EXPECTED if bytes(raw) == VALID_CKPT else None)


@FUZZ
@given(file=checkpoint_files())
def test_fuzz_load_checkpoint(file):
    content, expected = file
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "c.pt"
        path.write_bytes(content)
        ckpt = _check_loader(load_checkpoint, path)
    if expected is None:
        assert ckpt is None, "a damaged or foreign file loaded"
        return
    assert ckpt is not None and ckpt.path == path
    assert isinstance(ckpt.model_name, str) and ckpt.model_name == expected[0]
    assert isinstance(ckpt.config, dict) and _same_json(ckpt.config, expected[1])
    assert isinstance(ckpt.state, dict)
    if expected is VALID_EXPECTED:
        assert ckpt.state.keys() == {"model", "step"} and ckpt.state["step"] == 3
        assert torch.equal(ckpt.state["model"]["w"], torch.arange(40.0))
    else:
        assert _same_json(ckpt.state, expected[2])


@st.composite
def model_checkpoints(draw, model_name):
    config = draw(
        st.one_of(
            st.dictionaries(
                st.sampled_from(
                    [
                        "hidden_size",
                        "n_layers",
                        "n_heads",
                        "ffn_size",
                        "text_dim",
                        "view_dim",
                        "bogus",
                    ]
                ),
                st.one_of(st.integers(-2, 64), st.text(max_size=3), st.none()),
                max_size=4,
            ),
            st.dictionaries(st.text(max_size=6), json_values, max_size=4),
        )
    )
    state = draw(
        st.one_of(
            st.just({}),
            st.just({"model": {}}),
            st.just({"model": {"x": torch.zeros(2)}}),
            json_values.map(lambda v: {"model": v}),
        )
    )
    return config, state


@FUZZ
@given(which=st.sampled_from(["policy", "waypoints"]), data=st.data())
def test_fuzz_model_checkpoint_contents(which, data):
    from vln_policy.checkpoints import load_policy_checkpoint
    from vln_policy.model import POLICY_MODEL_NAME
    from vln_policy.waypoints import WAYPOINT_MODEL_NAME, load_waypoint_predictor

    name, load = {
        "policy": (POLICY_MODEL_NAME, load_policy_checkpoint),
        "waypoints": (WAYPOINT_MODEL_NAME, load_waypoint_predictor),
    }[which]
    config, state = data.draw(model_checkpoints(name))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "m.pt"
        try:
            save_checkpoint(path, name, config, state)
        except (TypeError, ValueError):
            return
        _check_loader(load, path)
