"""Tests of pipeline/optimization.py on hand-built supervoxel graphs: consistency, the
per-transform Potts cut, carried shares, and the cut-pursuit option."""

from __future__ import annotations

import importlib
import itertools

import numpy as np

from pipeline.io import transform_points
import pytest
from scipy.spatial import cKDTree

from pipeline.config import OptimizationConfig
from pipeline.errors import InputError
from pipeline.optimization import (SideGraph, carried_share, label_side, optimize, potts_min_cut,
                                   seed_supervoxels)

CFG = OptimizationConfig()           # tau = 4 cm, share 0.5, p = 0.8 / 0.5, Potts weight 1


def _translation(x=0.0, y=0.0, z=0.0):
    m = np.eye(4)
    m[:3, 3] = [x, y, z]
    return m


def _yaw(deg, about=(0.0, 0.0, 0.0)):
    a = np.radians(deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = np.asarray(about) - m[:3, :3] @ np.asarray(about)
    return m


def _apply(m, p):
    return transform_points(m, p)


def _clusters(centres, n=30, half=0.03, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.concatenate([c + rng.uniform(-half, half, size=(n, 3)) for c in centres])
    labels = np.repeat(np.arange(len(centres)), n)
    return pts, labels


# chain of 5 supervoxels along x (20 cm apart), seed in supervoxel 0; the rescan holds
# T(sv0), T(sv1), T(sv2) and T(sv4) but not T(sv3): sv3 is inconsistent, sv4 consistent but
# joined to the seed only through sv3.
T = _yaw(20, about=(0.4, 0, 0)) @ _translation(0.3, 1.5, 0.0)
CENTRES = np.array([[0.2 * i, 0.0, 0.5] for i in range(5)])
CHAIN = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])


@pytest.fixture(scope="module")
def chain():
    pts, labels = _clusters(CENTRES)
    rescan_pts = _apply(T, pts[labels != 3])
    static = np.random.default_rng(1).uniform([-2, -2, 2], [2, 2, 3], size=(200, 3))   # far away
    rescan_pts = np.concatenate([rescan_pts, static])
    changed = labels == 0
    side = SideGraph(pts, labels, CHAIN, changed, cKDTree(rescan_pts))
    return side, rescan_pts


def test_change_spreads_across_consistent_neighbours_only(chain):
    side, _ = chain
    lab = label_side(side, [T], CFG, inverse=False)
    assert lab.seeds.tolist() == [True, False, False, False, False]
    assert lab.consistent.tolist() == [[True, True, True, False, True]]
    assert lab.by_transform.tolist() == [[True, True, True, False, False]]
    assert lab.changed.tolist() == [True, True, True, False, False]


def test_an_inconsistent_transform_spreads_nothing(chain):
    side, _ = chain
    other = _translation(0, 0, -3.0)
    lab = label_side(side, [other], CFG, inverse=False)
    assert not lab.consistent.any()
    assert lab.changed.tolist() == [True, False, False, False, False]
    # fused over both: union of the per-transform cuts
    both = label_side(side, [other, T], CFG, inverse=False)
    assert both.by_transform.shape == (2, 5)
    assert both.changed.tolist() == [True, True, True, False, False]


def test_weak_potts_weight_keeps_the_seed_alone(chain):
    side, _ = chain
    # with p_changed_other = 0.3 the neighbours have evidence against change: a weak Potts
    # term leaves the seed alone, a strong one makes the consistent run one label
    weak = OptimizationConfig(p_changed_other=0.3, potts_weight=0.1)
    strong = OptimizationConfig(p_changed_other=0.3, potts_weight=5.0)
    assert label_side(side, [T], weak, False).changed.tolist() == [True, False, False, False, False]
    # strong: sv0 (0.8) vs sv1, sv2 (0.3 each): the cheaper label for all three is "static"
    assert label_side(side, [T], strong, False).changed.tolist() == [False] * 5


def test_rescan_side_uses_the_inverse(chain):
    side, rescan_pts = chain
    res_labels = np.concatenate([side.labels[side.labels != 3], np.full(200, 5)])
    res_labels[res_labels == 4] = 3          # relabel 0..3 (+ 4 for the static block)
    res_labels[res_labels == 5] = 4
    res = SideGraph(rescan_pts, res_labels, np.array([[0, 1], [1, 2], [2, 3]]),
                    np.arange(len(rescan_pts)) < 30, cKDTree(side.points))
    inv = label_side(res, [T], CFG, inverse=True)
    assert inv.consistent.tolist() == [[True, True, True, True, False]]
    assert inv.changed.tolist() == [True, True, True, True, False]
    wrong = label_side(res, [T], CFG, inverse=False)     # applying T instead of T^-1 explains nothing
    assert not wrong.consistent.any()
    ref_lab, res_lab = optimize(side, res, [T], CFG)
    assert ref_lab.changed.tolist() == [True, True, True, False, False]
    assert res_lab.changed.tolist() == inv.changed.tolist()


def test_floor_under_in_plane_translation_is_not_consistent():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 21), np.linspace(0, 1, 21)), -1).reshape(-1, 2)
    floor = np.column_stack([g, np.zeros(len(g))])                   # supervoxel 0
    box, _ = _clusters([[3.0, 3.0, 0.3]], n=60, half=0.1)            # supervoxel 1
    move = _translation(0.3, 0.0, 0.0)
    big = np.stack(np.meshgrid(np.linspace(-1, 5, 121), np.linspace(-1, 5, 121)), -1).reshape(-1, 2)
    rescan = np.concatenate([np.column_stack([big, np.zeros(len(big))]), _apply(move, box)])
    pts = np.concatenate([floor, box])
    labels = np.r_[np.zeros(len(floor), int), np.ones(len(box), int)]
    side = SideGraph(pts, labels, np.zeros((0, 2), int), np.zeros(len(pts), bool), cKDTree(rescan))
    s_t = carried_share(side, move, CFG.consistency_tolerance)
    s_i = carried_share(side, None, CFG.consistency_tolerance)
    assert s_t[0] == pytest.approx(1.0) and s_i[0] == pytest.approx(1.0)   # T and identity both explain it
    lab = label_side(side, [move], CFG, inverse=False)
    assert lab.consistent.tolist() == [[False, True]]                # the box moved, the floor did not


def test_without_transforms_only_seeds_are_changed(chain):
    side, _ = chain
    changed = np.isin(side.labels, [0, 2]) & (np.arange(len(side.labels)) % 2 == 0)
    s = SideGraph(side.points, side.labels, side.edges, changed, side.other_tree)
    lab = label_side(s, [], CFG, inverse=False)
    assert lab.seeds.tolist() == [True, False, True, False, False]
    assert lab.changed.tolist() == lab.seeds.tolist()
    assert lab.consistent.shape == (0, 5) and lab.by_transform.shape == (0, 5)


def test_seed_share_threshold(chain):
    side, _ = chain
    changed = np.zeros(len(side.labels), bool)
    changed[:3] = True                         # 3 of sv0's 30 points: share 0.1
    s = SideGraph(side.points, side.labels, side.edges, changed, side.other_tree)
    assert seed_supervoxels(s, 0.0).tolist() == [True, False, False, False, False]
    assert seed_supervoxels(s, 0.2).tolist() == [False] * 5


def test_carried_share_tiny_example():
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0], [11, 0, 0]], float)
    labels = np.array([0, 0, 0, 0, 2, 2])               # supervoxel 1 is empty
    other = np.array([[0, 0, 0.01], [1, 0, 0], [2, 0, 0.5], [11.02, 0, 0]])
    side = SideGraph(pts, labels, np.zeros((0, 2), int), np.zeros(6, bool), cKDTree(other))
    assert carried_share(side, None, 0.04).tolist() == [0.5, 0.0, 0.5]
    assert carried_share(side, _translation(1.0), 0.04).tolist() == [0.25, 0.0, 0.5]
    assert carried_share(side, _translation(1.0), 0.6).tolist() == [0.5, 0.0, 0.5]


def _energy(labels, p, edges, w):
    u = np.where(labels, -np.log(p), -np.log1p(-p)).sum()
    return u + w * sum(labels[i] != labels[j] for i, j in edges)


def test_potts_min_cut_is_exact_against_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(25):
        m = 8
        p = rng.choice([0.2, 0.5, 0.8, rng.uniform(0.05, 0.95)], size=m)
        edges = np.array([e for e in itertools.combinations(range(m), 2) if rng.random() < 0.3]).reshape(-1, 2)
        w = rng.uniform(0.1, 2.0)
        got = potts_min_cut(p, edges, w)
        best = min(_energy(np.array(lab, bool), p, edges, w) for lab in itertools.product([0, 1], repeat=m))
        assert _energy(got, p, edges, w) == pytest.approx(best, abs=1e-9)


def test_potts_ties_resolve_to_static():
    assert potts_min_cut(np.array([0.5, 0.5, 0.5]), np.zeros((0, 2), int), 1.0).tolist() == [False] * 3
    assert potts_min_cut(np.array([0.5, 0.5]), np.array([[0, 1]]), 1.0).tolist() == [False, False]
    assert potts_min_cut(np.array([0.8, 0.5, 0.5]), np.array([[0, 1]]), 1.0).tolist() == [True, True, False]


def _cut_pursuit_available() -> bool:
    for mod in ("pycut_pursuit.cp_d1_lsx", "cp_d1_lsx"):
        try:
            importlib.import_module(mod).cp_d1_lsx
            return True
        except Exception:
            continue
    return False


CP = _cut_pursuit_available()


@pytest.mark.skipif(not CP, reason="pycut-pursuit (cp_d1_lsx) does not import here; the missing_extra path is tested instead")
def test_cutpursuit_runs_and_keeps_the_seeds(chain):
    side, _ = chain
    lab = label_side(side, [T], OptimizationConfig(method="cutpursuit"), inverse=False)
    assert lab.changed.dtype == bool and lab.changed.shape == (5,)
    assert lab.changed[lab.seeds].all()
    assert not lab.changed[3]                       # no consistent edge reaches sv3


@pytest.mark.skipif(CP, reason="pycut-pursuit imports here; the cutpursuit run is tested instead")
def test_cutpursuit_without_the_extra_raises_missing_extra(chain):
    side, _ = chain
    with pytest.raises(InputError) as e:
        label_side(side, [T], OptimizationConfig(method="cutpursuit"), inverse=False)
    assert e.value.code == "missing_extra"
    assert "cutpursuit" in str(e.value)
