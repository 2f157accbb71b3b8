"""Tests of the synthetic scan-pair generator (pipeline/evaluation/synth.py)."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.evaluation.synth import FLOOR_LABEL, WALL_LABELS, SynthConfig, make_pair, write_pair

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def pairs():
    return {s: make_pair(s) for s in SEEDS}


@pytest.fixture(scope="module")
def written(pairs, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth0")
    return out, write_pair(pairs[0], out)


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _all_files(root):
    return {p.relative_to(root).as_posix(): _digest(p) for p in sorted(root.rglob("*")) if p.is_file()}


def _sides(obj):
    return [s for s, p in (("reference", obj.reference_pose), ("rescan", obj.rescan_pose)) if p is not None]


# ------------------------------------------------------------------ determinism


def test_same_seed_same_files_different_seed_differs(pairs, written, tmp_path):
    out0, _ = written
    again = make_pair(0)
    a, b = pairs[0], again
    for sa, sb in ((a.reference, b.reference), (a.rescan, b.rescan)):
        np.testing.assert_array_equal(sa.points, sb.points)
        np.testing.assert_array_equal(sa.colors, sb.colors)
        np.testing.assert_array_equal(sa.triangles, sb.triangles)
    for ga, gb in zip(a.objects, b.objects):
        for pa, pb in ((ga.reference_points, gb.reference_points), (ga.rescan_points, gb.rescan_points)):
            assert (pa is None) == (pb is None)
            if pa is not None:
                np.testing.assert_array_equal(pa, pb)
    write_pair(again, tmp_path / "again")
    assert _all_files(out0) == _all_files(tmp_path / "again")

    other = pairs[1]
    assert other.reference.points.shape != a.reference.points.shape or not np.array_equal(
        other.reference.points, a.reference.points)
    write_pair(other, tmp_path / "other")
    d0, d1 = _all_files(out0), _all_files(tmp_path / "other")
    assert d0["reference.ply"] != d1["reference.ply"]
    assert d0["ground_truth/result.json"] != d1["ground_truth/result.json"]


# ------------------------------------------------------------------ ground truth


@pytest.mark.parametrize("seed", SEEDS)
def test_counts_match_config(pairs, seed):
    pair = pairs[seed]
    cfg = pair.config
    changes = [o.change for o in pair.objects]
    assert changes.count("moved") == cfg.num_moved
    assert changes.count("added") == cfg.num_added
    assert changes.count("removed") == cfg.num_removed
    assert [o.id for o in pair.objects] == list(range(len(pair.objects)))
    in_ref = {o.index for o in pair.scene_objects if o.reference_pose is not None}
    in_res = {o.index for o in pair.scene_objects if o.rescan_pose is not None}
    assert len(in_ref) == cfg.num_objects
    assert len(in_res) == cfg.num_objects - cfg.num_removed + cfg.num_added
    # the scans hold exactly these objects (labels >= 0), plus floor and four walls
    room = {FLOOR_LABEL, *WALL_LABELS}
    assert set(np.unique(pair.reference.labels).tolist()) == in_ref | room
    assert set(np.unique(pair.rescan.labels).tolist()) == in_res | room
    for g in pair.objects:
        assert (g.reference_points is None) == (g.change == "added")
        assert (g.rescan_points is None) == (g.change == "removed")
        assert (g.transform is None) == (g.change != "moved")
    # distinct colours per object
    cols = {tuple(np.round(o.color, 4)) for o in pair.scene_objects}
    assert len(cols) == len(pair.scene_objects)


@pytest.mark.parametrize("seed", SEEDS)
def test_gt_transform_maps_reference_points_onto_rescan_points(pairs, seed):
    pair = pairs[seed]
    cfg = pair.config
    moved = [g for g in pair.objects if g.change == "moved"]
    assert moved
    for g in moved:
        T = g.transform
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        assert np.linalg.det(R) == pytest.approx(1.0)
        mapped = g.reference_points @ R.T + T[:3, 3]
        d_fwd = cKDTree(g.rescan_points).query(mapped)[0].mean()
        d_bwd = cKDTree(mapped).query(g.rescan_points)[0].mean()
        assert d_fwd < 0.01 and d_bwd < 0.01, (d_fwd, d_bwd)
        # without the transform the points do not match: the move is real
        assert cKDTree(g.rescan_points).query(g.reference_points)[0].mean() > 0.05
        # yaw within range, and the object's footprint centre moved by a length in move_range
        yaw = math.degrees(math.atan2(R[1, 0], R[0, 0]))
        lo, hi = cfg.yaw_range_deg
        assert lo - 1e-6 <= yaw <= hi + 1e-6
        obj = pair.scene_objects[g.scene_index]
        c_ref, c_res = obj.footprint("reference").mean(0), obj.footprint("rescan").mean(0)
        length = np.linalg.norm(c_res - c_ref)
        assert cfg.move_range[0] - 1e-6 <= length <= cfg.move_range[1] + 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_no_two_objects_overlap_and_all_inside_room(pairs, seed):
    pair = pairs[seed]
    W, D, H = pair.room_size
    for side in ("reference", "rescan"):
        xy = {}
        for o in pair.scene_objects:
            m = o.mesh_arrays(side)
            if m is None:
                continue
            V = m[0]
            # inside the room, on the floor, away from the walls by >= 0.1 m
            assert V[:, 2].min() == pytest.approx(0.0, abs=1e-9)
            assert V[:, 2].max() < H
            assert V[:, 0].min() >= 0.1 - 1e-9 and V[:, 0].max() <= W - 0.1 + 1e-9
            assert V[:, 1].min() >= 0.1 - 1e-9 and V[:, 1].max() <= D - 0.1 + 1e-9
            xy[o.index] = cKDTree(V[:, :2])
        keys = sorted(xy)
        for i, a in enumerate(keys):
            for b in keys[i + 1:]:
                d = xy[a].sparse_distance_matrix(xy[b], 0.099)
                assert d.nnz == 0, f"objects {a} and {b} closer than 0.1 m in the {side}"
    for g in pair.objects:
        for pts in (g.reference_points, g.rescan_points):
            if pts is not None:
                assert (pts >= [0, 0, -1e-9]).all() and (pts <= [W, D, H]).all()
    for scan in (pair.reference, pair.rescan):   # no misalignment by default
        assert (scan.points >= [-0.05, -0.05, -0.05]).all() and (scan.points <= [W + 0.05, D + 0.05, H + 0.05]).all()


def test_result_json_schema(written, pairs):
    out, paths = written
    pair = pairs[0]
    gt = json.loads(paths["ground_truth"].read_text())
    assert paths["ground_truth"] == out / "ground_truth" / "result.json"
    assert gt["schema_version"] == 1 and gt["method"] == "ground_truth" and gt["frame"] == "reference"
    assert {"objects", "transforms", "timings_s", "config", "inputs", "misalignment"} <= set(gt)
    assert gt["config"]["seed"] == 0 and gt["config"]["num_moved"] == pair.config.num_moved
    SynthConfig(**{k: v for k, v in gt["config"].items() if k != "seed"})  # round-trips
    assert len(gt["transforms"]) == pair.config.num_moved
    from plyfile import PlyData

    for o in gt["objects"]:
        assert o["change"] in ("moved", "added", "removed") and o["score"] == 1.0
        assert isinstance(o["category"], str)
        assert (o["transform"] is None) == (o["change"] != "moved")
        assert (o["reference"] is None) == (o["change"] == "added")
        assert (o["rescan"] is None) == (o["change"] == "removed")
        for side in ("reference", "rescan"):
            info = o[side]
            if info is None:
                continue
            assert info["points"] == f"objects/{o['id']}_{side}.ply"
            ply = PlyData.read(str(out / "ground_truth" / info["points"]))
            v = ply["vertex"].data
            assert ply.byte_order == "<" and not ply.text
            assert len(v) == info["num_points"]
            assert v.dtype["x"] == np.dtype("<f4") and v.dtype["red"] == np.dtype("u1")
            P = np.stack([v["x"], v["y"], v["z"]], 1).astype(float)
            np.testing.assert_allclose(P.mean(0), info["centroid"], atol=1e-4)
            np.testing.assert_allclose(P.min(0), info["bbox_min"], atol=1e-4)
            np.testing.assert_allclose(P.max(0), info["bbox_max"], atol=1e-4)
    moved_T = [o["transform"] for o in gt["objects"] if o["change"] == "moved"]
    assert moved_T == [t["matrix"] for t in gt["transforms"]]


def test_written_meshes_read_back(written, pairs):
    import open3d as o3d

    out, paths = written
    pair = pairs[0]
    m = o3d.io.read_triangle_mesh(str(paths["reference"]))
    assert len(m.triangles) == len(pair.reference.triangles) > 0
    assert m.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(m.vertices), pair.reference.points, atol=1e-5)
    assert paths["reference"].read_bytes()[:40].find(b"binary_little_endian") > 0
    # sane density: edges of at most ~5.7 cm (4 cm grid diagonal + noise), < 300k triangles
    V, F = pair.reference.points, pair.reference.triangles
    edges = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    assert np.percentile(edges, 99) < 0.065
    assert len(F) < 300_000


def test_noise_and_holes_are_applied():
    cfg0 = SynthConfig(noise_std=0.0, holes=0)
    clean = make_pair(3, cfg0)
    noisy = make_pair(3, SynthConfig(holes=0))
    holed = make_pair(3, SynthConfig(noise_std=0.0))
    # same layout; noise moves vertices by about noise_std per axis
    assert np.array_equal(clean.reference.triangles, noisy.reference.triangles)
    dev = noisy.reference.points - clean.reference.points
    assert dev.std() == pytest.approx(0.003, rel=0.1)
    # independent noise per scan: static floor vertices differ between the scans
    assert not np.array_equal(noisy.reference.points[:100], noisy.rescan.points[:100])
    # holes remove floor/wall triangles only, and the two scans get different holes
    n_clean = len(clean.reference.triangles)
    assert len(holed.reference.triangles) < n_clean
    for scan, full in ((holed.reference, clean.reference), (holed.rescan, clean.rescan)):
        labels_full = np.bincount(full.labels[full.triangles[:, 0]] + 10)
        labels_holed = np.bincount(scan.labels[scan.triangles[:, 0]] + 10, minlength=len(labels_full))
        obj = slice(10, None)
        np.testing.assert_array_equal(labels_full[obj], labels_holed[obj])
        assert labels_holed[:10].sum() < labels_full[:10].sum()


def test_misalignment_applies_to_whole_rescan():
    base = make_pair(4)
    mis = make_pair(4, SynthConfig(misalignment_m=0.05, misalignment_deg=2.0))
    M = mis.misalignment
    R = M[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    angle = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(2.0, abs=1e-6)
    np.testing.assert_array_equal(mis.reference.points, base.reference.points)
    np.testing.assert_allclose(mis.rescan.points, base.rescan.points @ R.T + M[:3, 3], atol=1e-9)
    # the ground truth stays in the reference frame
    for a, b in zip(base.objects, mis.objects):
        if a.transform is not None:
            np.testing.assert_allclose(a.transform, b.transform)
    assert np.array_equal(base.misalignment, np.eye(4))


# ------------------------------------------------------------------ poses


def test_poses_json_format(written, pairs):
    _, paths = written
    pair = pairs[0]
    W, D, _ = pair.room_size
    d = json.loads(paths["poses"].read_text())
    assert set(d) == {"intrinsics", "convention", "frames"}
    assert d["intrinsics"] == {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
    assert d["convention"] == "opencv"
    assert len(d["frames"]) == pair.config.num_views
    yaws = []
    for f in d["frames"]:
        assert set(f) == {"camera_to_world"}
        T = np.array(f["camera_to_world"], float)
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        R, t = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert 0 < t[0] < W and 0 < t[1] < D and 1.2 <= t[2] <= 1.7
        fwd, down = R[:, 2], R[:, 1]
        pitch = math.degrees(math.asin(-fwd[2]))
        assert 20 - 1e-6 <= pitch <= 40 + 1e-6
        assert down[2] < 0 and abs(R[2, 0]) < 1e-9   # y points down-ish, x stays horizontal (no roll)
        yaws.append(math.atan2(fwd[1], fwd[0]))
    hist = np.histogram(np.mod(yaws, 2 * math.pi), bins=12, range=(0, 2 * math.pi))[0]
    assert (hist > 0).all(), "yaw does not sweep 360 degrees"
    for T, f in zip(pair.poses, d["frames"]):
        np.testing.assert_allclose(T, f["camera_to_world"])


def _hits_per_pose(pair, side, scale=0.125):
    """{label: array of hit pixel counts per pose} raycasting the clean scene of ``side``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    gid_to_label = {}
    for label, mesh in pair.clean_meshes(side).items():
        gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        gid_to_label[gid] = label
    K = pair.intrinsics
    w, h = int(K["width"] * scale), int(K["height"] * scale)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u / scale - 0.5 - K["cx"]) / K["fx"], (v / scale - 0.5 - K["cy"]) / K["fy"],
                      np.ones_like(u)], -1).reshape(-1, 3)
    rays = []
    for T in pair.poses:
        d = d_cam @ T[:3, :3].T
        rays.append(np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], 1))
    rays = np.concatenate(rays).astype(np.float32)
    gid = scene.cast_rays(o3d.core.Tensor(rays))["geometry_ids"].numpy().reshape(len(pair.poses), -1)
    out = {}
    for g, label in gid_to_label.items():
        out[label] = (gid == g).sum(1)
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_poses_see_every_object_and_the_room(pairs, seed):
    pair = pairs[seed]
    hits = {s: _hits_per_pose(pair, s) for s in ("reference", "rescan")}
    for side in ("reference", "rescan"):
        for label in (FLOOR_LABEL, *WALL_LABELS):
            assert hits[side][label].max() > 100, (side, label)
        for o in pair.scene_objects:
            if side in _sides(o):
                assert hits[side][o.index].max() >= 20, (side, o.index, o.category)
    for g in pair.objects:   # every GT object, on each side it exists, is seen by some pose
        for side, pts in (("reference", g.reference_points), ("rescan", g.rescan_points)):
            if pts is not None:
                assert (hits[side][g.scene_index] > 0).any()


# ------------------------------------------------------------------ point clouds


def test_point_cloud_mode_writes_ply_without_faces(tmp_path):
    from plyfile import PlyData

    cfg = SynthConfig(point_cloud=True, sample_spacing=0.03, num_objects=4, num_views=10)
    pair = make_pair(7, cfg)
    assert pair.reference.triangles is None and pair.reference.kind == "points"
    paths = write_pair(pair, tmp_path)
    for key, scan in (("reference", pair.reference), ("rescan", pair.rescan)):
        ply = PlyData.read(str(paths[key]))
        assert [e.name for e in ply.elements] == ["vertex"]
        v = ply["vertex"].data
        assert v.dtype.names == ("x", "y", "z", "red", "green", "blue")
        assert all(v.dtype[n] == np.dtype("<f4") for n in "xyz")
        assert all(v.dtype[n] == np.dtype("u1") for n in ("red", "green", "blue"))
        assert len(v) == len(scan.points)
        np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), scan.points, atol=1e-5)
    # about one point per spacing^2 of surface: room ~ 20 + 46.8 m^2 less holes, plus furniture
    W, D, H = pair.room_size
    room_area = W * D + 2 * (W + D) * H
    n = len(pair.reference.points)
    assert room_area / 0.03 ** 2 * 0.9 < n < (room_area + 15) / 0.03 ** 2
    assert len(json.loads(paths["poses"].read_text())["frames"]) == 10


def test_config_validation():
    with pytest.raises(ValueError):
        SynthConfig(bogus=1)
    with pytest.raises(ValueError):
        SynthConfig(num_objects=2, num_moved=2, num_removed=1)


# --------------------------------------------------------------------------- benchmark scenarios


def _moved_centre_shift(o):
    """Footprint-centre displacement (m) and yaw (deg) of a moved scene object."""
    from pipeline.evaluation.synth import _rect
    c0 = _rect(o.reference_pose, *o.footprint_local())[0]
    c1 = _rect(o.rescan_pose, *o.footprint_local())[0]
    m = o.rescan_pose @ np.linalg.inv(o.reference_pose)
    return float(np.linalg.norm(c1 - c0)), float(np.degrees(abs(np.arctan2(m[1, 0], m[0, 0]))))


def test_rotation_in_place_and_slide():
    p = make_pair(3, SynthConfig(motion="in_place", yaw_range_deg=(30, 90)))
    for o in p.scene_objects:
        if o.change == "moved":
            shift, yaw = _moved_centre_shift(o)
            assert shift < 1e-9 and 30 - 1e-6 <= yaw <= 90 + 1e-6
    p = make_pair(3, SynthConfig(motion="slide", move_range=(0.2, 0.4)))
    for o in p.scene_objects:
        if o.change == "moved":
            shift, yaw = _moved_centre_shift(o)
            assert 0.2 - 1e-9 <= shift <= 0.4 + 1e-9 and yaw < 1e-6
            lo, hi = o.footprint_local()
            axis = o.reference_pose[:2, int(np.argmax(np.asarray(hi) - np.asarray(lo)))]
            d = o.rescan_pose[:2, 3] - o.reference_pose[:2, 3]
            assert abs(abs(d @ axis) - np.linalg.norm(d)) < 1e-9     # along its own longer axis
    with pytest.raises(ValueError):
        SynthConfig(motion="in_place", yaw_range_deg=(0, 0))


def test_small_moves():
    p = make_pair(4, SynthConfig(move_range=(0.05, 0.10), yaw_range_deg=(-5, 5)))
    for o in p.scene_objects:
        if o.change == "moved":
            m = o.rescan_pose @ np.linalg.inv(o.reference_pose)
            shift = np.linalg.norm(o.rescan_pose[:2, 3] - m[:2, :2] @ o.reference_pose[:2, 3] - m[:2, 3])
            assert shift < 1e-9


def test_touching_moved_objects():
    from pipeline.evaluation.synth import _rect, _separated
    p = make_pair(2, SynthConfig(num_moved=3, touching=True))
    moved = [o for o in p.scene_objects if o.change == "moved"]
    assert len(moved) == 3
    rects = [_rect(o.rescan_pose, *o.footprint_local()) for o in moved]
    for i, r in enumerate(rects):   # every moved object touches another (within 1 cm), none overlaps
        others = [q for j, q in enumerate(rects) if j != i]
        assert any(not _separated(r, q, 0.01) for q in others)
        assert all(_separated(r, q, 0.0) for q in others)


def test_deformed_curtain_is_a_changed_object():
    p = make_pair(0, SynthConfig(num_deformed=1))
    ch = [o for o in p.objects if o.change == "changed"]
    assert len(ch) == 1 and ch[0].category == "curtain" and ch[0].transform is None
    a, b = ch[0].reference_points, ch[0].rescan_points
    assert np.ptp(b[:, 0]) < 0.5 * np.ptp(a[:, 0])    # drawn aside: narrower
    assert np.ptp(b[:, 1]) > np.ptp(a[:, 1]) + 0.1    # deeper folds
    gt = p.ground_truth_dict()
    assert [o["change"] for o in gt["objects"]].count("changed") == 1


def test_partial_rescan_covers_part_of_the_room_and_changes_lie_inside():
    cfg = SynthConfig(rescan_coverage=0.6)
    p = make_pair(0, cfg)
    x_max = 0.6 * cfg.room_size[0]
    assert p.rescan.points[:, 0].max() <= x_max + 0.05
    assert p.reference.points[:, 0].max() > cfg.room_size[0] - 0.05
    for o in p.objects:
        for pts in (o.reference_points, o.rescan_points):
            if pts is not None:
                assert pts[:, 0].max() <= x_max


def test_no_change_pair():
    p = make_pair(0, SynthConfig(num_moved=0, num_added=0, num_removed=0))
    assert p.objects == [] and p.ground_truth_dict()["objects"] == []
