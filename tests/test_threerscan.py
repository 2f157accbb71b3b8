"""3RScan evaluation on a small 3RScan-shaped fixture built from a synthetic pair:
column-major transforms, instance labels, a rescan stored in its own frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.evaluation.metrics import EvalObject, evaluate_pair
from pipeline.evaluation.synth import INTRINSICS, SynthConfig, make_pair
from pipeline.evaluation.threerscan import build_ground_truth, column_major, load_meta, select_rescans


def _write_scan(folder, scan, object_ids, poses=None):
    import open3d as o3d
    from plyfile import PlyData, PlyElement
    folder.mkdir(parents=True)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(scan.points),
                                     o3d.utility.Vector3iVector(scan.triangles))
    assert o3d.io.write_triangle_mesh(str(folder / "mesh.refined.v2.obj"), mesh)
    fields = [(k, "<f4") for k in "xyz"] + [(k, "u1") for k in ("red", "green", "blue")] + \
        [("objectId", "<u2"), ("globalId", "<u2"), ("NYU40", "u1"), ("Eigen13", "u1"), ("RIO27", "u1")]
    arr = np.zeros(len(scan.points), dtype=fields)
    for i, k in enumerate("xyz"):
        arr[k] = scan.points[:, i]
    arr["objectId"] = object_ids
    PlyData([PlyElement.describe(arr, "vertex")], text=True).write(str(folder / "labels.instances.annotated.v2.ply"))
    if poses is not None:
        seq = folder / "sequence"
        seq.mkdir()
        i = INTRINSICS
        (seq / "_info.txt").write_text(
            f"m_versionNumber = 4\nm_colorWidth = {i['width']}\nm_colorHeight = {i['height']}\n"
            f"m_calibrationColorIntrinsic = {i['fx']} 0 {i['cx']} 0 0 {i['fy']} {i['cy']} 0 0 0 1 0 0 0 0 1\n")
        for k, p in enumerate(poses):
            np.savetxt(seq / f"frame-{k:06d}.pose.txt", p)


def _ids(labels):
    # room parts (negative labels) get ids 1..5, furniture index k gets 10 + k
    return np.where(labels < 0, -labels, labels + 10).astype(np.uint16)


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("3rscan")
    pair = make_pair(0, SynthConfig(num_views=24))
    # the rescan is stored in its own frame: x_file = S^-1 x_reference, S = rescan -> reference
    a = np.radians(20.0)
    S = np.eye(4)
    S[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    S[:3, 3] = [0.7, -0.3, 0.05]
    res = pair.rescan
    res_file = type(res)(res.points @ np.linalg.inv(S)[:3, :3].T + np.linalg.inv(S)[:3, 3], res.colors,
                         res.labels, res.triangles)
    _write_scan(root / "ref0", pair.reference, _ids(pair.reference.labels), pair.poses)
    _write_scan(root / "res0", res_file, _ids(res.labels))
    gt = {o.change: o for o in pair.objects}
    moved = [o for o in pair.objects if o.change == "moved"]
    rigid = [{"instance_reference": 10 + o.scene_index, "instance_rescan": 10 + o.scene_index,
              "transform": o.transform.flatten(order="F").tolist()} for o in moved]
    meta = [{"reference": "ref0", "type": "validation",
             "scans": [{"reference": "res0", "transform": S.flatten(order="F").tolist(), "rigid": rigid,
                        "nonrigid": [], "removed": [10 + gt["removed"].scene_index]}]},
            {"reference": "ref1", "type": "train", "scans": [{"reference": "res1", "transform": np.eye(4).ravel().tolist()}]}]
    (root / "3RScan.json").write_text(json.dumps(meta))
    return root, pair, S


def test_column_major():
    m = np.arange(16.0).reshape(4, 4)
    assert np.array_equal(column_major(m.flatten(order="F")), m)
    assert np.array_equal(column_major(list(range(16)))[:, 0], [0, 1, 2, 3])


def test_split_selection(fixture_root):
    root, _, _ = fixture_root
    meta = load_meta(root)
    assert [s["reference"] for _, s in select_rescans(meta, "validation")] == ["res0"]
    assert [s["reference"] for _, s in select_rescans(meta, "all")] == ["res0", "res1"]
    assert select_rescans(meta, "validation", ["res1"]) == []


def test_ground_truth_from_3rscan_json(fixture_root):
    root, pair, S = fixture_root
    meta = load_meta(root)
    ref, scan = select_rescans(meta, "validation")[0]
    objs, s2r = build_ground_truth(root, ref, scan)
    assert np.allclose(s2r, S)
    kinds = sorted(o.change for o in objs)
    assert kinds == ["added", "moved", "moved", "removed"]    # added: an id only the rescan has
    truth = {o.change: o for o in pair.objects}
    for o in objs:
        if o.change == "moved":
            # back in the reference frame, and the transform carries one side onto the other
            moved_ref = o.reference @ o.transform[:3, :3].T + o.transform[:3, 3]
            from scipy.spatial import cKDTree
            assert cKDTree(o.rescan).query(moved_ref)[0].mean() < 0.01
    added = [o for o in objs if o.change == "added"][0]
    assert np.allclose(added.rescan.mean(0), truth["added"].rescan_points.mean(0), atol=0.05)
    # against the synthetic ground truth the 3RScan-built one scores (nearly) perfectly
    synth_truth = [EvalObject(o.change, o.transform, o.reference_points, o.rescan_points) for o in pair.objects]
    r = evaluate_pair(objs, synth_truth)
    assert r["discovery"] == 1.0 and r["mean_iou"] > 0.7 and r["type_accuracy"] == 1.0


@pytest.mark.slow
def test_eval_3rscan_command(fixture_root, tmp_path, capsys):
    from pipeline.cli import main
    root, _, _ = fixture_root
    assert main(["eval-3rscan", str(root), "--split", "validation", "--methods", "palazzolo", "ours",
                 "--out", str(tmp_path / "out"), "--format", "json", "--quiet"]) == 0
    rows = json.loads(capsys.readouterr().out)
    by = {r["method"]: r for r in rows}
    assert set(by) == {"palazzolo", "ours"}
    assert by["ours"]["discovery"] >= 0.75
    assert (tmp_path / "out" / "res0" / "ground_truth" / "result.json").is_file()
    assert (tmp_path / "out" / "table.md").is_file()
