"""The real-scan suite (pipeline/evaluation/realscan.py): its plan, the build-time interpenetration check,
the rescan simulation, the structure metric and the RESULTS.md section. Cases built from
``../shared/data`` are marked ``shared_data`` and skipped (naming the path) when it is absent."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.evaluation.bench import REAL_BEGIN, REAL_END, real_quick_suite, real_suite, write_results
from pipeline.io import read_points_ply, transform_points
from pipeline.evaluation.metrics import EvalObject, aggregate, evaluate_pair, evaluate_structure_pair, structure_counts
from pipeline.evaluation.realscan import (SCENARIOS, InterpenetrationError, assert_no_interpenetration, misalignment,
                               room_of, simulate_rescan)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"needs {path} (shared data is not part of the repository)")
    return path


def _box(lo, hi, step=0.02) -> np.ndarray:
    """Points on the surface of an axis-aligned box (m)."""
    g = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi)]
    pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    on = np.zeros(len(pts), bool)
    for k in range(3):
        on |= np.isclose(pts[:, k], lo[k]) | np.isclose(pts[:, k], hi[k])
    return pts[on]


def test_plan():
    full, quick = real_suite(), real_quick_suite()
    assert len(full) >= 60
    assert len({c.seed for c in full}) == len(full) and len({c.name for c in full}) == len(full)
    assert {c.scenario for c in full} == set(SCENARIOS)
    assert len({room_of(c.synth["room"]) for c in full}) >= 10
    assert 10 <= len(quick) <= 14 and {c.name for c in quick} <= {c.name for c in full}
    assert len({room_of(c.synth["room"]) for c in quick}) >= 6
    assert room_of("dense:scene0000_01+scene0000_02") == "scene0000" and room_of("3rscan-2") == "3rscan"


def test_interpenetration_check():
    a = _box((0, 0, 0), (0.4, 0.4, 0.4))
    near = _box((0.405, 0, 0), (0.8, 0.4, 0.4))       # 5 mm away: interpenetrates (< 1 cm)
    far = _box((0.44, 0, 0), (0.8, 0.4, 0.4))         # 4 cm away
    with pytest.raises(InterpenetrationError):
        assert_no_interpenetration(a, near)
    assert_no_interpenetration(a, far)
    touch = _box((0.41, 0, 0), (0.8, 0.4, 0.4))       # 1 cm: a touching partner
    assert_no_interpenetration(a, np.zeros((0, 3)), partner=touch)
    with pytest.raises(InterpenetrationError):        # a partner 4 cm away does not touch
        assert_no_interpenetration(a, np.zeros((0, 3)), partner=far)
    with pytest.raises(InterpenetrationError):        # the partner may not excuse the others
        assert_no_interpenetration(a, near, partner=touch)


def test_simulate_rescan():
    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(0, 4, (20000, 2)), np.zeros(20000)]
    obj = _box((1.0, 1.0, 0.0), (1.5, 1.5, 0.5))
    pts = np.concatenate([floor, obj])
    idx, info = simulate_rescan(pts, np.zeros_like(pts), obj, np.random.default_rng(1))
    out = info["points"]
    assert 0.55 < len(idx) / len(pts) < 0.95                 # kept share, holes and the unscanned part
    assert not np.isin(out[:, 0], pts[:, 0]).any()           # a different sampling, not the same points
    d = np.linalg.norm(out - pts[idx], axis=1)
    spacing = info["spacing_m"]
    assert d.max() < 0.5 * spacing + 6 * 0.008
    # the floor points' height is the noise alone: 3-8 mm
    fl = idx < len(floor)
    assert 0.003 * 0.9 < out[fl, 2].std() < 0.008 * 1.1
    kept_obj = (idx >= len(floor)).sum() / len(obj)
    assert kept_obj >= 0.75                                   # no hole, no cut on the protected object
    assert 0.10 * 0.9 <= info["unscanned"]["share"] <= 0.25
    m = info["misalignment"]
    ang = math.degrees(math.acos(np.clip((np.trace(m[:3, :3]) - 1) / 2, -1, 1)))
    assert 0.2 - 1e-6 <= ang <= 0.5 + 1e-6


def test_misalignment_range():
    c = np.array([1.0, 2.0, 0.5])
    for s in range(5):
        m = misalignment(np.random.default_rng(s), c)
        assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3))
        shift = np.linalg.norm(transform_points(m, c[None])[0] - c)
        assert 0.01 - 1e-9 <= shift <= 0.02 + 1e-9


def test_structure_metric():
    floor = np.c_[np.random.default_rng(0).uniform(0, 2, (1100, 2)), np.zeros(1100)]
    floor = floor[(floor[:, 0] < 0.5) | (floor[:, 0] > 0.53)][:1000]     # a 3 cm gap at x = 0.5
    wall = np.c_[np.full(500, 3.0), np.random.default_rng(1).uniform(0, 2, (500, 2))]
    chair = _box((1.0, 1.0, 0.05), (1.4, 1.4, 0.8))
    clean = structure_counts([EvalObject("removed", None, chair, None)], floor, wall)
    assert clean["structure_inside"] == 0 and clean["structure_points"] == 1500
    # an object that swallowed a patch of floor (x < 0.5): those floor points are inside it
    patch = floor[floor[:, 0] < 0.5]
    bad = evaluate_structure_pair([EvalObject("removed", None, np.concatenate([chair, patch]), None)], floor, wall)
    assert bad["structure_share"] == pytest.approx(len(patch) / 1500)
    # pooled over pairs; such pairs stay out of the object figures of a suite
    other = evaluate_pair([], [EvalObject("added", None, None, chair)])
    agg = aggregate([bad, other])
    assert agg["structure_share"] == pytest.approx(len(patch) / 1500)
    assert agg["pairs"] == 1 and agg["fp_objects"] == 0 and agg["discovery"] == 0.0


def _report(suite: str) -> dict:
    g = np.random.default_rng(0).uniform(0, 1, (200, 3))
    e = evaluate_pair([EvalObject("added", None, None, g)], [EvalObject("added", None, None, g)])
    case = {"case": "real-added-scene0001_00-1", "scenario": "added", "kind": "real", "room": "scene0001_00",
            "results": {"c2c": {"eval": e, "seconds": 1.0}}}
    return {"suite": suite, "methods": ["c2c"], "cases": [case], "rows": [], "semi_real": None, "failed": []}


def test_results_real_section(tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text("# Benchmark results: suite `full`\n\nsynthetic tables\n")
    write_results(path, _report("real-quick"))
    text = path.read_text()
    assert text.startswith("# Benchmark results: suite `full`") and "synthetic tables" in text
    assert text.count(REAL_BEGIN) == 1 and "### Per scenario" in text and "added (1 pairs)" in text
    write_results(path, _report("real"))                     # replaced, not appended twice
    text = path.read_text()
    assert text.count(REAL_BEGIN) == 1 and "suite `real`" in text and "suite `real-quick`" not in text
    assert text.index(REAL_END) > text.index(REAL_BEGIN)


def test_real_suite_says_when_data_is_absent(tmp_path):
    from pipeline.evaluation.bench import run_suite
    report = run_suite("real-quick", ["palazzolo"], cache=tmp_path / "cache", data_root=tmp_path / "nothing")
    assert report["cases"] == [] and "absent" in report["semi_real"]["note"]
    assert str(tmp_path / "nothing") in report["semi_real"]["note"]


# --------------------------------------------------------------------------- built from the shared data

@pytest.mark.shared_data
def test_build_moved_case(tmp_path):
    from pipeline.evaluation.realscan import build_case
    root = DATA
    _need(root / "scannet_votenet_instances" / "scene0005_00_vert.npy")
    info = build_case(root, "moved", "scene0005_00", 7004, tmp_path)
    gt = json.loads((tmp_path / "ground_truth" / "result.json").read_text())
    (o,) = gt["objects"]
    t = np.asarray(o["transform"])
    assert o["change"] == "moved" and np.isclose(t[2, 2], 1.0)          # a yaw only: furniture stays upright
    ref_side = read_points_ply(tmp_path / "ground_truth" / o["reference"]["points"])
    res_side = read_points_ply(tmp_path / "ground_truth" / o["rescan"]["points"])
    c = ref_side.mean(0)
    assert 0.1 - 1e-6 <= np.linalg.norm(transform_points(t, c[None])[0, :2] - c[:2]) <= 1.5 + 0.5
    # the rescan side is the moved object resampled (within noise + half the spacing), not copied
    from scipy.spatial import cKDTree
    d = cKDTree(transform_points(t, ref_side)).query(res_side)[0]
    assert np.median(d) < 0.03 and (d > 0).all()
    ref, res = read_points_ply(tmp_path / "reference.ply"), read_points_ply(tmp_path / "rescan.ply")
    assert not np.isin(res[:, 0].astype(np.float32), ref[:, 0].astype(np.float32)).all()
    assert len(res) < len(ref) * 1.0 + 500 and 0.003 <= info["noise_m"] <= 0.008


@pytest.mark.shared_data
def test_build_revisit_aligns(tmp_path):
    from pipeline.evaluation.realscan import build_case
    _need(DATA / "scannet_votenet_instances" / "scene0000_01_vert.npy")
    info = build_case(DATA, "revisit", "scene0000_00+scene0000_01", 1, tmp_path)
    assert info["fitness_5cm"] > 0.6 and info["rmse_m"] < 0.03
    sref = read_points_ply(tmp_path / "ground_truth" / "structure_reference.ply")
    sres = read_points_ply(tmp_path / "ground_truth" / "structure_rescan.ply")
    from scipy.spatial import cKDTree
    # aligned: most structure points of the rescan lie within 5 cm of the reference's
    assert np.mean(cKDTree(sref).query(sres)[0] < 0.05) > 0.6


def test_xy_shift_finds_the_offset_of_two_plans():
    from pipeline.evaluation.realscan import xy_shift
    rng = np.random.default_rng(0)
    # an L-shaped room's walls in plan view, the rescan 0.35 m / -0.6 m off and partly missing
    walls = np.concatenate([np.c_[rng.uniform(0, 5, 800), np.zeros(800)],
                            np.c_[np.zeros(500), rng.uniform(0, 3, 500)],
                            np.c_[rng.uniform(0, 2, 300), np.full(300, 3.0)],
                            np.c_[np.full(300, 5.0), rng.uniform(0, 1.5, 300)]])
    rescan = walls[rng.random(len(walls)) < 0.7] - [0.35, -0.6]
    assert np.allclose(xy_shift(walls, rescan), [0.35, -0.6], atol=0.051)


def test_default_methods_and_structure_folders(tmp_path):
    from pipeline.evaluation.bench import default_methods, evaluate_case
    from pipeline.io import write_points_ply
    from pipeline.evaluation.semireal import _gt_dict
    assert default_methods("real") == default_methods("real-quick") == ["ours", "palazzolo", "taneja", "c2c"]
    assert "c2c" in default_methods("full") and "gt-transforms" in default_methods("full")
    # a ground-truth folder with structure points is scored on structure (a real revisit)
    floor = np.c_[np.random.default_rng(0).uniform(0, 2, (500, 2)), np.zeros(500)]
    write_points_ply(tmp_path / "structure_reference.ply", floor)
    write_points_ply(tmp_path / "structure_rescan.ply", floor)
    (tmp_path / "result.json").write_text(json.dumps(_gt_dict([])))
    e = evaluate_case([EvalObject("added", None, None, floor[:50])], tmp_path)
    assert e["structure_share"] == pytest.approx(0.5 * np.mean(np.min(np.linalg.norm(
        floor[:, None, :] - floor[None, :50, :], axis=2), axis=1) <= 0.02), abs=1e-9)
    assert e["mean_iou"] is None and e["fp_objects"] is None


@pytest.mark.shared_data
def test_touching_case_touches_in_the_reference(tmp_path):
    """The reference of a touching pair (real points, no noise): the object's points come within
    0.5-2 cm of another non-floor point, never closer."""
    from scipy.spatial import cKDTree
    from pipeline.evaluation.realscan import FLOOR_NYU40, FloorModel, build_case, load_scannet
    _need(DATA / "scannet_votenet_instances" / "scene0008_00_vert.npy")
    build_case(DATA, "touching", "scene0008_00", 7039, tmp_path)
    gt = json.loads((tmp_path / "ground_truth" / "result.json").read_text())
    (o,) = gt["objects"]
    obj = read_points_ply(tmp_path / "ground_truth" / o["reference"]["points"])
    ref = read_points_ply(tmp_path / "reference.ply")
    room = load_scannet(DATA, "scene0008_00")
    floor = FloorModel(room.points[room.nyu == FLOOR_NYU40])
    mine = cKDTree(obj).query(ref)[0] < 1e-4
    other = ref[~mine & (ref[:, 2] > floor.height(ref[:, :2]) + 0.03)]
    gap = cKDTree(other).query(obj)[0].min()
    assert 0.005 - 1e-4 <= gap <= 0.02 + 1e-4
