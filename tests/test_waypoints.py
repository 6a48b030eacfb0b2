"""Tests for vln_policy.waypoints (depth-only waypoint predictor, NMS, targets, recall)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st

from hnr_taichi import save_checkpoint
from vln_policy.waypoints import (
    WaypointPredictor,
    WaypointPredictorConfig,
    angle_bin_radians,
    distance_bin_metres,
    load_waypoint_predictor,
    nms_waypoints,
    save_waypoint_predictor,
    waypoint_loss,
    waypoint_recall,
    waypoint_targets,
)


@pytest.fixture(autouse=True)
def _one_thread():
    """These models are tiny: with more threads, synchronisation costs more than the work
    (10x slower on a loaded 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


SMALL = WaypointPredictorConfig(hidden_size=32, n_layers=1, n_heads=2, cnn_channels=(8, 16, 16))


def _depth(batch: int, size: int = 16, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 12, size, size, generator=g) * 10.0


def test_forward_shapes_and_sizes():
    torch.manual_seed(0)
    net = WaypointPredictor(SMALL).eval()
    for size in (16, 40):
        out = net(_depth(3, size))
        assert out.shape == (3, 120, 12)
        assert torch.isfinite(out).all()
    cands = net.predict(_depth(2), threshold=0.0)
    assert cands.angles.shape == (2, 5) and cands.mask.all()


def test_bins_conventions():
    torch.testing.assert_close(angle_bin_radians()[10], torch.tensor(math.radians(30.0)))
    torch.testing.assert_close(angle_bin_radians()[119], torch.tensor(math.radians(357.0)))
    torch.testing.assert_close(distance_bin_metres(), torch.arange(1, 13) * 0.25)


def test_view_k_drives_angle_bins_around_10k():
    """Without the transformer each view token only writes its own bins: view k (heading +
    k * 30 deg) owns angle bins 10 k - 5 .. 10 k + 4 (heading + 30 k - 15 .. + 12 deg)."""
    torch.manual_seed(0)
    cfg = WaypointPredictorConfig(hidden_size=16, n_layers=0, n_heads=2, cnn_channels=(8, 8))
    net = WaypointPredictor(cfg).eval()
    depth = _depth(1, 8)
    base = net(depth)
    for k in (0, 3, 11):
        changed = depth.clone()
        changed[0, k] = 0.0
        diff = (net(changed) - base).abs().amax(dim=2)[0]
        moved = set(torch.nonzero(diff > 1e-6).flatten().tolist())
        assert moved == {(10 * k + j) % 120 for j in range(-5, 5)}


def test_rotating_the_panorama_by_one_view_rolls_the_heatmap_by_30_degrees():
    torch.manual_seed(1)
    net = WaypointPredictor(SMALL).eval()
    depth = _depth(2, 16, seed=3)
    out = net(depth)
    rolled = net(torch.roll(depth, shifts=1, dims=1))  # new view k+1 = old view k
    torch.testing.assert_close(rolled, torch.roll(out, shifts=10, dims=1), atol=1e-5, rtol=1e-5)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="n_heads"):
        WaypointPredictorConfig(hidden_size=30, n_heads=4)
    with pytest.raises(ValueError, match="dropout"):
        WaypointPredictorConfig(dropout=1.5)
    with pytest.raises(ValueError, match="cnn_channels"):
        WaypointPredictorConfig(cnn_channels=())
    net = WaypointPredictor(SMALL)
    with pytest.raises(ValueError, match=r"depth: expected shape \[batch, 12, H, W\]"):
        net(torch.zeros(1, 6, 16, 16))
    with pytest.raises(ValueError, match="depth: expected H, W >= 8"):
        net(torch.zeros(1, 12, 4, 4))


def test_nms_returns_peaks_of_hand_built_heatmap_exactly():
    h = torch.zeros(1, 120, 12)
    peaks = [(40, 7, 0.9), (100, 2, 0.8), (10, 11, 0.6), (70, 0, 0.5)]
    for a, d, s in peaks:
        h[0, a, d] = s
        h[0, a + 1, d] = s * 0.9  # shoulders inside the window are suppressed
        h[0, a, max(d - 1, 0) if d else 1] = s * 0.8
    h[0, 55, 5] = 0.2  # below threshold
    out = nms_waypoints(h, threshold=0.3)
    assert out.mask[0].tolist() == [True] * 4 + [False]
    assert out.angle_bins[0, :4].tolist() == [a for a, _, _ in peaks]
    assert out.distance_bins[0, :4].tolist() == [d for _, d, _ in peaks]
    got = out.candidates(0)
    assert len(got) == 4
    for (angle, dist, score), (a, d, s) in zip(got, peaks, strict=True):
        assert angle == pytest.approx(math.radians(3 * a), abs=1e-6)
        assert dist == pytest.approx(0.25 * (d + 1))
        assert score == pytest.approx(s)
    assert out.scores[0, 4] == -math.inf and out.angle_bins[0, 4] == -1


def test_nms_wraps_around_zero_degrees():
    h = torch.zeros(2, 120, 12)
    h[0, 0, 4] = 1.0
    h[0, 118, 4] = 0.9  # 2 bins away across 0 deg: suppressed (window 7 -> +-3 bins)
    h[0, 116, 4] = 0.8  # 4 bins away: kept
    h[1, 119, 4] = 1.0
    h[1, 2, 4] = 0.9  # 3 bins away across 0 deg: suppressed
    out = nms_waypoints(h, threshold=0.5, angle_window=7, distance_window=3)
    assert out.angle_bins[0][out.mask[0]].tolist() == [0, 116]
    assert out.angle_bins[1][out.mask[1]].tolist() == [119]
    # the distance window is separate: same angle, 2 distance bins apart -> both kept
    h2 = torch.zeros(1, 120, 12)
    h2[0, 5, 3], h2[0, 5, 5] = 1.0, 0.9
    out2 = nms_waypoints(h2, threshold=0.5, distance_window=3)
    assert out2.distance_bins[0][out2.mask[0]].tolist() == [3, 5]


@given(
    seed=st.integers(0, 2**16),
    k=st.integers(1, 8),
    threshold=st.floats(0.0, 1.0),
)
def test_nms_never_returns_more_than_max_and_respects_threshold_and_window(seed, k, threshold):
    g = torch.Generator().manual_seed(seed)
    h = torch.rand(3, 120, 12, generator=g)
    out = nms_waypoints(h, max_candidates=k, threshold=threshold)
    assert out.angles.shape == (3, k)
    assert int(out.mask.sum(dim=1).max()) <= k
    assert bool((out.scores[out.mask] >= threshold).all())
    for b in range(3):
        bins = out.angle_bins[b][out.mask[b]].tolist()
        dbins = out.distance_bins[b][out.mask[b]].tolist()
        scores = out.scores[b][out.mask[b]].tolist()
        assert scores == sorted(scores, reverse=True)
        for i in range(len(bins)):
            for j in range(i):
                da = min((bins[i] - bins[j]) % 120, (bins[j] - bins[i]) % 120)
                assert da > 3 or abs(dbins[i] - dbins[j]) > 2


def test_nms_validates():
    with pytest.raises(ValueError, match="angle_window"):
        nms_waypoints(torch.zeros(1, 120, 12), angle_window=4)
    with pytest.raises(ValueError, match="heatmap"):
        nms_waypoints(torch.zeros(120, 12))


def test_targets_on_hand_built_free_distance_profile():
    free = torch.full((1, 120), 0.5)  # walls 0.5 m away: nothing navigable (0.25 m < 0.5 m)
    free[0, 30:35] = 5.0  # a door at 90..102 deg, open beyond 3 m
    free[0, 80:83] = 2.0  # a niche at 240..246 deg, 2 m deep
    tgt = waypoint_targets(free, clearance=0.25, min_distance=0.5)
    assert tgt.mask[0].tolist() == [True, True]
    assert tgt.angle_bins[0].tolist() == [32, 81]
    torch.testing.assert_close(tgt.distances[0], torch.tensor([3.0, 1.75]))
    torch.testing.assert_close(tgt.angles[0], torch.tensor([math.radians(96), math.radians(243)]))
    hm = tgt.heatmap[0]
    assert hm.shape == (120, 12)
    # peaks are exactly 1 on their cells (3.0 m -> bin 11, 1.75 m -> bin 6)
    assert hm[32, 11] == pytest.approx(1.0) and hm[81, 6] == pytest.approx(1.0)
    assert hm.max() == pytest.approx(1.0)
    # Gaussian fall-off: one angle bin (sigma 2) and one distance bin (sigma 1)
    assert hm[33, 11] == pytest.approx(math.exp(-1 / 8), rel=1e-5)
    assert hm[81, 5] == pytest.approx(math.exp(-1 / 2), rel=1e-5)
    assert hm[0].max() < 1e-6 and hm[55].max() < 1e-6


def test_targets_wrap_plateaus_and_empty():
    free = torch.full((3, 120), 0.3)
    free[0, [118, 119, 0, 1, 2]] = 4.0  # an opening across 0 deg -> centre bin 0
    free[1] = math.inf  # open all around: split into 120 / 20 = 6 openings
    tgt = waypoint_targets(free, max_opening_width=20)
    assert tgt.angle_bins[0][tgt.mask[0]].tolist() == [0]
    hm = tgt.heatmap[0]
    torch.testing.assert_close(hm[119], hm[1])  # symmetric across 0 deg
    torch.testing.assert_close(hm[117], hm[3])
    bins = tgt.angle_bins[1][tgt.mask[1]].tolist()
    assert len(bins) == 6 and {(b - bins[0]) % 20 for b in bins} == {0}
    torch.testing.assert_close(tgt.distances[1][tgt.mask[1]], torch.full((6,), 3.0))
    assert not tgt.mask[2].any() and tgt.heatmap[2].abs().max() == 0


def _depth_from_free(free: torch.Tensor, size: int = 16) -> torch.Tensor:
    """A toy panorama: column c of view k looks along heading + 30 k + 45 - (c + 0.5) 90 / size
    deg (left to right) and sees the obstacle at that angle's free distance."""
    k = torch.arange(12)[:, None]
    c = torch.arange(size)[None]
    bins = torch.round((30 * k + 45 - (c + 0.5) * 90 / size) / 3).long() % 120  # [12, size]
    d = free[:, bins].clamp(max=10.0)  # [batch, 12, size]
    return d[:, :, None, :].expand(-1, -1, size, -1).clone()


def test_tiny_overfit_reduces_loss_and_recovers_the_openings():
    torch.manual_seed(0)
    free = torch.full((2, 120), 0.4)
    free[0, 20:26], free[0, 70:73] = 4.0, 1.5
    free[1, 100:106], free[1, 5:8] = 2.5, 6.0
    depth = _depth_from_free(free)
    targets = waypoint_targets(free)
    target = targets.heatmap
    floor = F.binary_cross_entropy(target, target)  # BCE of a perfect fit (target entropy)
    cfg = WaypointPredictorConfig(hidden_size=32, n_layers=1, n_heads=2, cnn_channels=(8, 16))
    net = WaypointPredictor(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    excess = []
    for _ in range(60):
        loss = waypoint_loss(net(depth), target, kind="bce")
        opt.zero_grad()
        loss.backward()
        opt.step()
        excess.append((loss - floor).item())
    assert excess[-1] < excess[0] / 5
    found = net.eval().predict(depth, threshold=0.5)
    recall = waypoint_recall(found.angles, found.mask, targets.angles, targets.mask, 3.0)
    assert recall.n_total == 4 and recall.n_hit == 4
    mse = waypoint_loss(net(depth), target, kind="mse")
    assert 0 <= mse.item() < 0.01
    with pytest.raises(ValueError, match="kind"):
        waypoint_loss(net(depth), target, kind="l1")


def test_recall():
    deg = math.radians
    pred = torch.tensor([[deg(10), deg(200), 0.0], [deg(355), 0.0, 0.0]])
    pmask = torch.tensor([[True, True, False], [True, False, False]])
    gt = torch.tensor([[deg(20), deg(100), deg(0)], [deg(5), deg(90), 0.0]])
    gmask = torch.tensor([[True, True, True], [True, False, False]])
    r = waypoint_recall(pred, pmask, gt, gmask, tolerance_deg=15)
    # hits: 20 (10 is 10 deg away), 0 (10 deg), 5 (355 is 10 deg away across 0); 100 missed;
    # the padded prediction at 0 deg does not count
    assert (r.n_hit, r.n_total) == (3, 4) and r.recall == pytest.approx(0.75)
    r2 = waypoint_recall(pred, pmask, gt, gmask, tolerance_deg=5)
    assert r2.n_hit == 0
    empty = waypoint_recall(pred, pmask, gt, torch.zeros_like(gmask))
    assert empty.n_total == 0 and math.isnan(empty.recall)


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    net = WaypointPredictor(SMALL).eval()
    path = save_waypoint_predictor(tmp_path / "wp.pt", net, extra_state={"step": 7})
    loaded = load_waypoint_predictor(path)
    assert loaded.config == SMALL
    depth = _depth(1)
    torch.testing.assert_close(loaded(depth), net(depth), atol=0, rtol=0)
    save_checkpoint(tmp_path / "other.pt", "hnr", {"a": 1}, {"model": {}})
    with pytest.raises(ValueError, match="waypoint_predictor"):
        load_waypoint_predictor(tmp_path / "other.pt")
