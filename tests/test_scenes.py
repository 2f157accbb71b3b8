"""Scenes without the service: the reference cache (a cached run equals an uncached one) and
`ocm scene init / revisit / promote / history` on three semi-real revisits of a real ScanNet room
(tests/scene_visits.py): an object moved twice, another removed then back."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from scene_visits import build_visits, carried, data_root, near, track_near

PY = sys.executable
ROOT = data_root()
needs_data = pytest.mark.skipif(ROOT is None, reason="the shared ScanNet rooms (../shared/data/"
                                "scannet_votenet_instances) are absent")


@pytest.fixture(scope="module")
def visits(tmp_path_factory):
    folder = tmp_path_factory.mktemp("visits")
    return folder, build_visits(ROOT, folder)


def _comparable(d: dict) -> dict:
    d = json.loads(json.dumps(d))
    d.pop("timings_s")
    d["inputs"]["alignment"].pop("seconds", None)
    d["inputs"].pop("reference_cache", None)
    return d


@needs_data
def test_cached_run_gives_the_uncached_result(visits, tmp_path):
    from pipeline import detect_changes
    from pipeline.reference import DEPENDS, ReferenceCache
    folder, _ = visits
    ref, res = folder / "reference.ply", folder / "visit1.ply"
    plain = detect_changes(ref, res).to_dict()
    cold = ReferenceCache.for_file(tmp_path / "cache", ref)
    first = detect_changes(ref, res, reference_cache=cold).to_dict()
    assert cold.hits == [] and sorted(cold.stored) == sorted(DEPENDS)
    warm = ReferenceCache.for_file(tmp_path / "cache", ref)
    second = detect_changes(ref, res, reference_cache=warm).to_dict()
    assert sorted(warm.hits) == sorted(DEPENDS) and warm.stored == []
    assert second["inputs"]["reference_cache"]["reused"] == sorted(DEPENDS)
    assert plain["objects"], "the visit's moved object is found"
    assert _comparable(first) == _comparable(plain)
    assert _comparable(second) == _comparable(plain)
    # a config that changes a product is a miss for that product only
    other = ReferenceCache.for_file(tmp_path / "cache", ref)
    detect_changes(ref, res, config={"supervoxels": {"seed_resolution": 0.25}}, reference_cache=other)
    assert "supervoxels" in other.stored and "depths" in other.hits


def _ocm(*args, check=True):
    r = subprocess.run([PY, "-m", "pipeline.cli", "scene", *map(str, args)], capture_output=True, text=True,
                       timeout=600)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@needs_data
def test_scene_cli_history_tracks_and_promote(visits, tmp_path):
    folder, truth = visits
    scene = tmp_path / "scene"
    _ocm("init", scene, "--reference", folder / "reference.ply", "--label", "room-5")
    for k in (1, 2, 3):
        r = _ocm("revisit", scene, folder / f"visit{k}.ply")
        assert f"visit {k} (against visit 0" in r.stdout
        if k > 1:   # the reference's own work comes from the cache
            assert "reused: depths, scan, supervoxels, up, views" in r.stdout
    h = json.loads(_ocm("history", scene, "--json").stdout)
    assert [v["visit"] for v in h["visits"]] == [1, 2, 3]
    s1, s2, s3 = (v["summary"] for v in h["visits"])
    assert s1["moved"] == 1 and s1["removed"] == 0
    assert s2["moved"] == 1 and s2["removed"] == 1
    assert s3["moved"] == 1 and s3["removed"] == 0
    t1, t2 = np.array(truth["t1"]), np.array(truth["t2"])
    x = track_near(h["objects"], truth["x_reference"])
    assert x["moves"] == 2
    assert [s["event"] for s in x["states"]] == ["seen", "moved", "moved", "unchanged"]
    st = {s["visit"]: s for s in x["states"]}
    # where it stood at each visit: its reference points carried by the chained transforms
    assert near(st[1]["centroid"], carried(t1, truth["x_reference"]))
    assert near(st[2]["centroid"], carried(t2 @ t1, truth["x_reference"]))
    assert near(carried(st[2]["transform"], truth["x_reference"]), carried(t2 @ t1, truth["x_reference"]))
    y = track_near(h["objects"], truth["y_reference"])
    assert y["id"] != x["id"] and y["moves"] == 0
    assert [s["event"] for s in y["states"]] == ["seen", "unchanged", "removed", "added"]
    assert [s["present"] for s in y["states"]] == [True, True, False, True]
    text = _ocm("history", scene).stdout
    assert f"object {x['id']}: moved 2 time(s)" in text
    # visit 1 becomes the reference: the next revisit compares to it (X moved by t2 alone)
    _ocm("promote", scene, 1)
    r = _ocm("revisit", scene, folder / "visit3.ply")
    assert "visit 4 (against visit 1, reference)" in r.stdout
    res = json.loads((scene / "visits" / "4" / "result" / "result.json").read_text())
    moved = [o for o in res["objects"] if o["change"] == "moved"]
    assert len(moved) == 1
    c1 = carried(t1, truth["x_reference"])
    assert near(carried(moved[0]["transform"], c1), carried(t2, c1))
    assert not near(carried(moved[0]["transform"], truth["x_reference"]), carried(t2 @ t1, truth["x_reference"]),
                    0.05) or near(c1, truth["x_reference"], 0.05)


def test_scene_cli_bad_input_is_one_line_exit_2(tmp_path):
    r = _ocm("history", tmp_path / "nothing", check=False)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not a scene folder" in r.stderr
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.txt").write_text("x")
    r = _ocm("init", tmp_path / "busy", "--reference", tmp_path / "missing.ply", check=False)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    r = _ocm("init", tmp_path / "new", "--reference", tmp_path / "missing.ply", check=False)
    assert r.returncode == 2 and "file not found" in r.stderr and not (tmp_path / "new" / "scene.json").exists()
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair
    paths = write_pair(make_pair(3, SynthConfig(room_size=(3.0, 3.0), num_objects=1, num_moved=1, num_added=0,
                                                num_removed=0, holes=0, point_cloud=True, sample_spacing=0.05,
                                                num_views=4)), tmp_path / "pair")
    _ocm("init", tmp_path / "s", "--reference", paths["reference"])
    r = _ocm("revisit", tmp_path / "s", paths["rescan"], "--compare-to", "previous", check=False)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "needs an earlier visit" in r.stderr
    r = _ocm("promote", tmp_path / "s", "3", check=False)
    assert r.returncode == 2 and "no visit 3" in r.stderr
