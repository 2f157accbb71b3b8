"""Baselines (pipeline/baselines.py), the method dispatch and RANSAC's inlier indices."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.baselines import TanejaConfig, ransac_inlier_labels, taneja_side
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
    from pipeline.metrics import evaluate
    from pipeline.pipeline import METHODS, run_methods
    from pipeline.synth import SynthConfig, make_pair, write_pair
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
    from pipeline.metrics import transform_error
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
