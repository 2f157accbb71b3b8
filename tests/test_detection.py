"""Step 1's one-pass threshold and the shared point-to-scan distances (pipeline/detection.py)
give what the pooled values and per-point queries give, and step 3 reads them the same way."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.config import DetectionConfig, OptimizationConfig
from pipeline.detection import (GAP_CAP, _gaps_of, difference_threshold, pooled_differences, scan_gaps,
                                surface_gap_tolerance)
from pipeline.optimization import SideGraph, carried_share, label_side


def _renders(seed: int, views: int = 6, shape=(24, 32)):
    """Depth renders of two sides: mostly agreeing, some pixels far apart, holes (inf) on each."""
    rng = np.random.default_rng(seed)
    d_s, d_r = [], []
    for _ in range(views):
        a = rng.uniform(0.5, 4.0, shape).astype(np.float32)
        b = a + rng.normal(0, 0.01, shape).astype(np.float32)
        far = rng.random(shape) < 0.1
        b[far] -= rng.uniform(0.02, 4.0, far.sum()).astype(np.float32)   # nearer by up to 4 m (clipped bin)
        nearer = rng.random(shape) < 0.05
        a[nearer] -= rng.uniform(0.02, 0.5, nearer.sum()).astype(np.float32)
        a[rng.random(shape) < 0.1] = np.inf
        b[rng.random(shape) < 0.1] = np.inf
        d_s.append(a)
        d_r.append(b)
    return d_s, d_r


def test_one_pass_threshold_equals_the_threshold_of_the_pooled_values():
    config = DetectionConfig()
    for seed in range(4):
        d_s, d_r = _renders(seed)
        with np.errstate(invalid="ignore"):
            signed = [a - b for a, b in zip(d_s, d_r)]
        pooled = np.concatenate([np.abs(d[np.isfinite(d)]) for d in signed])
        threshold, n_valid, candidates = pooled_differences(d_s, d_r, config)
        assert n_valid == pooled.size
        assert threshold == difference_threshold(pooled, config)
        assert threshold >= config.min_difference
        for d, (px, diff, ref_nearer) in zip(signed, candidates):
            flat = d.ravel()
            want = np.flatnonzero(np.isfinite(flat) & (np.abs(flat) > config.min_difference))
            np.testing.assert_array_equal(px, want)
            np.testing.assert_array_equal(diff, np.abs(flat[want]))
            np.testing.assert_array_equal(ref_nearer, flat[want] < 0)


def test_one_pass_threshold_without_a_valid_pixel_is_inf():
    a = [np.full((4, 5), np.inf, dtype=np.float32)]
    b = [np.ones((4, 5), dtype=np.float32)]
    threshold, n_valid, candidates = pooled_differences(a, b, DetectionConfig())
    assert threshold == np.inf and n_valid == 0 and len(candidates[0][0]) == 0


def _two_scans(seed: int = 0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 3, (3000, 3))
    b = a[:2500] + rng.normal(0, 0.01, (2500, 3))
    far = rng.uniform(5, 6, (200, 3))   # points of a that b does not hold
    return np.vstack([a, far]), b


def test_scan_gaps_are_the_distances_a_query_finds_and_inf_from_the_cap_on():
    a, b = _two_scans()
    tb = cKDTree(b)
    gap = scan_gaps(a, tb)
    exact, _ = tb.query(a)
    near = exact < GAP_CAP
    np.testing.assert_array_equal(gap[near], exact[near])
    assert np.isinf(gap[~near]).all() and (~near).sum() >= 200


def test_gaps_of_queries_where_the_cap_cannot_tell():
    a, b = _two_scans()
    tb = cKDTree(b)
    gap = scan_gaps(a, tb)
    idx = np.arange(len(a))
    exact, _ = tb.query(a)
    # a limit under the cap: inf stands for "over it"; a limit over the cap: the exact distance
    low = _gaps_of(idx, a, tb, gap, np.full(len(a), 0.1))
    np.testing.assert_array_equal(low > 0.1, exact > 0.1)
    high = _gaps_of(idx, a, tb, gap, np.full(len(a), 10.0))
    np.testing.assert_array_equal(high, exact)
    assert np.isinf(gap).any() and np.isfinite(high).all()
    # without the shared distances: queried
    np.testing.assert_array_equal(_gaps_of(idx[:50], a, tb, None, np.zeros(50)), exact[:50])


def test_surface_tolerance_from_the_shared_distances_is_the_queried_one():
    a, b = _two_scans(1)
    ta, tb = cKDTree(a), cKDTree(b)
    config = DetectionConfig()
    queried = surface_gap_tolerance(a, b, ta, tb, config)
    shared = surface_gap_tolerance(a, b, ta, tb, config, gaps=(scan_gaps(a, tb), scan_gaps(b, ta)))
    assert shared == queried
    assert config.tolerance_min <= shared <= config.tolerance_max


def test_step3_reads_the_shared_distances_as_a_query_within_tau():
    a, b = _two_scans(2)
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 40, len(a))
    edges = np.array([[i, i + 1] for i in range(39)])
    changed = rng.random(len(a)) < 0.2
    tb = cKDTree(b)
    plain = SideGraph(a, labels, edges, changed, tb)
    shared = SideGraph(a, labels, edges, changed, tb, scan_gaps(a, tb))
    cfg = OptimizationConfig()
    np.testing.assert_array_equal(carried_share(shared, None, cfg.consistency_tolerance),
                                  carried_share(plain, None, cfg.consistency_tolerance))
    move = np.eye(4)
    move[:3, 3] = [0.01, 0.0, 0.0]
    for graph in (plain, shared):
        lab = label_side(graph, [move], cfg, inverse=False)
        ref = label_side(plain, [move], cfg, inverse=False)
        np.testing.assert_array_equal(lab.changed, ref.changed)
        np.testing.assert_array_equal(lab.consistent, ref.consistent)


def test_carried_share_where_computes_only_those_supervoxels():
    a, b = _two_scans(4)
    labels = np.random.default_rng(5).integers(0, 30, len(a))
    side = SideGraph(a, labels, np.zeros((0, 2), int), np.zeros(len(a), bool), cKDTree(b))
    move = np.eye(4)
    move[:3, 3] = [0.02, 0.01, 0.0]
    full = carried_share(side, move, 0.04)
    where = np.arange(30) % 3 == 0
    part = carried_share(side, move, 0.04, where=where)
    np.testing.assert_array_equal(part[where], full[where])
    assert (part[~where] == 0).all() and (full[~where] > 0).any()
