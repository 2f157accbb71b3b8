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


# what a default run stores: every product but the reference's descriptors (by default each side
# is described near its own detections, which the rescan decides: pipeline/reference.py)
DEFAULT_PRODUCTS = ["alignment", "coverage", "depths", "geometry", "scan", "supervoxels", "thinned", "tree", "up",
                    "views"]


def _stages(ref, res, cache=None, config=None):
    """The stages of one run (pipeline.pipeline._Run), to compare at full precision. The
    alignment is off: Open3D's ICP is not reproducible to the last bit from run to run (two
    uncached runs of one pair differ by ~1e-16 in the rescan's pose; result.json's rounding hides
    it), while every other stage is, so that the cache's exactness can be tested bit for bit."""
    from pipeline.pipeline import _as_config, _Progress, _Run
    cfg = _as_config({**(config or {}), "alignment": {"mode": "off"}})
    run = _Run(ref, res, None, cfg, _Progress(None), None, cache)
    run.method("ours")
    return run


def _assert_same_stages(a, b):
    """Every stage two runs share is equal to the last bit: the reference in the working frame,
    the views, step 1 (all of InitialDetections, coverage included), the supervoxels, both
    sides' descriptors, step 2's transforms, step 3's labels."""
    from dataclasses import fields
    for name in ("points", "colors", "normals"):
        np.testing.assert_array_equal(getattr(a.ref, name), getattr(b.ref, name))
    assert a.ref.spacing == b.ref.spacing
    np.testing.assert_array_equal(a.to_work, b.to_work)
    assert len(a.cameras) == len(b.cameras)
    for ca, cb in zip(a.cameras, b.cameras):
        np.testing.assert_array_equal(ca.camera_to_world, cb.camera_to_world)
    for da, db in zip(a._cache["render"][0], b._cache["render"][0]):
        np.testing.assert_array_equal(da, db)
    ia, ib = a.initial(), b.initial()
    for f in fields(ia):
        va, vb = getattr(ia, f.name), getattr(ib, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb)
        else:
            assert va == vb, f.name
    for sa, sb in zip(a.supervoxels(), b.supervoxels()):
        np.testing.assert_array_equal(sa.labels, sb.labels)
        np.testing.assert_array_equal(sa.edges, sb.edges)
    for sa, sb in zip(a.descriptors(), b.descriptors()):
        np.testing.assert_array_equal(sa.points, sb.points)
        np.testing.assert_array_equal(sa.descriptors, sb.descriptors)
    assert a.described_points == b.described_points
    (ta, _), (tb, _) = a.registration(), b.registration()
    assert len(ta) == len(tb)
    for x, y in zip(ta, tb):
        np.testing.assert_array_equal(x.matrix, y.matrix)
    for la, lb in zip(a._cache["optimization:ours"], b._cache["optimization:ours"]):
        np.testing.assert_array_equal(la, lb)
    for ga, gb in zip(a.geometry(), b.geometry()):   # step 4's trees, normals and floor heights
        np.testing.assert_array_equal(ga.tree.data, gb.tree.data)
        np.testing.assert_array_equal(ga.tree.indices, gb.tree.indices)
        np.testing.assert_array_equal(ga.normals, gb.normals)
        np.testing.assert_array_equal(ga.floor_z, gb.floor_z)
    oa, ob = a._cache["objects:ours"], b._cache["objects:ours"]
    assert [(o.change, o.score) for o in oa] == [(o.change, o.score) for o in ob]
    for x, y in zip(oa, ob):
        for side in ("reference", "rescan"):
            if getattr(x, side) is not None:
                np.testing.assert_array_equal(getattr(x, side).points, getattr(y, side).points)
        if x.transform is not None:
            np.testing.assert_array_equal(x.transform, y.transform)


@needs_data
def test_cached_run_gives_the_uncached_result(visits, tmp_path):
    from pipeline import detect_changes
    from pipeline.reference import DEPENDS, ReferenceCache
    folder, _ = visits
    ref, res = folder / "reference.ply", folder / "visit1.ply"
    assert set(DEFAULT_PRODUCTS) == set(DEPENDS) - {"descriptors"}
    plain = detect_changes(ref, res).to_dict()
    cold = ReferenceCache.for_file(tmp_path / "cache", ref)
    first = detect_changes(ref, res, reference_cache=cold).to_dict()
    assert cold.hits == [] and sorted(cold.stored) == DEFAULT_PRODUCTS
    warm = ReferenceCache.for_file(tmp_path / "cache", ref)
    second = detect_changes(ref, res, reference_cache=warm).to_dict()
    assert sorted(warm.hits) == DEFAULT_PRODUCTS and warm.stored == []
    assert second["inputs"]["reference_cache"]["reused"] == DEFAULT_PRODUCTS
    # stage by stage, at full precision (result.json rounds): a cold and a warm run are an uncached one
    plain_stages = _stages(ref, res)
    _assert_same_stages(plain_stages, _stages(ref, res))   # the comparison can tell (the pipeline is exact)
    for _ in ("cold", "warm"):
        exact = ReferenceCache.for_file(tmp_path / "exact", ref)
        _assert_same_stages(plain_stages, _stages(ref, res, exact))
    assert sorted(exact.hits) == DEFAULT_PRODUCTS
    assert plain["objects"], "the visit's moved object is found"
    assert _comparable(first) == _comparable(plain)
    assert _comparable(second) == _comparable(plain)
    # a config that changes a product is a miss for that product only
    other = ReferenceCache.for_file(tmp_path / "cache", ref)
    detect_changes(ref, res, config={"supervoxels": {"seed_resolution": 0.25}}, reference_cache=other)
    assert "supervoxels" in other.stored and "depths" in other.hits


@needs_data
def test_reference_descriptors_cached_where_they_depend_on_the_reference_alone(visits, tmp_path):
    """With match_region 'scene' and FPFH the reference's side of the matching depends on the
    reference alone: two rescans give it bit for bit, and a scene caches it; by default (near
    each side's detections) it depends on the rescan, and is not cached."""
    from pipeline import detect_changes
    from pipeline.io import thin_points
    from pipeline.reference import ReferenceCache
    folder, _ = visits
    ref = folder / "reference.ply"
    scene = {"registration": {"match_region": "scene"}}
    one, three = _stages(ref, folder / "visit1.ply", config=scene), _stages(ref, folder / "visit3.ply", config=scene)
    a, b = one.descriptors()[0], three.descriptors()[0]
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    # the whole thinned reference, not its detections' region
    assert len(a.points) == len(thin_points(one.ref.points, one.ref.colors, one.cfg.descriptor.voxel_size)[0])
    res = folder / "visit1.ply"
    for k in ("cold", "warm"):
        cache = ReferenceCache.for_file(tmp_path / "cache", ref)
        _assert_same_stages(one, _stages(ref, res, cache, config=scene))
        assert "descriptors" in (cache.stored if k == "cold" else cache.hits)
    # through detect_changes, as a scene's revisit runs it (alignment off, as in _stages: matching the
    # whole scene, the ICP's last-bit noise alone moves step 2's transform by ~3 mm from run to run)
    exact = {**scene, "alignment": {"mode": "off"}}
    first = detect_changes(ref, res, config=exact, reference_cache=ReferenceCache.for_file(tmp_path / "e2e", ref))
    second = detect_changes(ref, res, config=exact, reference_cache=ReferenceCache.for_file(tmp_path / "e2e", ref))
    assert "descriptors" in second.inputs["reference_cache"]["reused"]
    assert _comparable(second.to_dict()) == _comparable(first.to_dict())
    # by default the reference's side is described near its own detections, which the rescan decides
    default = ReferenceCache.for_file(tmp_path / "default", ref)
    a = _stages(ref, folder / "visit1.ply", default).descriptors()[0]
    b = _stages(ref, folder / "visit3.ply").descriptors()[0]
    assert len(a.points) != len(b.points) or not np.array_equal(a.points, b.points)
    assert "descriptors" not in default.stored and "thinned" in default.stored


def test_cache_entries_round_trip_and_fail_soft(tmp_path):
    """An entry gives back what was stored (arrays equal, same dtype and shape, writable; a write
    changes the process's copy, not the file); a truncated or foreign file is a miss."""
    from pipeline.config import PipelineConfig
    from pipeline.reference import ReferenceCache
    rng = np.random.default_rng(0)
    value = (np.eye(4), [rng.random((240, 320)).astype(np.float32), np.full((3, 5), np.inf, np.float32)],
             {"n": 3, "f": 0.125, "ints": np.arange(7, dtype=np.int64), "empty": np.zeros((0, 3))},
             np.asfortranarray(rng.random((4, 6))), rng.random((10, 3))[::2])
    cfg = PipelineConfig()
    cache = ReferenceCache(tmp_path / "c", "digest")
    cache.put("depths", cfg, value)
    got = ReferenceCache(tmp_path / "c", "digest").get("depths", cfg)
    flat_a = [value[0], *value[1], value[2]["ints"], value[2]["empty"], value[3], value[4]]
    flat_b = [got[0], *got[1], got[2]["ints"], got[2]["empty"], got[3], got[4]]
    for x, y in zip(flat_a, flat_b):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    assert got[2]["n"] == 3 and got[2]["f"] == 0.125
    got[1][0][0, 0] = -1.0   # writable, copy-on-write
    again = ReferenceCache(tmp_path / "c", "digest").get("depths", cfg)
    assert again[1][0][0, 0] == value[1][0][0, 0]
    (path,) = (tmp_path / "c").glob("depths-*.pkl")
    data = path.read_bytes()
    for broken in (data[: len(data) // 2], b"", b"not an entry at all" * 10):
        path.write_bytes(broken)
        fresh = ReferenceCache(tmp_path / "c", "digest")
        assert fresh.get("depths", cfg) is None and fresh.hits == []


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
            assert "reused: alignment, coverage, depths, geometry, scan, supervoxels, thinned, tree, up, views" in r.stdout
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
