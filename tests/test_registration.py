"""Tests of pipeline/registration.py: Kabsch, RANSAC, iterative RANSAC, mutual matching,
static filter, and the end-to-end step 2."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.config import RegistrationConfig
from pipeline.registration import (dominant_transforms, iterative_ransac, kabsch, match_descriptors, plausible_motions,
                                   ransac_rigid, static_filter)


def _rigid(rng, angle_deg=None, shift=1.0):
    r = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix() if angle_deg is None else \
        Rotation.from_rotvec(np.radians(angle_deg) * _unit(rng.normal(size=3))).as_matrix()
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = rng.uniform(-shift, shift, 3)
    return m


def _unit(v):
    return v / np.linalg.norm(v)


def _apply(m, p):
    return p @ m[:3, :3].T + m[:3, 3]


def _errors(a, b):
    rot = np.degrees(Rotation.from_matrix(a[:3, :3] @ b[:3, :3].T).magnitude())
    return float(rot), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


# --------------------------------------------------------------------------- kabsch


def test_kabsch_exact_on_noise_free_data():
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = _rigid(rng, shift=5.0)
        src = rng.uniform(-2, 2, size=(int(rng.integers(3, 200)), 3))
        t = kabsch(src, _apply(m, src))
        assert np.allclose(t, m, atol=1e-9)
        assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
        assert np.allclose(t[3], [0, 0, 0, 1])


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, size=(50, 3))
    mirrored = src * [1, 1, -1]                     # the best orthogonal fit is a reflection
    t = kabsch(src, mirrored)
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
    assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)


def test_kabsch_batched():
    rng = np.random.default_rng(2)
    ms = [_rigid(rng) for _ in range(7)]
    src = rng.uniform(-1, 1, size=(7, 3, 3))
    dst = np.stack([_apply(m, s) for m, s in zip(ms, src)])
    out = kabsch(src, dst)
    assert out.shape == (7, 4, 4)
    for o, m in zip(out, ms):
        assert np.allclose(o, m, atol=1e-8)


# --------------------------------------------------------------------------- RANSAC


def test_ransac_recovers_a_transform_among_half_outliers():
    rng = np.random.default_rng(3)
    m = _rigid(rng, angle_deg=35.0, shift=2.0)
    n = 400
    src = rng.uniform(0, 4, size=(n, 3))
    dst = _apply(m, src) + rng.normal(0, 0.003, size=(n, 3))
    out = rng.random(n) < 0.5
    dst[out] = rng.uniform(-2, 6, size=(out.sum(), 3))
    t, inl = ransac_rigid(src, dst, 0.05, 2000, np.random.default_rng(0))
    rot, trans = _errors(t, m)
    assert rot < 1.0 and trans < 0.01
    assert inl.dtype == bool and inl.shape == (n,)
    assert np.array_equal(inl[~out], np.ones((~out).sum(), bool))     # all true inliers
    assert inl[out].sum() <= 3                                        # (nearly) no outliers


def test_iterative_ransac_finds_two_planted_transforms():
    rng = np.random.default_rng(4)
    t1, t2 = _rigid(rng, angle_deg=30.0, shift=1.5), _rigid(rng, angle_deg=-60.0, shift=1.5)
    a1, a2 = rng.uniform(0, 1, size=(200, 3)), rng.uniform(2, 3, size=(120, 3))
    noise = rng.uniform(0, 3, size=(150, 3))
    src = np.concatenate([a1, a2, noise])
    dst = np.concatenate([_apply(t1, a1), _apply(t2, a2), rng.uniform(0, 3, size=(150, 3))])
    perm = rng.permutation(len(src))
    found = iterative_ransac(src[perm], dst[perm], RegistrationConfig(inlier_distance=0.03))
    assert len(found) >= 2
    assert found[0].inliers >= found[1].inliers
    assert found[0].inliers == pytest.approx(200, abs=5) and found[1].inliers == pytest.approx(120, abs=5)
    for f, truth in zip(found[:2], (t1, t2)):
        rot, trans = _errors(f.matrix, truth)
        assert rot < 1.0 and trans < 0.01
    # anything after the two planted ones is a chance fit of a few outliers
    assert all(f.inliers < 20 for f in found[2:])


@pytest.mark.timeout(30)
def test_iterative_ransac_stops_on_pure_random_correspondences():
    rng = np.random.default_rng(5)
    src, dst = rng.uniform(0, 5, size=(1000, 3)), rng.uniform(0, 5, size=(1000, 3))
    start = time.monotonic()
    found = iterative_ransac(src, dst, RegistrationConfig(inlier_distance=0.05, min_inliers=10))
    assert found == []                              # no model of 10 inliers in noise
    # with the released code's 0.5 m inlier distance chance fits abound and, with the weakest
    # stop rule (3 inliers), only max_rounds ends the loop
    cfg = RegistrationConfig(inlier_distance=0.5, min_inliers=3, max_rounds=6, top_k=100,
                             ransac_iterations=300)
    found = iterative_ransac(src, dst, cfg)
    assert len(found) == 6
    assert time.monotonic() - start < 20


def test_iterative_ransac_keeps_top_k_by_inliers():
    rng = np.random.default_rng(6)
    src, dst, truths = [], [], []
    for i, n in enumerate((30, 90, 60, 45)):
        m = _rigid(rng, angle_deg=20 + 15 * i, shift=2.0)
        a = rng.uniform(3 * i, 3 * i + 1, size=(n, 3))
        src.append(a)
        dst.append(_apply(m, a))
        truths.append((n, m))
    found = iterative_ransac(np.concatenate(src), np.concatenate(dst),
                             RegistrationConfig(inlier_distance=0.02, top_k=2))
    assert [f.inliers for f in found] == [90, 60]


def test_iterative_ransac_with_too_few_matches():
    assert iterative_ransac(np.zeros((2, 3)), np.ones((2, 3))) == []


# --------------------------------------------------------------------------- matching


def test_mutual_check_filters_one_sided_nearest_neighbours():
    # a0's nearest in b is b0, but b0's nearest in a is a1: (0, 0) is not mutual; (1, 0) is.
    # a2 <-> b1 are each other's nearest.
    a = np.array([[0.0, 0.0], [0.9, 0.0], [5.0, 5.0]])
    b = np.array([[1.0, 0.0], [5.1, 5.0]])
    mutual = {tuple(p) for p in match_descriptors(a, b, mutual=True)}
    plain = {tuple(p) for p in match_descriptors(a, b, mutual=False)}
    assert plain == {(0, 0), (1, 0), (2, 1)}
    assert mutual == {(1, 0), (2, 1)}


def test_mutual_check_on_random_descriptors_drops_something():
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(300, 8)), rng.normal(size=(200, 8))
    plain = match_descriptors(a, b, mutual=False)
    mutual = match_descriptors(a, b, mutual=True)
    assert len(plain) == 300 and len(mutual) < len(plain)
    # every kept pair is really mutual
    for i, j in mutual:
        assert np.argmin(((a[i] - b) ** 2).sum(1)) == j and np.argmin(((b[j] - a) ** 2).sum(1)) == i


def test_match_descriptors_empty():
    assert match_descriptors(np.zeros((0, 4)), np.ones((5, 4))).shape == (0, 2)


def test_static_filter_drops_short_matches():
    pa = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    pb = np.array([[0.05, 0, 0], [1.0, 0.19, 0], [2.0, 0.21, 0], [3.0, 0, 1.0]])
    pairs = np.array([[0, 0], [1, 1], [2, 2], [3, 3], [0, 3]])
    kept = static_filter(pa, pb, pairs, 0.2)
    assert kept.tolist() == [[2, 2], [3, 3], [0, 3]]
    assert static_filter(pa, pb, pairs, 0.0).tolist() == pairs.tolist()


def test_dominant_transforms_end_to_end():
    # a static room (identical descriptors and points) and one object moved by T (a turn
    # about the vertical and a shift along the floor, as furniture moves)
    rng = np.random.default_rng(8)
    room = rng.uniform(0, 4, size=(500, 3))
    obj = rng.uniform(0, 0.6, size=(150, 3)) + [1, 1, 0]
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", 25, degrees=True).as_matrix()
    t[:3, 3] = [1.2, 0.3, 0.0]
    pa = np.concatenate([room, obj])
    pb = np.concatenate([room + rng.normal(0, 0.002, room.shape), _apply(t, obj)])
    desc = rng.normal(size=(len(pa), 16))
    transforms, counts = dominant_transforms(pa, desc, pb, desc + rng.normal(0, 0.01, desc.shape),
                                             RegistrationConfig(inlier_distance=0.03))
    assert counts["matches"] == len(pa)
    assert counts["non_static_matches"] == 150        # the room's matches are static
    assert len(transforms) >= 1
    rot, trans = _errors(transforms[0].matrix, t)
    assert rot < 1.0 and trans < 0.01 and transforms[0].inliers == 150


def test_plausible_motions_rule_out_tilts_and_lifts():
    centre = np.array([[1.0, 2.0, 0.5]])
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 120, degrees=True).as_matrix()
    turn[:3, 3] = [0.7, -0.2, 0.0]
    tilt = turn.copy()
    tilt[:3, :3] = Rotation.from_euler("x", 30, degrees=True).as_matrix() @ turn[:3, :3]
    lift = turn.copy()
    lift[2, 3] = 0.5
    ok = plausible_motions(np.stack([turn, tilt, lift]), np.repeat(centre, 3, axis=0), 10.0, 0.2)
    assert ok.tolist() == [True, False, False]


def test_furniture_prior_drops_a_tilted_chance_motion():
    # two sets of matches: a large one moved by a tilted motion (chance fits on real scans look
    # like this), a smaller one moved as furniture moves; the prior keeps only the second
    rng = np.random.default_rng(12)
    a1, a2 = rng.uniform(0, 1, size=(120, 3)), rng.uniform(2, 3, size=(60, 3))
    tilted = np.eye(4)
    tilted[:3, :3] = Rotation.from_euler("xz", [40, 10], degrees=True).as_matrix()
    tilted[:3, 3] = [0.5, 0.5, 0.8]
    flat = np.eye(4)
    flat[:3, :3] = Rotation.from_euler("z", 70, degrees=True).as_matrix()
    flat[:3, 3] = [1.0, -0.5, 0.0]
    pa = np.concatenate([a1, a2])
    pb = np.concatenate([_apply(tilted, a1), _apply(flat, a2)])
    desc = rng.normal(size=(len(pa), 16))
    cfg = RegistrationConfig(inlier_distance=0.03, refine=False)
    with_prior, _ = dominant_transforms(pa, desc, pb, desc, cfg)
    without, _ = dominant_transforms(pa, desc, pb, desc, cfg.model_copy(update={"furniture_motions": False}))
    assert [t.inliers for t in without[:2]] == [120, 60]
    assert [t.inliers for t in with_prior] == [60]
    assert _errors(with_prior[0].matrix, flat)[1] < 0.01


def test_turned_views_match_a_turned_object():
    # a descriptor that is not rotation invariant (each point's offset from its object's
    # centre): an object turned by 90 degrees only matches through a view turned back
    rng = np.random.default_rng(9)
    obj = rng.uniform(0, [0.8, 0.4, 0.3], size=(200, 3))
    centre = obj.mean(axis=0)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    t[:3, 3] = [2.0, 1.0, 0.0]
    pa, pb = obj, _apply(t, obj)

    def describe(p):
        return p - p.mean(axis=0)

    cfg = RegistrationConfig(inlier_distance=0.03)
    plain, _ = dominant_transforms(pa, describe(pa), pb, describe(pb), cfg)
    assert not any(_errors(r.matrix, t)[0] < 2.0 and _errors(r.matrix, t)[1] < 0.02 for r in plain)

    from pipeline.pipeline import yaw_turns
    views = yaw_turns(4, pb.mean(axis=0))
    descs = np.stack([describe(_apply(v, pb)) for v in views])
    found, counts = dominant_transforms(pa, describe(pa), pb, descs, cfg, views_b=views)
    rot, trans = _errors(found[0].matrix, t)
    assert rot < 1.0 and trans < 0.01 and found[0].inliers >= 200
    assert counts["matches"] >= 4 * 100                  # every view is matched
    with pytest.raises(ValueError):
        dominant_transforms(pa, describe(pa), pb, descs[:2], cfg, views_b=views)


def test_view_static_filter_drops_background_seen_through_the_view():
    # a static room described by absolute position: through a view turned by 180 degrees
    # the room's points match the ones that land on them, which the view's own static
    # filter drops, so no transform comes out of the room alone
    rng = np.random.default_rng(10)
    from pipeline.pipeline import yaw_turns
    half = rng.uniform(0, 4, size=(200, 3))
    views = yaw_turns(2, np.array([2.0, 2.0, 0.0]))
    room = np.concatenate([half, _apply(views[1], half)])   # symmetric under the half turn
    descs = np.stack([_apply(v, room) for v in views])
    found, counts = dominant_transforms(room, room.copy(), room, descs, RegistrationConfig(), views_b=views)
    assert counts["non_static_matches"] == 0 and found == []


def test_yaw_turns():
    from pipeline.pipeline import yaw_turns
    c = np.array([1.0, 2.0, 0.5])
    turns = yaw_turns(8, c)
    assert turns.shape == (8, 4, 4)
    np.testing.assert_allclose(turns[0], np.eye(4))
    np.testing.assert_allclose(_apply(turns[3], c[None])[0], c)            # the centre stays put
    rot, _ = _errors(turns[2], np.eye(4))
    assert abs(rot - 90.0) < 1e-6
    np.testing.assert_allclose(turns[:, 2, :3], [[0, 0, 1]] * 8, atol=1e-12)   # about the vertical


def test_merge_duplicates_joins_copies_of_one_motion_only():
    from pipeline.registration import RigidTransform, merge_duplicates
    rng = np.random.default_rng(12)
    pts = rng.uniform(0, 1, size=(300, 3))
    a = _rigid(rng, angle_deg=30.0)
    near = a.copy()
    near[:3, 3] += [0.02, 0.0, 0.0]                      # 2 cm off: a copy
    far = _rigid(rng, angle_deg=30.0)                    # another motion
    idx = lambda lo, hi: np.stack([np.arange(lo, hi), np.arange(lo, hi)], axis=1)
    ts = [RigidTransform(near, 40, idx(0, 40)), RigidTransform(a, 100, idx(40, 140)),
          RigidTransform(far, 60, idx(140, 200))]
    out = merge_duplicates(ts, pts, tolerance=0.08)
    assert [t.inliers for t in out] == [140, 60]
    np.testing.assert_array_equal(out[0].matrix, a)      # the larger one is kept
    assert len(out[0].inlier_index) == 140
    assert len(merge_duplicates(ts, pts, tolerance=0.01)) == 3


def test_refine_pulls_rough_copies_towards_the_motion():
    # an object whose matches carry two rough versions of its motion (as from two turned
    # views: each reference point matched to the scan point nearest to where a motion 12
    # degrees off puts it): RANSAC returns the rough copies; refine's ICP on the scan points
    # around each support moves them towards the true motion
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(13)
    g = np.arange(0, 0.8, 0.02)
    obj = np.array([(x, y, z) for x in g for y in g[:20] for z in (0.0, 0.3)]) + [1, 1, 0]
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    t[:3, 3] = [2.0, 0.5, 0.0]
    pb = _apply(t, obj)
    desc_b = rng.normal(size=(len(pb), 8))
    half = rng.permutation(len(obj)) < len(obj) // 2
    centre = obj.mean(axis=0)
    desc_a = np.zeros((len(obj), 8))
    for part, deg in ((half, 12.0), (~half, -12.0)):
        rough = t.copy()
        rough[:3, :3] = Rotation.from_euler("z", 60 + deg, degrees=True).as_matrix()
        rough[:3, 3] = _apply(t, centre[None])[0] - rough[:3, :3] @ centre
        _, j = cKDTree(pb).query(_apply(rough, obj[part]))
        desc_a[part] = desc_b[j]
    base = dict(inlier_distance=0.03, min_inliers=30, mutual=False)
    rough_ts, _ = dominant_transforms(obj, desc_a, pb, desc_b, RegistrationConfig(refine=False, **base))
    fine_ts, _ = dominant_transforms(obj, desc_a, pb, desc_b, RegistrationConfig(refine=True, **base))
    rough_err = sorted(_errors(r.matrix, t)[0] for r in rough_ts[:2])
    fine_err = sorted(_errors(r.matrix, t)[0] for r in fine_ts[:2])
    assert min(rough_err) > 8.0                                  # the two big models are the rough copies
    assert all(f < 0.7 * r for f, r in zip(fine_err, rough_err))  # refined: clearly nearer the motion
    assert sum(r.inliers for r in fine_ts) == sum(r.inliers for r in rough_ts)   # no support lost
