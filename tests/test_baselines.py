"""Baselines (pipeline/evaluation/baselines.py), the method dispatch and RANSAC's inlier indices."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.evaluation.baselines import TanejaConfig, ransac_inlier_labels, taneja_side
from pipeline.errors import InputError
from pipeline.registration import RigidTransform, dominant_transforms, iterative_ransac
from pipeline.scan import Scan


def grid_scan(nx, ny, colors=None, step=0.02):
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    pts = np.stack([i.ravel() * step, j.ravel() * step, np.zeros(i.size)], 1)
    return Scan(pts, colors if colors is None else colors(pts), None, None, None, "points", step)


def test_taneja_fills_a_gap_of_uniform_colour_and_stops_at_a_colour_edge():
    # a 1 m x 0.4 m plane; x < 0.5 is red, the rest blue; detections on x in [0.1, 0.2] and [0.26, 0.4]
    scan = grid_scan(50, 20, lambda p: np.where(p[:, :1] < 0.5, [[1.0, 0, 0]], [[0, 0, 1.0]]))
    x = scan.points[:, 0]
    changed = ((x >= 0.1) & (x < 0.2)) | ((x >= 0.26) & (x < 0.4))
    out = taneja_side(scan, scan, changed, TanejaConfig(gamma=2.0))
    assert out[changed].all()
    assert out[(x >= 0.2) & (x < 0.26)].all()          # the gap between two detections is filled
    assert not out[x >= 0.5].any()                      # the colour edge stops it
    assert not taneja_side(scan, scan, np.zeros(len(x), bool)).any()


def test_taneja_drops_an_isolated_speck_with_strong_smoothing():
    scan = grid_scan(30, 30, lambda p: np.full((len(p), 3), 0.5))
    changed = np.zeros(len(scan.points), bool)
    changed[np.argmin(np.linalg.norm(scan.points - [0.3, 0.3, 0], axis=1))] = True
    assert not taneja_side(scan, scan, changed, TanejaConfig(gamma=5.0)).any()
    assert taneja_side(scan, scan, changed, TanejaConfig(gamma=0.01))[changed].all()


def test_iterative_ransac_exposes_inlier_indices():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 1, (60, 3))
    m = np.eye(4)
    m[:3, 3] = [1.0, 0, 0]
    dst = src + [1.0, 0, 0]
    dst[40:] = rng.uniform(5, 6, (20, 3))               # 20 outliers
    from pipeline.config import RegistrationConfig
    found = iterative_ransac(src, dst, RegistrationConfig(inlier_distance=0.02, min_inliers=10))
    assert found[0].inliers == 40 and sorted(found[0].inlier_index.tolist()) == list(range(40))
    # the API without the field still works, and equality ignores it
    assert RigidTransform(np.eye(4), 3).inlier_index is None


def test_dominant_transforms_inliers_index_points():
    rng = np.random.default_rng(1)
    pa = rng.uniform(0, 2, (80, 3))
    pb = pa + [0.8, 0.0, 0.0]
    desc = rng.normal(size=(80, 16))
    ts, _ = dominant_transforms(pa, desc, pb, desc)
    idx = ts[0].inlier_index
    assert idx.shape[1] == 2 and np.allclose(pb[idx[:, 1]] - pa[idx[:, 0]], [0.8, 0, 0])
    ref = Scan(pa, None, None, None, None, "points", 0.05)
    res = Scan(np.concatenate([pb, [[10.0, 10, 10]]]), None, None, None, None, "points", 0.05)
    a, b = ransac_inlier_labels(ref, res, [(pa, desc), (pb, desc)], ts, 0.01)
    assert a[idx[:, 0]].all() and b[idx[:, 1]].all() and not b[-1]


def test_gt_transforms_from_result_json(tmp_path):
    from pipeline.pipeline import load_gt_transforms
    m = np.eye(4)
    m[0, 3] = 0.5
    (tmp_path / "result.json").write_text(json.dumps(
        {"objects": [{"change": "moved", "transform": m.tolist()}, {"change": "added", "transform": None}]}))
    got = load_gt_transforms(tmp_path / "result.json")
    assert len(got) == 1 and np.allclose(got[0], m)
    assert len(load_gt_transforms(tmp_path)) == 1
    with pytest.raises(InputError):
        load_gt_transforms(None)
    with pytest.raises(InputError):
        load_gt_transforms([np.eye(3)])


def test_unknown_method_is_bad_input():
    from pipeline.pipeline import run_methods
    with pytest.raises(InputError):
        run_methods("a.ply", "b.ply", ["nope"])


@pytest.mark.slow
def test_every_method_end_to_end(tmp_path):
    from pipeline.evaluation.metrics import evaluate
    from pipeline.pipeline import METHODS, run_methods
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair
    d = tmp_path / "pair"
    write_pair(make_pair(0, SynthConfig(num_views=40)), d)
    rs = run_methods(d / "reference.ply", d / "rescan.ply", list(METHODS), poses=d / "poses.json",
                     gt_transforms=d / "ground_truth" / "result.json")
    scores = {}
    for m, r in rs.items():
        out = r.write(tmp_path / m)
        assert json.loads((out / "result.json").read_text())["method"] == m
        assert r.timings_s["total"] > 0
        scores[m] = evaluate(out, d / "ground_truth")
    assert scores["ours"]["discovery"] >= scores["ransac-inliers"]["discovery"]
    assert scores["ours"]["recall"] > scores["palazzolo"]["recall"]
    assert scores["gt-transforms"]["discovery"] >= 0.8


def test_refine_transforms_tightens_a_rough_ransac_transform():
    from pipeline.evaluation.metrics import transform_error
    from pipeline.registration import refine_transforms
    rng = np.random.default_rng(3)
    # a box-shaped object's surface, moved by T; the scene around it static
    box = rng.uniform([0, 0, 0], [0.6, 0.4, 0.5], (3000, 3))
    box[np.arange(3000) % 3 == 0, 0] = 0.0
    box[np.arange(3000) % 3 == 1, 1] = 0.0
    box[np.arange(3000) % 3 == 2, 2] = 0.5
    a = np.radians(25)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [1.0, 0.3, 0.0]
    moved = box @ T[:3, :3].T + T[:3, 3]
    b2 = np.radians(2.5)
    rough = T.copy()
    rough[:3, :3] = T[:3, :3] @ np.array([[np.cos(b2), -np.sin(b2), 0], [np.sin(b2), np.cos(b2), 0], [0, 0, 1]])
    rough[:3, 3] += [0.025, -0.02, 0.0]
    idx = np.stack([np.arange(0, 3000, 60), np.arange(0, 3000, 60)], 1)
    t = RigidTransform(rough, len(idx), idx)
    out = refine_transforms(box, moved, [t, RigidTransform(np.eye(4), 3)], box, moved)
    te0, re0 = transform_error(rough, T, box)
    te, re = transform_error(out[0].matrix, T, box)
    assert te < 0.3 * te0 and re < 0.5 * re0 and out[0].inliers == t.inliers
    assert out[1].inlier_index is None and np.array_equal(out[1].matrix, np.eye(4))


def test_gt_transforms_method_without_ground_truth_fails_first(tmp_path):
    from pipeline.cli import main
    assert main(["detect", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--method", "gt-transforms",
                 "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert main(["detect", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--method", "gt-transforms",
                 "--gt-transforms", str(tmp_path / "none.json"), "--out", str(tmp_path / "o"), "--quiet"]) == 2


# --- c2c: cloud-to-cloud distance + Euclidean clustering --------------------------------------

def _box_points(lo, hi, step=0.02):
    g = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi)]
    pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    on = np.zeros(len(pts), bool)
    for k in range(3):
        on |= np.isclose(pts[:, k], lo[k]) | np.isclose(pts[:, k], hi[k])
    return pts[on]


def _room(*boxes, seed=0):
    """A 3 m x 3 m floor (2 cm grid, 3 mm noise) with the given boxes on it: a Scan."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(150), np.arange(150), indexing="ij")
    floor = np.stack([i.ravel() * 0.02, j.ravel() * 0.02, np.zeros(i.size)], 1)
    pts = np.concatenate([floor, *[_box_points(lo, hi) for lo, hi in boxes]])
    pts = pts + rng.normal(scale=0.003, size=pts.shape)
    return Scan(pts, np.full((len(pts), 3), 0.5), None, None, None, "points", 0.02)


def test_euclidean_clusters():
    from pipeline.evaluation.baselines import euclidean_clusters
    a = _box_points((0, 0, 0), (0.3, 0.3, 0.3))
    b = _box_points((1, 0, 0), (1.2, 0.2, 0.2))
    lone = np.array([[3.0, 3.0, 3.0], [3.0, 3.03, 3.0]])
    lab = euclidean_clusters(np.concatenate([b, a, lone]), 0.05, 10)
    assert set(lab[:len(b)]) == {1} and set(lab[len(b):len(b) + len(a)]) == {0}   # the larger first
    assert (lab[-2:] == -1).all()                                                 # too small: noise


def test_c2c_removed_and_added_by_side():
    from pipeline.evaluation.baselines import c2c_objects
    chair, box = ((0.5, 0.5, 0.0), (0.9, 0.9, 0.8)), ((2.0, 2.0, 0.0), (2.4, 2.3, 0.5))
    ref, res = _room(chair, seed=1), _room(box, seed=2)
    objs = c2c_objects(ref, res)
    assert [o.change for o in objs] == ["removed", "added"]
    removed, added = objs
    assert removed.transform is None and removed.rescan is None and added.reference is None
    # the removed object is the chair where it stood (not the floor under it), the added the box
    assert np.all(removed.reference.points[:, :2] > 0.45) and np.all(removed.reference.points[:, :2] < 0.95)
    assert removed.reference.points[:, 2].max() > 0.75
    assert np.all(added.rescan.points[:, :2] > 1.95) and np.all(added.rescan.points[:, :2] < 2.45)
    # every box point over 6 cm above the floor (farther than 5 cm from the reference's floor)
    assert len(added.rescan.points) >= (_box_points(*box)[:, 2] > 0.06).sum()
    assert np.array_equal(ref.points[removed.reference.index], removed.reference.points)
    assert c2c_objects(ref, _room(chair, seed=3)) == []                           # no change: nothing


def test_c2c_runs_without_rendering(monkeypatch):
    import pipeline.pipeline as pp

    def no_render(*args, **kwargs):
        raise AssertionError("c2c rendered")
    monkeypatch.setattr(pp, "render_scan", no_render)
    chair = ((0.5, 0.5, 0.0), (0.9, 0.9, 0.8))
    out = pp.run_methods(_room(chair, seed=1), _room(seed=2), ["c2c"], config={"alignment": {"mode": "off"}})
    r = out["c2c"]
    assert [o.change for o in r.objects] == ["removed"] and r.transforms == []
    assert "render" not in r.timings_s and "c2c" in r.timings_s and "coverage" not in r.inputs
    assert "c2c" in pp.DEFAULT_METHODS and "c2c" in pp.METHODS
