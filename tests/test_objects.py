"""Tests of pipeline/objects.py (step 4) on hand-made point sets, and of the
symmetry-aware transform error of pipeline/evaluation/metrics.py."""

from __future__ import annotations

import numpy as np

from pipeline.io import transform_points
import pytest
from scipy.spatial import cKDTree

from pipeline.evaluation.metrics import rotation_error_deg, self_symmetries, transform_error
from pipeline.objects import extract_objects, rotation_angle, voxel_components

BOX = (0.5, 0.3, 0.4)
CENTRE = np.array([1.0, 1.0, 0.2])           # standing on the floor z = 0


def _yaw(deg, about):
    a = np.radians(deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = np.asarray(about) - m[:3, :3] @ np.asarray(about)
    return m


def _apply(m, p):
    return transform_points(m, p)


def _box_points(size, centre, spacing, rng, bottom=False):
    """Uniform random points on the faces of an axis-aligned box (no bottom face by default)."""
    half = np.asarray(size) / 2
    out = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        area = size[a] * size[b]
        for sign in (-1, 1):
            if axis == 2 and sign == -1 and not bottom:
                continue
            n = int(area / spacing ** 2)
            p = np.zeros((n, 3))
            p[:, a] = rng.uniform(-half[a], half[a], n)
            p[:, b] = rng.uniform(-half[b], half[b], n)
            p[:, axis] = sign * half[axis]
            out.append(p)
    return np.concatenate(out) + np.asarray(centre)


def _floor(spacing=0.03, size=3.0):
    g = np.arange(0, size, spacing)
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def _errors(pred, truth, pts):
    c = pts.mean(axis=0)
    te = float(np.linalg.norm(_apply(pred, c[None]) - _apply(truth, c[None])))
    return te, rotation_error_deg(pred[:3, :3], truth[:3, :3])


# --------------------------------------------------------------------------- components


def test_voxel_components_gap_5cm_joins_30cm_splits():
    rng = np.random.default_rng(0)
    a = rng.uniform([0, 0, 0], [0.2, 0.2, 0.2], size=(300, 3))
    near = a + [0.25, 0, 0]            # 5 cm gap to a: always within one 10 cm voxel step
    far = a + [0.5, 0, 0]              # 30 cm gap: at least two voxels apart
    comp = voxel_components(np.concatenate([a, near]), 0.1)
    assert len(np.unique(comp)) == 1
    comp = voxel_components(np.concatenate([a, far]), 0.1)
    assert len(np.unique(comp)) == 2
    assert len(np.unique(comp[:300])) == 1 and len(np.unique(comp[300:])) == 1 and comp[0] != comp[300]
    # diagonal neighbours are connected (26-connectivity)
    diag = np.array([[0.05, 0.05, 0.05], [0.15, 0.15, 0.15]])
    assert len(np.unique(voxel_components(diag, 0.1))) == 1
    assert voxel_components(np.zeros((0, 3)), 0.1).shape == (0,)


def test_voxel_components_negative_coordinates():
    pts = np.array([[-1.05, 0, 0], [-0.95, 0, 0], [-0.6, 0, 0], [0.4, 0, 0]])
    comp = voxel_components(pts, 0.1)
    assert comp[0] == comp[1] and len({comp[1], comp[2], comp[3]}) == 3


# --------------------------------------------------------------------------- extract_objects


@pytest.fixture(scope="module")
def moved_scene():
    rng = np.random.default_rng(1)
    floor = _floor(0.04)
    box_a = _box_points(BOX, CENTRE, 0.02, rng)
    t = _yaw(25.0, CENTRE)
    t[:3, 3] += [0.9, 0.5, 0.0]
    box_b = _apply(t, _box_points(BOX, CENTRE, 0.02, rng))       # an independent sample, moved
    ref = np.concatenate([floor, box_a])
    res = np.concatenate([floor + rng.normal(0, 0.001, floor.shape), box_b])
    ref_changed = np.r_[np.zeros(len(floor), bool), np.ones(len(box_a), bool)]
    res_changed = np.r_[np.zeros(len(floor), bool), np.ones(len(box_b), bool)]
    return ref, ref_changed, res, res_changed, t, box_a


@pytest.mark.parametrize("given", [True, False], ids=["with-transform", "yaw-sweep"])
def test_moved_box_is_one_moved_object_with_its_transform(moved_scene, given):
    ref, ref_changed, res, res_changed, t, box_a = moved_scene
    objs = extract_objects(ref, None, ref_changed, res, None, res_changed, [t] if given else [])
    assert len(objs) == 1
    o = objs[0]
    assert o.change == "moved"
    assert o.transform is not None and o.transform.shape == (4, 4)
    te, re = _errors(o.transform, t, box_a)
    assert te < 0.01 and re < 1.0
    assert o.reference is not None and o.rescan is not None
    assert len(o.reference.index) > 0.9 * ref_changed.sum() and len(o.rescan.index) > 0.9 * res_changed.sum()
    assert ref_changed[o.reference.index].all() and res_changed[o.rescan.index].all()
    assert 0.6 <= o.score <= 1.0
    assert o.id == 0


@pytest.mark.parametrize("touch_in", ["rescan", "reference"])
def test_three_boxes_apart_on_one_side_touching_on_the_other_are_three_moved_objects(touch_in):
    """Three boxes far apart in one scan stand side by side (5 mm gaps) in the other: one
    component there, split by which box's transform explains each point."""
    rng = np.random.default_rng(3)
    floor = _floor(0.04, size=5.0)
    size = (0.4, 0.3, 0.4)
    apart = [np.array([0.6, 0.6, 0.2]), np.array([4.2, 0.8, 0.2]), np.array([2.5, 4.3, 0.2])]
    touching = [np.array([2.0 + 0.405 * k, 2.2, 0.2]) for k in range(3)]
    moves, src, dst = [], [], []
    for k, (a, b) in enumerate(zip(apart, touching)):
        m = _yaw(0.0, a)
        m[:3, 3] += b - a                       # a pure translation: touching boxes stay axis-aligned
        moves.append(m)
        src.append(_box_points(size, a, 0.02, rng))
        dst.append(_apply(m, _box_points(size, a, 0.02, rng)))
    ref = np.concatenate([floor, *src])
    res = np.concatenate([floor, *dst])
    flags = np.r_[np.zeros(len(floor), bool), np.ones(len(ref) - len(floor), bool)]
    if touch_in == "reference":                 # the same scene the other way round
        ref, res = res, ref
        moves = [np.linalg.inv(m) for m in moves]
        src, dst = dst, src
    assert len(np.unique(voxel_components((res if touch_in == "rescan" else ref)[flags], 0.1))) == 1
    objs = extract_objects(ref, None, flags, res, None, flags.copy(), moves)
    assert sorted(o.change for o in objs) == ["moved"] * 3, [o.change for o in objs]
    for o in objs:      # each object is one box on both sides, with that box's motion
        k = int(np.argmin([np.linalg.norm(o.reference.points.mean(axis=0) - p.mean(axis=0)) for p in src]))
        assert np.linalg.norm(o.rescan.points.mean(axis=0) - dst[k].mean(axis=0)) < 0.03
        te, _ = _errors(o.transform, moves[k], src[k])
        assert te < 0.01
        assert abs(len(o.rescan.index) - len(dst[k])) < 0.05 * len(dst[k])


@pytest.mark.parametrize("grow", [True, False])
def test_small_move_is_the_whole_box_with_its_small_transform(grow):
    """A box moved 6 cm: only two slabs differ (the place it left, the place it took). The
    motion is fitted against both scans around it (not slab onto slab, which a half turn of
    the symmetric box also explains) and the object grows to the whole box (not the floor)."""
    from pipeline.config import ObjectsConfig
    rng = np.random.default_rng(5)
    floor = _floor(0.02)
    t = np.eye(4)
    t[:3, 3] = [0.06, 0.0, 0.0]
    box_a = _box_points(BOX, CENTRE, 0.01, rng)
    box_b = _apply(t, _box_points(BOX, CENTRE, 0.01, rng))
    ref, res = np.concatenate([floor, box_a]), np.concatenate([floor, box_b])
    # step 3's output after a small move: what the other scan does not explain without motion
    ref_changed = cKDTree(res).query(ref)[0] > 0.02
    res_changed = cKDTree(ref).query(res)[0] > 0.02
    assert ref_changed.sum() < 0.4 * len(box_a)
    cfg = ObjectsConfig(grow_moved=grow)
    objs = extract_objects(ref, None, ref_changed, res, None, res_changed, [t], cfg)
    moved = [o for o in objs if o.change == "moved"]
    box_ref = np.arange(len(floor), len(ref))
    if not grow:    # the front and the back part, each a slab
        assert moved and all(np.isin(box_ref, o.reference.index).mean() < 0.4 for o in moved)
        return
    assert len(moved) == 1, [o.change for o in objs]
    o = moved[0]
    te, re = _errors(o.transform, t, box_a)
    assert te < 0.01 and re < 1.0
    assert np.isin(box_ref, o.reference.index).mean() > 0.8
    assert np.isin(np.arange(len(floor), len(res)), o.rescan.index).mean() > 0.8
    assert (o.reference.index >= len(floor)).all() and (o.rescan.index >= len(floor)).all()   # no floor


def test_removed_and_added_boxes(moved_scene):
    ref, ref_changed, res, res_changed, t, box_a = moved_scene
    n_floor = int((~ref_changed).sum())
    floor = ref[:n_floor]
    # removed: the box is in the reference only. A capture never sees the floor under a box: that
    # the rescan shows it is what a removal reveals (min_revealed_cells); a complete model (here the
    # fixture's floor, whole under the box) holds it already and passes too
    hidden = np.all(np.abs(floor[:, :2] - np.asarray(CENTRE)[:2]) < np.asarray(BOX)[:2] / 2, axis=1)
    assert hidden.sum() > 50
    seen = np.concatenate([floor[~hidden], ref[n_floor:]])
    seen_changed = np.r_[np.zeros(int((~hidden).sum()), bool), ref_changed[n_floor:]]
    assert [o.change for o in extract_objects(seen, None, seen_changed, floor, None, np.zeros(n_floor, bool), [])] \
        == ["removed"]
    objs = extract_objects(ref, None, ref_changed, floor, None, np.zeros(n_floor, bool), [])
    assert [o.change for o in objs] == ["removed"]
    assert objs[0].rescan is None and objs[0].transform is None
    # all of the box but its lowest few centimetres, which the rescan's floor explains (the
    # floor: drop_support; what is still there: trim_one_sided)
    assert len(objs[0].reference.index) >= 0.9 * ref_changed.sum()
    assert objs[0].score > 0.9                      # the rescan has nothing where it stood
    # added: the box is in the rescan only
    objs = extract_objects(floor, None, np.zeros(n_floor, bool), res, None, res_changed, [])
    assert [o.change for o in objs] == ["added"]
    assert objs[0].reference is None and objs[0].transform is None
    assert len(objs[0].rescan.index) >= 0.9 * res_changed.sum()


def test_flat_patch_is_dropped():
    # a hole in the rescan's floor: the reference's floor patch is "changed" but flat
    ref = _floor()
    hole = (np.abs(ref[:, 0] - 1.5) < 0.3) & (np.abs(ref[:, 1] - 1.5) < 0.3)
    res = ref[~hole]
    assert hole.sum() > 300
    objs = extract_objects(ref, None, hole, res, None, np.zeros(len(res), bool), [])
    assert objs == []


def test_tiny_clusters_are_dropped_and_real_objects_kept():
    rng = np.random.default_rng(2)
    floor = _floor()
    box = _box_points(BOX, CENTRE, 0.015, rng)
    speck = rng.uniform(-0.01, 0.01, size=(10, 3)) + [2.5, 2.5, 0.5]      # 10 points, 2 cm
    seen = floor[~np.all(np.abs(floor[:, :2] - CENTRE[:2]) < np.asarray(BOX)[:2] / 2, axis=1)]   # not under the box
    ref = np.concatenate([seen, box, speck])
    changed = np.r_[np.zeros(len(seen), bool), np.ones(len(box) + len(speck), bool)]
    objs = extract_objects(ref, None, changed, floor, None, np.zeros(len(floor), bool), [])
    assert len(objs) == 1 and objs[0].change == "removed"
    assert not np.isin(np.arange(len(seen) + len(box), len(ref)), objs[0].reference.index).any()
    # the speck alone gives nothing
    only = np.zeros(len(ref), bool)
    only[-10:] = True
    assert extract_objects(ref, None, only, floor, None, np.zeros(len(floor), bool), []) == []


def test_nothing_changed_gives_no_objects():
    floor = _floor()
    none = np.zeros(len(floor), bool)
    assert extract_objects(floor, None, none, floor, None, none, []) == []


def test_rotation_angle():
    assert rotation_angle(np.eye(4)) == pytest.approx(0.0)
    assert rotation_angle(_yaw(37.0, (1, 2, 3))) == pytest.approx(37.0)


# --------------------------------------------------------------------------- metrics


def test_transform_error_is_symmetry_aware():
    rng = np.random.default_rng(3)
    centre = np.array([1.0, 2.0, 0.15])
    square = _box_points((0.4, 0.4, 0.3), centre, 0.01, rng)           # 90-degree symmetric
    move = np.eye(4)
    move[:3, 3] = [0.5, -0.3, 0.0]
    for deg in (180.0, 90.0):
        truth = move @ _yaw(deg, square.mean(axis=0))
        te, re = transform_error(move, truth, square)
        assert te < 1e-6 and re < 1e-6
    assert len(self_symmetries(square)) == 4
    # not symmetric: a box with a post at one corner; a half turn is then a real error
    post = _box_points((0.05, 0.05, 0.5), centre + [0.3, 0.15, 0.1], 0.01, rng)
    asym = np.concatenate([_box_points((0.6, 0.3, 0.3), centre, 0.01, rng), post])
    assert len(self_symmetries(asym)) == 1
    truth = move @ _yaw(180.0, asym.mean(axis=0))
    te, re = transform_error(move, truth, asym)
    assert re == pytest.approx(180.0, abs=1e-6)
    # and a plain error is measured as it is
    pred = move.copy()
    pred[:3, 3] += [0.03, 0.0, 0.04]
    te, re = transform_error(pred, move, asym)
    assert te == pytest.approx(0.05) and re == pytest.approx(0.0, abs=1e-6)
