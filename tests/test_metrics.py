"""Metrics on hand-made cases with known answers (pipeline/evaluation/metrics.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.evaluation.threerscan import write_ground_truth
from pipeline.evaluation.metrics import (EvalObject, aggregate, discovery_cc, evaluate, evaluate_pair, transform_error,
                              voxel_set)

V = 0.1


def cube(origin, n=(4, 4, 4), step=V):
    """One point at the centre of each voxel of an n[0] x n[1] x n[2] block of 10 cm voxels."""
    i, j, k = np.meshgrid(*[np.arange(m) for m in n], indexing="ij")
    return np.asarray(origin, float) + (np.stack([i, j, k], -1).reshape(-1, 3) + 0.5) * step


def shift(dx, dy=0.0, yaw_deg=0.0, centre=(0, 0, 0)):
    a = np.radians(yaw_deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    c = np.asarray(centre, float)
    m[:3, 3] = c - m[:3, :3] @ c + [dx, dy, 0]
    return m


def test_perfect_prediction_scores_one():
    a = cube((0, 0, 0))
    t = shift(1.0)
    truth = [EvalObject("moved", t, a, a + [1.0, 0, 0]), EvalObject("removed", None, cube((3, 0, 0)), None)]
    r = evaluate_pair(truth, truth)
    assert r["mean_iou"] == 1.0 and r["discovery"] == 1.0 and r["discovery_cc"] == 1.0
    assert r["recall"] == 1.0 and r["precision"] == 1.0
    assert r["accuracy"] == 1.0 and r["completeness"] == 1.0
    assert r["type_accuracy"] == 1.0
    assert r["transform_recall_10cm_10deg"] == 1.0 and r["median_translation_error_m"] == pytest.approx(0, abs=1e-9)
    assert r["fp_objects"] == 0 and r["fp_volume_m3"] == 0


def test_half_overlap_iou_and_recall_precision():
    # truth 4x4x4 = 64 voxels; prediction the upper half plus 32 voxels beside it
    g = cube((0, 0, 0))
    p = np.concatenate([cube((0, 0, 0.2), (4, 4, 2)), cube((0.4, 0, 0.2), (4, 4, 2))])
    r = evaluate_pair([EvalObject("added", None, None, p)], [EvalObject("added", None, None, g)])
    # intersection 32, union 64 + 32 = 96
    assert r["mean_iou"] == pytest.approx(1 / 3)
    assert r["discovery"] == 1.0
    assert r["recall"] == pytest.approx(0.5) and r["precision"] == pytest.approx(0.5)
    # accuracy: half the predicted points lie on ground-truth points; completeness: half of the truth
    assert r["accuracy"] == pytest.approx(0.5) and r["completeness"] == pytest.approx(0.5)


def test_discovery_threshold_is_strictly_above_0_2():
    g = cube((0, 0, 0), (10, 1, 1))            # 10 voxels
    p = cube((0, 0, 0), (2, 1, 1))             # IoU 2/10 = 0.2: not discovered
    r = evaluate_pair([EvalObject("added", None, None, p)], [EvalObject("added", None, None, g)])
    assert r["mean_iou"] == pytest.approx(0.2) and r["discovery"] == 0.0
    assert r["type_accuracy"] == 0.0            # no match above 0.2: the type is not recovered
    p3 = cube((0, 0, 0), (3, 1, 1))
    assert evaluate_pair([EvalObject("added", None, None, p3)], [EvalObject("added", None, None, g)])["discovery"] == 1


def test_sides_scored_separately_and_change_type():
    a = cube((0, 0, 0))
    truth = [EvalObject("moved", shift(2.0), a, a + [2.0, 0, 0])]
    # only the new place found, typed "added"
    pred = [EvalObject("added", None, None, a + [2.0, 0, 0])]
    r = evaluate_pair(pred, truth)
    assert [s["iou"] for s in r["sides"]] == [0.0, 1.0]
    assert r["mean_iou"] == 0.5 and r["discovery"] == 0.5
    assert r["type_accuracy"] == 0.0
    assert r["transform_recall_10cm_10deg"] == 0.0 and r["transform_recovered"] == 0
    assert r["recall"] == 0.5 and r["precision"] == 1.0


def test_discovery_cc_merges_touching_objects():
    # two ground-truth objects touching form one component; the paper's protocol sees one
    g1, g2 = cube((0, 0, 0)), cube((0.4, 0, 0))
    truth = [EvalObject("added", None, None, g1), EvalObject("added", None, None, g2)]
    pred = [EvalObject("added", None, None, np.concatenate([g1, g2]))]
    r = evaluate_pair(pred, truth)
    assert r["discovery_cc"] == 1.0              # one component, IoU 1
    assert r["mean_iou"] == pytest.approx(0.5)   # each object: 64 / 128
    # the function itself: two separate truth components, one predicted over one of them
    t = voxel_set(np.concatenate([g1, cube((2, 0, 0))]), V)
    assert discovery_cc([t], [voxel_set(g1, V)]) == (1, 2)


def test_transform_errors_and_recall_thresholds():
    a = cube((0, 0, 0), (6, 2, 3))               # not symmetric under a quarter turn
    c = a.mean(0)
    gt = shift(1.0, yaw_deg=30, centre=c)
    for pred_t, ok10, ok20 in ((shift(1.15, yaw_deg=30, centre=c), False, True),
                               (shift(1.0, yaw_deg=38, centre=c), True, True),
                               (shift(1.0, yaw_deg=55, centre=c), False, False)):
        pts = a @ pred_t[:3, :3].T + pred_t[:3, 3]
        r = evaluate_pair([EvalObject("moved", pred_t, a, pts)],
                          [EvalObject("moved", gt, a, a @ gt[:3, :3].T + gt[:3, 3])])
        assert r["transform_recall_10cm_10deg"] == float(ok10)
        assert r["transform_recall_20cm_20deg"] == float(ok20)
    te, re = transform_error(shift(1.15, yaw_deg=30, centre=c), gt, a)
    assert te == pytest.approx(0.15) and re == pytest.approx(0.0, abs=1e-6)


def test_symmetric_object_takes_the_smallest_error():
    a = cube((0, 0, 0), (4, 4, 2))               # square footprint: a quarter turn looks the same
    c = a.mean(0)
    gt = shift(1.0, yaw_deg=90, centre=c)
    te, re = transform_error(shift(1.0, centre=c), gt, a)
    assert te == pytest.approx(0, abs=1e-9) and re == pytest.approx(0, abs=1e-6)


def test_no_change_pair_false_objects_and_volume():
    pred = [EvalObject("added", None, None, cube((0, 0, 0), (3, 3, 3))),   # 27 voxels = 0.027 m^3
            EvalObject("removed", None, cube((2, 0, 0), (2, 2, 2)), None)]  # 8 voxels = 0.008 m^3
    r = evaluate_pair(pred, [])
    assert r["mean_iou"] is None and r["recall"] is None
    assert r["nochange_false_objects"] == 2
    assert r["nochange_false_volume_m3"] == pytest.approx(0.035)
    assert r["nochange_clean_share"] == 0.0      # one object above 0.02 m^3
    clean = evaluate_pair(pred[1:], [])
    assert clean["nochange_clean_share"] == 1.0
    assert evaluate_pair([], [])["nochange_false_objects"] == 0


def test_false_object_on_a_pair_with_change():
    g = cube((0, 0, 0))
    r = evaluate_pair([EvalObject("added", None, None, g), EvalObject("added", None, None, cube((3, 3, 0)))],
                      [EvalObject("added", None, None, g)])
    assert r["fp_objects"] == 1 and r["fp_volume_m3"] == pytest.approx(0.064)
    assert r["precision"] == pytest.approx(0.5)


def test_aggregate_pools_sides_and_averages_pairs():
    g = cube((0, 0, 0))
    full = evaluate_pair([EvalObject("added", None, None, g)], [EvalObject("added", None, None, g)])
    none = evaluate_pair([], [EvalObject("added", None, None, g), EvalObject("removed", None, g + 2, None)])
    nochange = evaluate_pair([EvalObject("added", None, None, g)], [])
    s = aggregate([full, none, nochange])
    assert s["pairs"] == 3 and s["pairs_without_change"] == 1
    assert s["mean_iou"] == pytest.approx(1 / 3)      # sides: 1, 0, 0
    assert s["discovery"] == pytest.approx(1 / 3)
    assert s["recall"] == pytest.approx(0.5)          # pairs with change: 1 and 0
    assert s["discovery_cc"] == pytest.approx(0.5)
    assert s["nochange_false_objects"] == 1.0
    assert s["fp_objects"] == pytest.approx(1 / 3)


def test_folders_and_cli(tmp_path, capsys):
    a = cube((0, 0, 0))
    truth = [EvalObject("moved", shift(1.0), a, a + [1.0, 0, 0])]
    write_ground_truth(truth, tmp_path / "gt")     # the writer eval-3rscan uses
    write_ground_truth(truth, tmp_path / "res")
    assert evaluate(tmp_path / "res", tmp_path / "gt")["mean_iou"] == pytest.approx(1.0, abs=1e-6)
    assert main(["eval", str(tmp_path / "res"), str(tmp_path / "gt"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("mean_iou", "discovery", "discovery_cc", "recall", "precision", "accuracy", "completeness",
                "transform_recall_10cm_10deg", "transform_recall_20cm_20deg", "median_translation_error_m",
                "median_rotation_error_deg", "type_accuracy", "fp_objects", "fp_volume_m3"):
        assert key in out
    assert main(["eval", str(tmp_path / "res"), str(tmp_path / "gt")]) == 0
    assert "discovery_cc" in capsys.readouterr().out
    assert main(["eval", str(tmp_path / "nope"), str(tmp_path / "gt")]) == 2
