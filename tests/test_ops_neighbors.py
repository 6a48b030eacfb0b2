"""build_hash_grid and radius_knn against the brute-force reference."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import hnr_taichi as ht
from hnr_taichi import reference, workloads


def _assert_same(nb, rb):
    torch.testing.assert_close(nb.idx, rb.idx, rtol=0, atol=0)
    torch.testing.assert_close(nb.dist, rb.dist, rtol=0, atol=0)
    torch.testing.assert_close(nb.counts, rb.counts, rtol=0, atol=0)


@pytest.fixture(scope="module")
def indoor():
    pts = workloads.indoor_cloud(20000, seed=3)
    o, d = workloads.panorama_rays(n_views=6, grid=7)
    t = ht.ops.sample_times(0.0, 10.0, 24, dtype=torch.float32, device=torch.device("cpu"))
    queries = (o[:, None] + t[None, :, None] * d[:, None]).reshape(-1, 3)
    return pts, queries


@pytest.mark.parametrize("layout", ["dense", "hash"])
@pytest.mark.parametrize(("k", "radius", "cell"), [(4, 1.0, 1.0), (16, 0.2, 0.2), (1, 0.5, 0.3)])
def test_knn_indoor_matches_reference(indoor, k, radius, cell, layout):
    pts, queries = indoor
    grid = ht.build_hash_grid(pts, cell, layout=layout)
    assert grid.layout == layout
    nb = ht.radius_knn(grid, queries, k, radius)
    _assert_same(nb, reference.radius_knn(pts, queries, k, radius))
    assert nb.counts.max() >= min(k, 4)  # the workload finds neighbourhoods
    assert (nb.counts == 0).any()  # and free-space samples with none


@pytest.mark.parametrize("layout", ["dense", "hash"])
def test_grid_cells_are_contiguous_and_deterministic(layout):
    pts = workloads.indoor_cloud(3000, seed=1)
    grid = ht.build_hash_grid(pts, 0.5, layout=layout)
    again = ht.build_hash_grid(pts, 0.5, layout=layout)
    for a, b in zip(grid, again, strict=True):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b)
    # each occupied cell's points sit in its slot's contiguous range (alone in the dense
    # layout; sharing it with colliding cells in the hash layout)
    groups = reference.cell_groups(pts, 0.5)
    for cell, members in list(groups.items())[:200]:
        slot = int(grid.slots(torch.tensor([cell]))[0])
        lo = int(grid.cell_start[slot])
        hi = lo + int(grid.cell_count[slot])
        if layout == "dense":
            assert set(members) == set(grid.order[lo:hi].tolist())
        else:
            assert set(members) <= set(grid.order[lo:hi].tolist())
    # the sentinel slot (outside the dense box) is empty and has no occupied neighbour
    assert int(grid.cell_count[-1]) == 0 and int(grid.neighbor_mask[-1]) == 0
    assert int(grid.cell_count.sum()) == pts.shape[0]
    assert torch.equal(grid.sorted_points, pts[grid.order])
    # chunk boxes contain their points
    for c in range(0, grid.chunk_offsets.shape[0] - 1, 37):
        p = grid.sorted_points[grid.chunk_offsets[c] : grid.chunk_offsets[c + 1]]
        assert (p >= grid.chunk_lo[c]).all() and (p <= grid.chunk_hi[c]).all()


def _masks_by_definition(grid, pts, cell, batch=None):
    """Bit s of a slot's neighbour mask: some occupied (cell, batch) c has the slot's cell at
    c - stencil[s] (the OR over the cells of a slot in the hash layout)."""
    from hnr_taichi.ops.neighbors import _stencil_cpu

    cells = torch.floor(pts / cell).long()
    b = torch.zeros(len(pts), dtype=torch.long) if batch is None else batch.long()
    occupied = torch.unique(torch.cat([cells, b[:, None]], 1), dim=0)
    stencil = _stencil_cpu(1).long()
    masks = torch.zeros(grid.table_size + 1, dtype=torch.int64)
    lay = grid.tables.layout
    for s in range(27):
        masks[lay.slots(occupied[:, :3] - stencil[s], occupied[:, 3])] |= 1 << s
    return masks


@pytest.mark.parametrize("layout", ["dense", "hash"])
@pytest.mark.parametrize(("n", "cell"), [(3000, 0.3), (20000, 1.0)])
def test_neighbour_masks_match_their_definition(layout, n, cell):
    pts = workloads.indoor_cloud(n, seed=5)
    grid = ht.build_hash_grid(pts, cell, layout=layout)
    got = grid.neighbor_mask.long() & ((1 << 27) - 1)
    assert torch.equal(got, _masks_by_definition(grid, pts, cell))


@pytest.mark.parametrize("layout", ["dense", "hash"])
def test_batched_neighbour_masks_match_their_definition(layout):
    clouds = torch.stack([workloads.indoor_cloud(2000, seed=s) for s in range(3)])
    lengths = torch.tensor([2000, 1500, 0])
    grid = ht.build_batched_grid(clouds, 0.5, lengths, layout=layout)
    packed = torch.cat([clouds[i, : lengths[i]] for i in range(3)])
    batch = torch.repeat_interleave(torch.arange(3), lengths)
    got = grid.neighbor_mask.long() & ((1 << 27) - 1)
    assert torch.equal(got, _masks_by_definition(grid, packed, 0.5, batch))


@given(
    n=st.integers(1, 3000),
    n_slots=st.integers(1, 5000),
    n_codes=st.sampled_from([1, 3, 512]),
    seed=st.integers(0, 2**31 - 1),
)
def test_counting_sort_is_a_stable_argsort(n, n_slots, n_codes, seed):
    from hnr_taichi.kernels.neighbors import sort_keys

    ht.init("cpu")
    g = torch.Generator().manual_seed(seed)
    slots = torch.randint(0, n_slots, (n,), generator=g)
    keys = slots * 512 + torch.randint(0, n_codes, (n,), generator=g)  # many ties
    order, sorted_keys, count, start = sort_keys(keys, n_slots)
    expected = torch.argsort(keys, stable=True)
    assert torch.equal(order.long(), expected) and torch.equal(sorted_keys, keys[expected])
    per_slot = torch.bincount(slots, minlength=n_slots)
    assert torch.equal(count.long(), per_slot)
    assert torch.equal(start.long(), torch.cumsum(per_slot, 0) - per_slot)


def test_duplicates_and_points_exactly_at_radius():
    pts = torch.tensor(
        [[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.0, 0, 0], [2, 0, 0]]
    )
    grid = ht.build_hash_grid(pts, 0.7)
    q = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    nb = ht.radius_knn(grid, q, 6, 1.0)
    _assert_same(nb, reference.radius_knn(pts, q, 6, 1.0))
    # duplicates ordered by index, the three at exactly 1 m included
    assert nb.idx[0].tolist() == [0, 1, 5, 2, 3, 4]
    assert nb.counts.tolist() == [6, 5]


def test_k_larger_than_cloud_and_far_queries():
    pts = torch.rand(5, 3)
    grid = ht.build_hash_grid(pts, 0.5)
    q = torch.tensor([[0.5, 0.5, 0.5], [1e4, -1e4, 50.0]])
    nb = ht.radius_knn(grid, q, 10, 2.0)
    _assert_same(nb, reference.radius_knn(pts, q, 10, 2.0))
    assert nb.counts.tolist() == [5, 0]
    assert (nb.idx[0, 5:] == -1).all() and torch.isinf(nb.dist[0, 5:]).all()
    assert (nb.idx[1] == -1).all()


def test_empty_cloud_and_empty_queries():
    grid = ht.build_hash_grid(torch.zeros(0, 3), 1.0)
    nb = ht.radius_knn(grid, torch.rand(3, 3), 4, 1.0)
    assert (nb.idx == -1).all() and torch.isinf(nb.dist).all() and (nb.counts == 0).all()
    grid = ht.build_hash_grid(torch.rand(10, 3), 1.0)
    nb = ht.radius_knn(grid, torch.zeros(0, 3), 4, 1.0)
    assert nb.idx.shape == (0, 4) and nb.counts.shape == (0,)


@pytest.mark.parametrize("layout", ["dense", "hash"])
def test_float64_and_radius_larger_than_cell(layout):
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(500, 3, generator=g, dtype=torch.float64) * 3
    # queries beyond the dense box too: the stencil's cells outside it map to the empty slot
    q = torch.rand(200, 3, generator=g, dtype=torch.float64) * 4.4 - 0.7
    grid = ht.build_hash_grid(pts, 0.25, layout=layout)  # radius spans 3 cells each way
    nb = ht.radius_knn(grid, q, 5, 0.7)
    _assert_same(nb, reference.radius_knn(pts, q, 5, 0.7))
    outside = ((q < 0) | (q > 3)).any(1)
    assert (nb.counts[outside] > 0).sum() > 10


@pytest.mark.parametrize("layout", ["dense", "hash"])
def test_negative_and_large_coordinates(layout):
    g = torch.Generator().manual_seed(1)
    pts = (torch.rand(2000, 3, generator=g, dtype=torch.float64) - 0.5) * 8 + 1e5
    q = pts[:300] + (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * 0.3
    pts, q = -pts, -q
    grid = ht.build_hash_grid(pts, 0.4, layout=layout)
    _assert_same(ht.radius_knn(grid, q, 4, 0.4), reference.radius_knn(pts, q, 4, 0.4))


def test_layout_choice_and_errors():
    g = torch.Generator().manual_seed(4)
    compact = torch.rand(1000, 3, generator=g) * 4  # 18^3 padded cells of 0.25 m
    assert ht.build_hash_grid(compact, 0.25).layout == "dense"
    sparse = torch.cat([compact, torch.full((1, 3), 500.0)])  # a far outlier: a huge box
    grid = ht.build_hash_grid(sparse, 0.25)
    assert grid.layout == "hash" and grid.table_size & (grid.table_size - 1) == 0
    q = torch.rand(300, 3, generator=g) * 4
    _assert_same(ht.radius_knn(grid, q, 4, 0.3), reference.radius_knn(sparse, q, 4, 0.3))
    with pytest.raises(ValueError, match="layout: expected one of"):
        ht.build_hash_grid(compact, 0.25, layout="octree")
    with pytest.raises(ValueError, match="layout: 'dense' needs"):
        ht.build_hash_grid(sparse, 0.01, layout="dense")


def test_warm_start_is_exact_in_any_query_order(indoor):
    """Each query's bound starts from its predecessor's neighbours: the result is the same
    whatever the order (the work differs), so permuted queries give permuted rows."""
    pts, queries = indoor
    grid = ht.build_hash_grid(pts, 0.2)
    nb = ht.radius_knn(grid, queries, 8, 0.2)
    perm = torch.randperm(queries.shape[0], generator=torch.Generator().manual_seed(0))
    nbp = ht.radius_knn(grid, queries[perm], 8, 0.2)
    for a, b in zip(nbp, nb, strict=True):
        assert torch.equal(a, b[perm])


def test_hash_collisions_do_not_duplicate_neighbours(monkeypatch):
    # a 16-slot table for thousands of cells: slots are shared within one query's stencil
    import hnr_taichi.kernels.neighbors as kmod

    monkeypatch.setattr(kmod, "table_size_for", lambda occupied: 16)
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(4000, 3, generator=g) * 40
    grid = ht.build_hash_grid(pts, 0.5, layout="hash")
    assert grid.table_size == 16
    q = torch.rand(500, 3, generator=g) * 40
    nb = ht.radius_knn(grid, q, 8, 1.4)
    _assert_same(nb, reference.radius_knn(pts, q, 8, 1.4))
    assert (nb.counts > 0).sum() > 50
    for row in nb.idx:
        r = row[row >= 0]
        assert r.unique().numel() == r.numel()


coords = st.floats(-3.0, 3.0, allow_nan=False, width=32)


@st.composite
def clouds(draw):
    n = draw(st.integers(0, 60))
    pts = torch.tensor(draw(st.lists(st.tuples(coords, coords, coords), min_size=n, max_size=n)))
    pts = pts.reshape(-1, 3).float()
    nq = draw(st.integers(1, 20))
    q = torch.tensor(draw(st.lists(st.tuples(coords, coords, coords), min_size=nq, max_size=nq)))
    return pts, q.reshape(-1, 3).float()


@given(
    clouds(),
    st.integers(1, 8),
    st.floats(0.05, 2.0),
    st.floats(0.07, 2.0),  # radius / cell <= 2 / 0.07 < MAX_STENCIL_EXTENT = 32
    st.randoms(use_true_random=False),
    st.sampled_from(["auto", "hash"]),
)
def test_knn_properties(cloud, k, radius, cell, rnd, layout):
    pts, q = cloud
    nb = ht.radius_knn(ht.build_hash_grid(pts, cell, layout=layout), q, k, radius)
    _assert_same(nb, reference.radius_knn(pts, q, k, radius))
    # neighbours lie within the radius, and when counts < k none is missing
    valid = nb.idx >= 0
    assert (nb.dist[valid] <= radius * (1 + 1e-6)).all()
    if pts.shape[0] > 0:
        d = torch.cdist(q.double(), pts.double())
        within = (d <= radius * (1 - 1e-5)).sum(1)
        short = nb.counts < k
        assert (nb.counts[short] >= within[short]).all()
    # invariant to the hash cell size
    other = ht.radius_knn(ht.build_hash_grid(pts, cell * 1.7 + 0.01), q, k, radius)
    _assert_same(other, nb)
    # invariant to permuting the cloud (indices map through the permutation)
    if pts.shape[0] > 0:
        perm = list(range(pts.shape[0]))
        rnd.shuffle(perm)
        perm_t = torch.tensor(perm)
        nbp = ht.radius_knn(ht.build_hash_grid(pts[perm_t], cell), q, k, radius)
        torch.testing.assert_close(nbp.dist, nb.dist, rtol=0, atol=0)
        mapped = torch.where(nbp.idx >= 0, perm_t[nbp.idx.clamp(min=0)], nbp.idx)
        # equal distances may reorder under the permutation, and a tie group cut by k may
        # keep other members: compare index sets of the groups before the last one
        for a, b, dd, c in zip(mapped, nb.idx, nb.dist, nb.counts, strict=True):
            if c == 0:
                continue
            last = dd[c - 1]
            groups = dd[:c].unique() if c < k else dd[:c][dd[:c] < last].unique()
            for value in groups:
                assert sorted(a[dd == value].tolist()) == sorted(b[dd == value].tolist())


def test_any_within_matches_counts(indoor):
    pts, queries = indoor
    grid = ht.build_hash_grid(pts, 1.0)
    hit = ht.any_within(grid, queries, 1.0)
    nb = reference.radius_knn(pts, queries, 1, 1.0)
    assert torch.equal(hit, nb.counts > 0)
    assert math.isclose(float(hit.float().mean()), float((nb.counts > 0).float().mean()))


@pytest.mark.parametrize("layout", ["dense", "hash"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_matches_one_grid_per_cloud(layout, dtype):
    """One build and one launch over ragged clouds equal per-cloud calls: each query sees its
    own cloud only, although the clouds overlap in space (a house per environment)."""
    g = torch.Generator().manual_seed(5)
    n_b, n_p, n_q = 4, 700, 300
    pts = (torch.rand(n_b, n_p, 3, generator=g, dtype=torch.float64) * 3).to(dtype)
    q = (torch.rand(n_b, n_q, 3, generator=g, dtype=torch.float64) * 3.4 - 0.2).to(dtype)
    plen = torch.tensor([700, 0, 31, 402])
    qlen = torch.tensor([300, 17, 0, 299])
    grid = ht.build_batched_grid(pts, 0.25, plen, layout=layout)
    assert grid.layout == layout and grid.lengths.tolist() == plen.tolist()
    nb = ht.radius_knn_batched(grid, q, 6, 0.3, qlen)
    assert nb.idx.shape == (n_b, n_q, 6) and nb.counts.shape == (n_b, n_q)
    _assert_same(nb, reference.radius_knn_batched(pts, q, 6, 0.3, plen, qlen))
    for b in (0, 3):  # and the single-cloud op on each cloud
        one = ht.radius_knn(ht.build_hash_grid(pts[b, : plen[b]], 0.25), q[b, : qlen[b]], 6, 0.3)
        assert torch.equal(nb.idx[b, : qlen[b]], one.idx)
    assert (nb.counts[0] > 0).sum() > 100 and (nb.counts[1] == 0).all()
    # radius larger than a cell: the stencil's cells stay inside the query's own cloud
    wide = ht.radius_knn_batched(grid, q, 5, 0.6, qlen)
    _assert_same(wide, reference.radius_knn_batched(pts, q, 5, 0.6, plen, qlen))


def test_batched_errors():
    pts = torch.rand(2, 10, 3)
    grid = ht.build_batched_grid(pts, 0.5)
    with pytest.raises(ValueError, match="lengths: expected values in"):
        ht.build_batched_grid(pts, 0.5, torch.tensor([3, 11]))
    with pytest.raises(ValueError, match="lengths: expected shape"):
        ht.build_batched_grid(pts, 0.5, torch.tensor([3]))
    with pytest.raises(ValueError, match="queries: expected 2 clouds"):
        ht.radius_knn_batched(grid, torch.rand(3, 4, 3), 2, 0.5)
    with pytest.raises(ValueError, match="radius_knn_batched"):
        ht.radius_knn(grid, torch.rand(4, 3), 2, 0.5)
    with pytest.raises(ValueError, match="batched grid"):
        ht.radius_knn_batched(ht.build_hash_grid(pts[0], 0.5), torch.rand(1, 4, 3), 2, 0.5)
