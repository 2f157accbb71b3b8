"""End to end: generated scan pairs through ``detect_changes``, scored against their ground truth."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pipeline import Cancelled, detect_changes
from pipeline.evaluation.metrics import score_objects
from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair

pytestmark = pytest.mark.slow


def _check_found(result_dir, truth_dir):
    scores = score_objects(result_dir, truth_dir)
    assert scores, "the ground truth has objects"
    for s in scores:
        assert s.iou > 0.5, f"ground-truth object {s.id} ({s.change}) found with IoU {s.iou:.2f}"
        assert s.predicted_change == s.change, f"object {s.id}: {s.change} reported as {s.predicted_change}"
        if s.change == "moved":
            assert s.translation_error < 0.05, s
            assert s.rotation_error < 5.0, s
    return scores


@pytest.fixture(scope="module")
def mesh_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("mesh_pair")
    write_pair(make_pair(0, SynthConfig()), d)
    return d


@pytest.fixture(scope="module")
def cloud_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("cloud_pair")
    write_pair(make_pair(1, SynthConfig(point_cloud=True)), d)
    return d


def test_mesh_pair_every_change_found(mesh_pair, tmp_path):
    stages = []
    result = detect_changes(mesh_pair / "reference.ply", mesh_pair / "rescan.ply", poses=mesh_pair / "poses.json",
                            progress=lambda s, f: stages.append((s, f)), keep_stages=True)
    out = result.write(tmp_path / "out", debug=True)
    _check_found(out, mesh_pair / "ground_truth")
    # progress: every stage reported, fractions never go back, ends at 1
    names = [s for s, _ in stages]
    for stage in ("load", "render", "detect", "supervoxels", "descriptors", "registration", "optimization",
                  "objects"):
        assert stage in names
    fr = [f for _, f in stages]
    assert all(b >= a - 1e-9 for a, b in zip(fr, fr[1:])) and fr[-1] == 1.0
    # the result folder as documented
    res = json.loads((out / "result.json").read_text())
    assert res["schema_version"] == 1 and res["frame"] == "reference"
    assert set(res["timings_s"]) >= {"load", "render", "total"}
    for o in res["objects"]:
        for side in ("reference", "rescan"):
            if o[side]:
                assert (out / o[side]["points"]).is_file()
        assert (o["transform"] is None) == (o["change"] != "moved")
        assert 0.0 <= o["score"] <= 1.0
    assert (out / "changes.ply").is_file()
    assert (out / "stages" / "initial_reference.ply").is_file()


def test_point_cloud_pair_every_change_found(cloud_pair, tmp_path):
    result = detect_changes(cloud_pair / "reference.ply", cloud_pair / "rescan.ply", poses=cloud_pair / "poses.json")
    assert result.inputs["reference"]["kind"] == "points"
    _check_found(result.write(tmp_path / "out"), cloud_pair / "ground_truth")


def test_cli_detect_matches_library_and_prints_table(mesh_pair, tmp_path):
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "detect", mesh_pair / "reference.ply",
                        mesh_pair / "rescan.ply", "--poses", mesh_pair / "poses.json", "--out", tmp_path / "cli"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "moved" in p.stdout and "changed object(s)" in p.stdout
    res = json.loads((tmp_path / "cli" / "result.json").read_text())
    assert sorted(o["change"] for o in res["objects"]) == ["added", "moved", "moved", "removed"]


def test_cancel_from_progress_callback(mesh_pair):
    def cancel_at_supervoxels(stage, fraction):
        if stage == "supervoxels":
            raise Cancelled("stop")
    with pytest.raises(Cancelled):
        detect_changes(mesh_pair / "reference.ply", mesh_pair / "rescan.ply", poses=mesh_pair / "poses.json",
                       progress=cancel_at_supervoxels)


def test_rescan_to_reference_is_applied(mesh_pair, tmp_path):
    """The rescan moved away by M and given M^-1 as rescan-to-reference gives the same answer."""
    from pipeline.io import load_scan
    from pipeline.pipeline import transform_scan
    m = np.eye(4)
    a = np.radians(20)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = [3.0, -1.0, 0.5]
    res = transform_scan(load_scan(mesh_pair / "rescan.ply"), m)
    out = detect_changes(load_scan(mesh_pair / "reference.ply"), res, poses=mesh_pair / "poses.json",
                         rescan_to_reference=np.linalg.inv(m)).write(tmp_path / "aligned")
    _check_found(out, mesh_pair / "ground_truth")
