"""The method's fixes for real scans, each on a small crop of a real ScanNet room.

Every test here fails without the fix it names (the figures in the comments were measured
with and without it). A crop's rescan is the real-scan suite's simulated capture
(:func:`pipeline.evaluation.realscan.simulate_rescan`: a different sampling of the same surface, 3-8 mm
noise, a 0.2-0.5 deg / 1-2 cm misalignment), here without holes or an unscanned part unless
a test adds them.

The scans come from ``../shared/data`` (not part of the repository); the tests skip, naming
the missing path, when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import DetectionConfig, ObjectsConfig, ViewsConfig
from pipeline.detection import detect_initial_changes, drop_specks
from pipeline.io import point_spacing, transform_points
from pipeline.objects import extract_objects
from pipeline.evaluation.realscan import RescanParams, load_scannet, simulate_rescan
from pipeline.scan import Scan
from pipeline.views import generate_views

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

pytestmark = pytest.mark.shared_data

CLEAN = RescanParams(holes=(0, 0), unscanned=(0.0, 0.0))   # sampling, noise and misalignment only


def _room(scene: str, centre, half: float):
    if not (DATA / "scannet_votenet_instances" / f"{scene}_vert.npy").is_file():
        pytest.skip(f"needs {DATA / 'scannet_votenet_instances'} (shared data is not part of the repository)")
    room = load_scannet(DATA, scene)
    crop = np.all(np.abs(room.points[:, :2] - np.asarray(centre)) <= half, axis=1)
    return room.points[crop], room.colors[crop], room.instance[crop], room.nyu[crop]


def _rescan(points, colors, seed=0, params=CLEAN, protect=None):
    """(points, colors) of a simulated capture of the given scene, misaligned."""
    idx, info = simulate_rescan(points, colors, np.zeros((0, 3)) if protect is None else protect,
                                np.random.default_rng(seed), params)
    return transform_points(info["misalignment"], info["points"]), colors[idx]


def _scan(points: np.ndarray, colors: np.ndarray) -> Scan:
    return Scan(points, colors, None, None, None, "points", point_spacing(points))


@pytest.fixture(scope="module")
def crop():
    """scene0000_00 cropped to 4 x 4 m: points, colours, instance, NYU40 class."""
    return _room("scene0000_00", (-2.0, -2.0), 2.0)


def _views(points: np.ndarray):
    return generate_views(points, ViewsConfig(grid_spacing=1.5, yaw_steps=6, max_views=60))


def test_step1_unchanged_real_room_is_not_flagged(crop):
    # the scan point a changed pixel shows is tested, with a tolerance measured on the pair;
    # testing the back-projected pixel centres with a fixed 4 cm tolerance (the first
    # implementation) flags 12-20 % of an unchanged real room
    pts, col, _, _ = crop
    ref, res = _scan(pts, col), _scan(*_rescan(pts, col))
    det = detect_initial_changes(ref, res, _views(pts), DetectionConfig())
    assert det.reference_changed.mean() < 0.01, f"{det.reference_changed.mean():.1%} of an unchanged room flagged"
    assert det.rescan_changed.mean() < 0.01, f"{det.rescan_changed.mean():.1%} of an unchanged room flagged"
    # the measured tolerance holds the two samplings' spacing, the noise and the misalignment
    assert 0.02 < det.tolerance < 0.08


TABLE = 7   # NYU40


def test_step1_still_finds_a_removed_real_table(crop):
    pts, col, ins, nyu = crop
    table = np.bincount(ins[nyu == TABLE]).argmax()          # the largest table of the crop
    gone = ins == table
    ref = _scan(pts, col)
    res = _scan(*_rescan(pts[~gone], col[~gone]))
    det = detect_initial_changes(ref, res, _views(pts), DetectionConfig())
    found = det.reference_changed[gone].mean()
    elsewhere = det.reference_changed[~gone].mean()
    assert found > 0.6, f"only {found:.0%} of the removed table's points found"
    assert elsewhere < 0.01


def test_step1_specks_of_an_unchanged_real_room_are_dropped(crop):
    # the flagged points of an unchanged real room are specks of 1-3 points scattered over the
    # room (105 clusters, 179 points on this crop without the filter), each widening step 2's
    # matching region; clusters of fewer than 10 points are dropped
    from pipeline.objects import voxel_components
    pts, col, _, _ = crop
    ref, res = _scan(pts, col), _scan(*_rescan(pts, col, seed=1))
    cams = _views(pts)
    raw = detect_initial_changes(ref, res, cams, DetectionConfig(min_cluster_points=1))
    assert raw.reference_changed.sum() > 50
    assert len(np.unique(voxel_components(raw.reference_points, 0.1))) > 30
    kept = detect_initial_changes(ref, res, cams, DetectionConfig())
    assert kept.reference_changed.sum() + kept.rescan_changed.sum() < 10


def test_drop_specks_keeps_clusters_and_drops_specks():
    rng = np.random.default_rng(1)
    blob = rng.uniform(0, 0.3, size=(200, 3))
    specks = rng.uniform(2, 8, size=(20, 3))            # scattered single points
    pts = np.concatenate([blob, specks])
    kept = drop_specks(pts, np.ones(len(pts), dtype=bool), 10)
    assert kept[:200].all() and not kept[200:].any()
    assert drop_specks(pts, np.ones(len(pts), dtype=bool), 1).all()


# --- step 4: what a one-sided object must be (removed / added) ---------------------------

def _gaps(points: np.ndarray, other: np.ndarray, distance: float = 0.06) -> np.ndarray:
    """(N,) bool: points with no point of ``other`` within ``distance`` (what step 1 flags)."""
    return ~np.isfinite(cKDTree(other).query(points, distance_upper_bound=distance)[0])


def _one_sided(objects) -> list:
    return [o for o in objects if o.change in ("removed", "added")]


def _moved_table(crop, shift: float):
    """The crop's largest real table moved by ``shift`` m along x, rescanned: (table (N,) bool,
    motion 4x4, rescan points, rescan colours)."""
    pts, col, ins, nyu = crop
    table = ins == np.bincount(ins[nyu == TABLE]).argmax()
    motion = np.eye(4)
    motion[:3, 3] = [shift, 0.0, 0.0]
    after = np.concatenate([pts[~table], transform_points(motion, pts[table])])
    res, res_col = _rescan(after, np.concatenate([col[~table], col[table]]))
    return table, motion, res, res_col


def _floor_support(points: np.ndarray) -> np.ndarray:
    """(N,) bool: step 4's support (near the floor and level), as extract_objects makes it."""
    from pipeline.objects import SUPPORT_BAND, estimate_normals, floor_height, level
    return (np.abs(points[:, 2] - floor_height(points)) < SUPPORT_BAND) & level(estimate_normals(points))


OFF = dict(observed_share=0.0, max_continuation=1.0, max_support_share=1.0, floor_observed_share=0.0, max_rest_height=0.0,
           base_observed_share=0.0, min_revealed_cells=0, drop_support=False)   # the checks off


def _extract(ref, ref_col, res, res_col, **config):
    ref_changed, res_changed = _gaps(ref, res), _gaps(res, ref)
    return extract_objects(ref, ref_col, ref_changed, res, res_col, res_changed, [], ObjectsConfig(**config))


def test_step4_a_hole_through_real_furniture_is_no_removed_object(crop):
    # a 0.3 m ball missing from the rescan through the bed: without the check the cut-out
    # piece is reported removed; its edge is the bed's surface going on (share 0.8-1.0 on
    # real-quick's holes, 0.4 on truly removed objects)
    pts, col, ins, nyu = crop
    bed = pts[ins == np.bincount(ins[nyu == 4]).argmax()]
    centre = bed[np.argmin(np.abs(bed[:, 2] - 0.5))]
    res, res_col = _rescan(pts, col)
    keep = np.linalg.norm(res - centre, axis=1) > 0.3
    res, res_col = res[keep], res_col[keep]
    without = _one_sided(_extract(pts, col, res, res_col, **{**OFF, "max_continuation": 1.0}))
    assert any(np.linalg.norm(o.reference.points.mean(0) - centre) < 0.3 for o in without)
    kept = _one_sided(_extract(pts, col, res, res_col, **{**OFF, "max_continuation": 0.5}))
    assert not any(np.linalg.norm(o.reference.points.mean(0) - centre) < 0.3 for o in kept)


def test_step4_where_the_rescan_ends_nothing_is_removed(crop):
    # the rescan misses everything beyond x = -1.5 (part of the room unscanned); step 1 then
    # flags the surfaces near that edge, and without the check they are reported removed
    pts, col, _, _ = crop
    res, res_col = _rescan(pts, col)
    keep = res[:, 0] > -1.5
    res, res_col = res[keep], res_col[keep]
    det = detect_initial_changes(_scan(pts, col), _scan(res, res_col), _views(pts), DetectionConfig())

    def found(**config):
        return _one_sided(extract_objects(pts, col, det.reference_changed, res, res_col, det.rescan_changed, [],
                                          ObjectsConfig(**config)))
    assert found(**OFF)
    assert not found(**{**OFF, "observed_share": 0.5})


def _ball_hole(pts, col, centre, radius):
    """A function of ObjectsConfig keyword values: the removed (added) objects step 4 reports
    within ``radius + 0.2`` m of ``centre`` when the rescan of the crop misses a ball of
    ``radius`` (m) there (step 1 run once, on the default detection)."""
    res, res_col = _rescan(pts, col)
    keep = np.linalg.norm(res - centre, axis=1) > radius
    res, res_col = res[keep], res_col[keep]
    det = detect_initial_changes(_scan(pts, col), _scan(res, res_col), _views(pts), DetectionConfig())

    def found(**config):
        objs = _one_sided(extract_objects(pts, col, det.reference_changed, res, res_col, det.rescan_changed, [],
                                          ObjectsConfig(**config)))
        return [o for o in objs if np.linalg.norm(o.reference.points.mean(0) - centre) < radius + 0.2]
    return found


def _hole_in(crop, nyu_class: int, height: float, radius: float):
    """:func:`_ball_hole` of a ball of ``radius`` (m) centred on the crop's point of NYU40 class
    ``nyu_class`` nearest to ``height`` (m) above z = 0."""
    pts, col, ins, nyu = crop
    part = pts[nyu == nyu_class]
    return _ball_hole(pts, col, part[np.argmin(np.abs(part[:, 2] - height))], radius)


CABINET = 3   # NYU40


def test_step4_a_hole_that_takes_the_floor_is_no_removed_object(crop):
    # a 0.35 m ball missing from the rescan at the foot of the real cabinet: step 1 flags the
    # piece of cabinet it cut out, whose 0.15 m ring (the intact cabinet just outside the hole)
    # is observed and whose edge is not mostly the same surface going on; but the hole took
    # the floor around it too, and taking an object away leaves the floor (real suite: truly
    # removed objects 0.85-1.00 of the floor within 0.5 m observed; 8 of 25 hole pieces under)
    found = _hole_in(crop, CABINET, 0.25, 0.35)
    assert found(observed_share=0.5, max_continuation=0.5, floor_observed_share=0.0, base_observed_share=0.0,
                 min_revealed_cells=0)
    assert not found(observed_share=0.5, max_continuation=0.5, floor_observed_share=0.85, base_observed_share=0.0,
                     min_revealed_cells=0)


def test_step4_a_hole_through_the_real_table_continues_it(crop):
    # a 0.45 m ball missing from the rescan through the real table at 0.5 m: the piece it cuts out
    # continues into the rest of the table along more of its cut than 0.45 (on the whole real
    # suite true removals 0.00-0.44, hole pieces that pass the other checks 0.28-0.49)
    found = _hole_in(crop, TABLE, 0.5, 0.45)
    assert found(**{**OFF, "max_continuation": 0.5})
    assert not found(**{**OFF, "max_continuation": 0.45})


def test_step4_a_hole_high_in_real_furniture_stands_on_nothing(crop):
    # a 0.3 m ball missing from the rescan through the real cabinet 0.8 m up: the piece it cuts
    # out passes the other checks (the cabinet around it observed, its edge not mostly the same
    # surface going on), but its lowest point is 0.5 m above the floor with nothing level under
    # it; furniture goes or comes with its feet (real suite at fbec421: true one-sided objects
    # -0.05-0.18 m above the floor, 10 of the 14 false ones 0.21-0.87 m)
    found = _hole_in(crop, CABINET, 0.8, 0.3)
    assert found(max_continuation=1.0, max_rest_height=0.0, base_observed_share=0.0, min_revealed_cells=0)
    assert not found(max_continuation=1.0, base_observed_share=0.0, min_revealed_cells=0)
    assert not found()


OTHERPROP = 39   # NYU40


def test_step4_a_hole_that_takes_what_it_stood_on_is_no_removed_object(crop):
    # a 0.3 m ball missing from the rescan 0.2 m up through a real box on the floor: the piece it
    # cuts out passes the other checks (its ring observed, the floor around it mostly there, its
    # edge not mostly the same surface going on, it stands on the floor), but under it the rescan
    # holds no floor either: in 0.24 of its footprint's cells a point at the piece's bottom. Taking
    # an object away shows what it stood on (real suite: true removed / added objects 0.49-1.00,
    # four of the false ones 0.10-0.33)
    found = _hole_in(crop, OTHERPROP, 0.2, 0.3)
    assert found(base_observed_share=0.0, min_revealed_cells=0)
    assert not found(base_observed_share=0.4, min_revealed_cells=0)
    assert not found()


def test_step4_a_hole_that_reveals_nothing_is_no_removed_object(crop):
    # a 0.4 m ball missing from the rescan through the real table at 0.5 m: the piece it cuts out
    # passes every other check (the table around it observed, its edge not mostly the table going
    # on, it rests on the table's level top, the rescan holds that top in its footprint), but the
    # rescan holds nothing there that the reference did not: taking a thing away shows what it hid
    # (the floor or desk top under it). Real suite: the truly removed objects the other checks let
    # through reveal 4-124 of their footprint's 10 cm cells, the five false ones (all hole pieces) 0
    found = _hole_in(crop, TABLE, 0.5, 0.4)
    assert found(min_revealed_cells=0)
    assert not found()


def _without(pts, col, nyu, gone):
    """(points, colours) of the crop with the points ``gone`` taken away as the real suite removes
    objects: the floor where they stood is filled (floor-coloured, at the floor height there)."""
    from pipeline.evaluation.semireal import floor_fill
    from pipeline.objects import floor_height
    fill = floor_fill(pts[gone][:, :2], 0.0, point_spacing(pts))
    fill[:, 2] = np.median(floor_height(pts)[gone])
    fill_col = np.tile(np.median(col[nyu == 2], axis=0), (len(fill), 1))
    return np.r_[pts[~gone], fill], np.r_[col[~gone], fill_col]


def test_step4_a_removed_real_table_passes_every_check(crop):
    # the checks against holes and coverage gaps, at their defaults, keep a truly removed table;
    # it is removed as the real suite removes objects: the floor where it stood is filled (its
    # instance holds floor-level points at its feet, and taking a table away leaves the floor)
    pts, col, ins, nyu = crop
    gone = ins == np.bincount(ins[nyu == TABLE]).argmax()
    res, res_col = _rescan(*_without(pts, col, nyu, gone))
    det = detect_initial_changes(_scan(pts, col), _scan(res, res_col), _views(pts), DetectionConfig())
    objs = extract_objects(pts, col, det.reference_changed, res, res_col, det.rescan_changed, [], ObjectsConfig())
    removed = [o for o in objs if o.change == "removed"]
    assert len(removed) == 1, [(o.change, o.size if hasattr(o, "size") else None) for o in objs]
    tree = cKDTree(pts[gone])
    on_table = np.isfinite(tree.query(removed[0].reference.points, distance_upper_bound=0.02)[0]).mean()
    assert on_table > 0.9


def test_step4_specks_step3_took_along_leave_a_removed_real_table(crop):
    # a real table removed; step 3 took along a few scattered points of what stands beside it
    # (11-20 cm from the table, 15 cm or more from each other). Where the rescan has holes nothing
    # holds them and the one-sided trim keeps them (here it is off for that: the rescan is whole):
    # each is a voxel of its own that the table never held (real suite, removed-3rscan-2-7027: 7
    # such points, precision 0.91 -> 0.96). With isolated_distance they leave; the table's own
    # points, a surface sampled every few cm, all stay
    pts, col, ins, nyu = crop
    gone = ins == np.bincount(ins[nyu == TABLE]).argmax()
    d_table = cKDTree(pts[gone]).query(pts)[0]
    around = np.flatnonzero((d_table > 0.11) & (d_table < 0.2) & (nyu != 2) & (pts[:, 2] > 0.2))
    specks = []
    for i in np.random.default_rng(0).permutation(around):
        if all(np.linalg.norm(pts[i] - pts[j]) > 0.15 for j in specks):
            specks.append(i)
        if len(specks) == 6:
            break
    res, res_col = _rescan(*_without(pts, col, nyu, gone))
    det = detect_initial_changes(_scan(pts, col), _scan(res, res_col), _views(pts), DetectionConfig())
    changed = det.reference_changed.copy()
    changed[specks] = True

    def removed(**config):
        objs = extract_objects(pts, col, changed, res, res_col, det.rescan_changed, [],
                               ObjectsConfig(trim_one_sided=False, **config))
        found = [o for o in objs if o.change == "removed"]
        assert len(found) == 1
        return found[0].reference.index
    without, with_ = removed(isolated_distance=0.0), removed()
    assert np.isin(specks, without).sum() >= 2        # without the trim specks stay in the object
    assert not np.isin(specks, with_).any()
    assert np.isin(np.setdiff1d(without, specks), with_).mean() > 0.99   # the table's own points stay
    assert gone[with_].mean() > 0.95


def test_isolated_points_have_no_other_point_near():
    from pipeline.objects import isolated
    pts = np.array([[0.0, 0, 0], [0.03, 0, 0], [0.06, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [1.05, 0, 0]])
    assert isolated(pts, 0.1).tolist() == [False, False, False, True, False, False]
    assert isolated(pts[:1], 0.1).tolist() == [False]     # a single point is the whole object


def test_step4_a_gap_in_the_real_floor_is_no_removed_object(crop):
    # the rescan misses a 0.9 m square of floor; flat patches are let through here
    # (min_thickness 0) so that only the support check can drop it
    pts, col, _, nyu = crop
    floor = pts[nyu == 2]
    centre = floor[np.argmin(np.linalg.norm(floor[:, :2] - np.median(floor[:, :2], axis=0), axis=1))]
    res, res_col = _rescan(pts, col)
    keep = np.abs(res[:, :2] - centre[:2]).max(axis=1) > 0.45
    res, res_col = res[keep], res_col[keep]
    flat_ok = {**OFF, "min_thickness": 0.0}
    assert _one_sided(_extract(pts, col, res, res_col, **flat_ok))
    assert not _one_sided(_extract(pts, col, res, res_col, **{**flat_ok, "max_support_share": 0.3}))


def test_support_mask_is_the_real_floor(crop):
    from pipeline.objects import support_mask
    pts, _, _, nyu = crop
    sup = support_mask(pts)
    assert sup[nyu == 2].mean() > 0.9
    furniture = ~np.isin(nyu, (0, 1, 2, 22))
    assert sup[furniture].mean() < 0.15


def test_support_follows_a_warped_real_floor(monkeypatch):
    # scene0001_01's reconstructed floor is warped: levelled by its plane fit, the floor beside its
    # sofa lies 10-15 cm above the lowest floor within 1.25 m, so the cells there looked covered by
    # furniture, took the lowest height, and the floor there was no support (real suite,
    # mixed-scene0001_01-7050: the floor revealed where the sofa stood, 177 points, joined the moved
    # sofa; precision 0.96 -> 0.99). The floor rises gradually, from cell to cell; a seat stands up
    # from it at once: the cells that continue a floor cell within SUPPORT_STEP are floor
    import pipeline.objects as ob
    from pipeline.alignment import rotation_onto
    if not (DATA / "scannet_votenet_instances" / "scene0001_01_vert.npy").is_file():
        pytest.skip(f"needs {DATA / 'scannet_votenet_instances'} (shared data is not part of the repository)")
    room = load_scannet(DATA, "scene0001_01")
    f = room.nyu == 2
    c = np.linalg.lstsq(np.c_[room.points[f, :2], np.ones(f.sum())], room.points[f, 2], rcond=None)[0]
    turn = rotation_onto(np.array([-c[0], -c[1], 1.0]) / np.linalg.norm([-c[0], -c[1], 1.0]), np.array([0, 0, 1.0]))
    pts = room.points @ turn.T
    centre = (np.array([-2.04, 2.64, 0.03]) @ turn.T)[:2]
    crop = np.all(np.abs(pts[:, :2] - centre) <= 1.5, axis=1)
    pts, floor = pts[crop], f[crop]

    def within_band():
        sup = ob.support_mask(pts)
        return sup[floor].mean(), sup[~floor].mean()
    floor_with, other_with = within_band()
    monkeypatch.setattr(ob, "SUPPORT_STEP", 0.0)
    floor_without, other_without = within_band()
    assert floor_without < 0.96 and floor_with > 0.98      # the warped floor is support now
    assert other_with < other_without + 0.005              # what stands on it is not


def test_floor_continues_from_cell_to_cell_but_not_up_a_seat():
    # the continuation climbs a sloping floor (4 cm from cell to cell), never a seat beside it
    import pipeline.objects as ob
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 4, (30000, 2))
    z = 0.08 * xy[:, 0]                               # a floor rising 32 cm over 4 m, 4 cm per cell
    seat = (xy[:, 0] > 1.0) & (xy[:, 0] < 2.0) & (xy[:, 1] > 1.0) & (xy[:, 1] < 2.0)
    z = np.where(seat, 0.45, z)                       # a 1 m seat: its floor is never seen
    pts = np.c_[xy, z]
    far = xy[:, 0] > 3.5
    fz = ob.floor_height(pts)
    assert np.abs(fz[far] - z[far]).max() < 0.04
    assert (fz[seat] < 0.2).all()                     # the seat is no floor


def test_a_y_up_capture_gives_the_z_up_result(crop):
    # the same real pair (a table removed) and its camera poses given z up and given +y up (as
    # ARKit and many RGB-D sequences write them): up comes from the cameras' upright axes, the
    # run works z up and its objects come back in the input's frame
    from dataclasses import replace
    from pipeline import detect_changes
    pts, col, ins, nyu = crop
    gone = ins == np.bincount(ins[nyu == TABLE]).argmax()
    res, res_col = _rescan(*_without(pts, col, nyu, gone))
    y_up = np.eye(4)
    y_up[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]          # z -> y
    cams = _views(pts)
    runs = {}
    for name, m in (("z", np.eye(4)), ("y", y_up)):
        poses = [replace(c, camera_to_world=m @ c.camera_to_world) for c in cams]
        runs[name] = detect_changes(_scan(transform_points(m, pts), col), _scan(transform_points(m, res), res_col),
                                    poses=poses)
    z, y = runs["z"], runs["y"]
    assert y.inputs["up"]["axis"] == "+y" and y.inputs["up"]["turned_to_z_up"]
    assert not z.inputs["up"]["turned_to_z_up"]
    assert [o.change for o in y.objects] == [o.change for o in z.objects] and "removed" in [o.change for o in z.objects]
    back = np.linalg.inv(y_up)
    for a, b in zip(z.objects, y.objects):
        pa, pb = a.reference.points, transform_points(back, b.reference.points)
        assert np.linalg.norm(pa.mean(0) - pb.mean(0)) < 0.05
        assert abs(len(pa) - len(pb)) <= 0.1 * len(pa)


def test_step4_a_slid_real_table_takes_no_floor(crop):
    # a table slid 0.3 m along its length; where it stood the rescan shows floor, next to where
    # it now stands. The whole method: without drop_support the moved object takes floor
    # points (a slide carries floor onto floor), with it a third as many
    from pipeline.evaluation.semireal import floor_fill
    pts, col, ins, nyu = crop
    table = ins == np.bincount(ins[nyu == TABLE]).argmax()
    floor_z = float(np.median(pts[nyu == 2, 2]))
    motion = np.eye(4)
    motion[:3, 3] = [0.0, 0.3, 0.0]
    fill = floor_fill(pts[table, :2], floor_z, point_spacing(pts))
    after = np.concatenate([pts[~table], transform_points(motion, pts[table]), fill])
    after_col = np.concatenate([col[~table], col[table], np.tile(col[nyu == 2].mean(0), (len(fill), 1))])
    res, res_col = _rescan(after, after_col)
    res_floor = np.abs(res[:, 2] - floor_z) < 0.03

    def floor_points(**config):
        from pipeline import detect_changes
        out = detect_changes(_scan(pts, col), _scan(res, res_col), config={"objects": config})
        moved = [o for o in out.objects if o.change == "moved"]
        assert moved, [o.change for o in out.objects]
        return (nyu[moved[0].reference.index] == 2).sum() + res_floor[moved[0].rescan.index].sum()
    without = floor_points(drop_support=False)     # 45 floor points here
    assert without > 30
    assert floor_points() < 0.4 * without           # 15: the rest next to the legs, not level


def test_a_tilted_real_scan_is_levelled(crop):
    # a real scan that was never levelled (one ScanNet room's floor is 7.6 deg off its z): the
    # pair tilted by 8 deg, no poses. Up is estimated from the floor, the run is levelled and
    # gives what the level pair gives, in the tilted frame. (On this crop the unlevelled run
    # happens to find the same; on the tilted ScanNet room the furniture prior needs it.)
    from pipeline import detect_changes
    from scipy.spatial.transform import Rotation
    pts, col, ins, nyu = crop
    gone = ins == np.bincount(ins[nyu == TABLE]).argmax()
    res, res_col = _rescan(*_without(pts, col, nyu, gone))
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("x", 8, degrees=True).as_matrix()
    level = detect_changes(_scan(pts, col), _scan(res, res_col))
    tilted = detect_changes(_scan(transform_points(tilt, pts), col), _scan(transform_points(tilt, res), res_col))
    assert tilted.inputs["up"]["turned_to_z_up"] and 6 < tilted.inputs["up"]["tilt_deg"] < 10
    assert [o.change for o in tilted.objects] == [o.change for o in level.objects]
    assert "removed" in [o.change for o in level.objects]
    for a, b in zip(level.objects, tilted.objects):
        pb = transform_points(np.linalg.inv(tilt), b.reference.points)
        assert np.linalg.norm(a.reference.points.mean(0) - pb.mean(0)) < 0.05


def _turned(points: np.ndarray, yaw_deg: float, tilt_deg: float = 0.0, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4: a turn of ``points`` about the vertical through their centroid by yaw_deg, then a tilt
    about the x axis through it by tilt_deg, then a shift (m)."""
    c = points.mean(axis=0)
    a, b = np.radians(yaw_deg), np.radians(tilt_deg)
    yaw = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    tilt = np.array([[1.0, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    m = np.eye(4)
    m[:3, :3] = tilt @ yaw
    m[:3, 3] = c - m[:3, :3] @ c + np.asarray(shift)
    return m


def _turned_capture(pts, col, ins, obj, deg):
    """(rescan points, colours, instance ids): the crop with the points ``obj`` (bool) turned by
    ``deg`` about the vertical through their centroid, captured anew (resampled, noisy, misaligned)."""
    after = np.concatenate([pts[~obj], transform_points(_turned(pts[obj], deg), pts[obj])])
    after_col = np.concatenate([col[~obj], col[obj]])
    after_ins = np.concatenate([ins[~obj], ins[obj]])
    idx, info = simulate_rescan(after, after_col, np.zeros((0, 3)), np.random.default_rng(0), CLEAN)
    return transform_points(info["misalignment"], info["points"]), after_col[idx], after_ins[idx]


def _moved_one(pts, col, res, res_col, **config):
    """The one moved object ``detect_changes`` reports (asserting there is exactly one)."""
    from pipeline import detect_changes
    out = detect_changes(_scan(pts, col), _scan(res, res_col), config={"objects": config})
    found = [o for o in out.objects if o.change == "moved"]
    assert len(found) == 1, [o.change for o in out.objects]
    return found[0]


def test_step4_a_tilted_fit_is_no_furniture_motion(crop):
    # furniture turns about the vertical and stays on the floor; step 4's fit may not make an
    # object "moved" by a motion that tilts it (real suite: an added chair was paired with a strip
    # of a door by a 40 deg tilt at fitness 0.70, and the revisits' false "moves" tilted 10-179 deg)
    from pipeline.objects import fit_rigid, yaw_candidates
    pts, _, ins, nyu = crop
    table = pts[ins == np.bincount(ins[nyu == TABLE]).argmax()]
    cfg = ObjectsConfig()
    tilted = transform_points(_turned(table, 30.0, tilt_deg=40.0, shift=(1.0, 0.5, 0.0)), table)
    tilted += np.random.default_rng(0).normal(0, 0.004, tilted.shape)
    m, fit = fit_rigid(table, tilted, yaw_candidates(table, tilted) + [_turned(table, 30.0, 40.0, (1.0, 0.5, 0.0))],
                       ObjectsConfig(furniture_motions=False))
    assert m is not None and fit >= cfg.moved_fitness                          # without the check: "moved"
    assert np.degrees(np.arccos(np.clip(m[2, 2], -1, 1))) > 30
    m, fit = fit_rigid(table, tilted, yaw_candidates(table, tilted) + [_turned(table, 30.0, 40.0, (1.0, 0.5, 0.0))], cfg)
    assert m is None or fit < cfg.moved_fitness                                # with it: no furniture motion
    # a turn about the vertical is still found
    turned = transform_points(_turned(table, 30.0, shift=(1.0, 0.5, 0.0)), table)
    m, fit = fit_rigid(table, turned, yaw_candidates(table, turned), cfg)
    assert m is not None and fit >= 0.9
    assert np.abs(transform_points(m, table) - turned).max() < 0.03


def test_step4_a_turned_real_table_leaves_its_neighbours(crop):
    # a real table turned 25 deg in place among real furniture. The whole method: step 3's
    # supervoxels and the growth take strips of its neighbours and the wall along; without
    # trim_moved 157 such points here, with it 45 (points the table's motion carries 1.4 cm
    # from the rescan at the median, its neighbours' 3.5 cm). It is found moved at all because
    # the slab it left and the slab it took (one-sided candidates: step 1 flags too little of
    # them for one candidate) are paired by a fit scored on both scans around them: on the slabs
    # alone the turn's fitness is 0.59, and the table came out removed + added
    pts, col, ins, nyu = crop
    inst = np.bincount(ins[nyu == TABLE]).argmax()
    res, res_col, res_ins = _turned_capture(pts, col, ins, ins == inst, 25.0)

    def moved(**config):
        o = _moved_one(pts, col, res, res_col, **config)
        others = int((ins[o.reference.index] != inst).sum() + (res_ins[o.rescan.index] != inst).sum())
        own = int((ins[o.reference.index] == inst).sum() + (res_ins[o.rescan.index] == inst).sum())
        return others, own
    # trim_moved alone (grow_link and held_distance, which also keep the neighbours out, are off in
    # both: with grow_link 95 such points without the trim, 20 with it)
    others_without, own_without = moved(trim_moved=0.0, grow_link=0.0, held_distance=0.0)
    others, own = moved(grow_link=0.0, held_distance=0.0)
    assert others_without > 100
    assert others < 0.4 * others_without
    assert own >= 0.9 * own_without          # the table itself stays


def test_step4_an_added_table_is_found_moved_out_of_a_larger_rejected_candidate(crop):
    # a real table slid 0.6 m away from the wall and cabinet it stood by: its old place's changed
    # points are one candidate with the flagged edges of its neighbours, which is no whole removal
    # (real suite, slid-scene0005_01-7018: a chair slid out from beside a table was reported
    # "added" only, mean IoU 0.44; with the pairing 0.95, moved, its transform right)
    from pipeline.objects import _pair_with_rejected
    pts, col, ins, nyu = crop
    table, motion, res, res_col = _moved_table(crop, 0.6)
    new_place = np.flatnonzero(_gaps(res, pts) & (cKDTree(transform_points(motion, pts[table])).query(res)[0] < 0.03))
    near = cKDTree(pts[table]).query(pts)[0] < 0.6
    candidate = np.flatnonzero(near & (table | np.isin(nyu, [1, 3, 16])))   # the table and its neighbours' edges
    assert len(candidate) > 2 * table.sum()    # too large to be paired as a whole with the table
    found = [["added", 1.0, None, np.zeros(0, dtype=np.int64), new_place]]
    cfg = ObjectsConfig()
    out = _pair_with_rejected(found, [(0, candidate)], pts, res, col, res_col, cfg)
    assert [o[0] for o in out] == ["moved"]
    _, _, m, ia, ib = out[0]
    assert np.array_equal(ib, new_place)
    assert table[ia].mean() > 0.75     # the old side is the table's old place (and edges trim_moved takes off)
    assert np.isin(np.flatnonzero(table), ia).mean() > 0.8
    assert np.abs(transform_points(m, pts[table]) - transform_points(motion, pts[table])).max() < 0.1
    # a candidate that holds no such shape is left alone
    elsewhere = np.flatnonzero(near & np.isin(nyu, [1, 3, 16]))
    out = _pair_with_rejected(found, [(0, elsewhere)], pts, res, col, res_col, cfg)
    assert [o[0] for o in out] == ["added"]


def test_step4_a_move_that_one_scan_no_longer_holds_is_dropped(crop):
    # a moved candidate whose one side is only floor: the floor leaves every object, and without
    # the rule a "moved" object with no rescan point was reported (real suite,
    # removed-scene0001_00-7025: 70 reference points 4-14 cm above the floor, typed moved, its
    # rescan side all floor and trimmed; one of the suite's 7 false objects)
    from pipeline.objects import final_objects
    pts, col, _, _ = crop
    table, motion, res, res_col = _moved_table(crop, 0.6)
    sup = (_floor_support(pts), _floor_support(res))
    new_place = cKDTree(transform_points(motion, pts[table])).query(res)[0] < 0.03
    ia = np.flatnonzero(table)
    ib_table = np.flatnonzero(new_place & ~sup[1])
    ib_floor = np.flatnonzero(sup[1] & (cKDTree(transform_points(motion, pts[table])[:, :2]).query(res[:, :2])[0] < 0.3))
    assert len(ib_table) > 200 and len(ib_floor) > 200
    cfg = ObjectsConfig()
    trees = cKDTree(pts), cKDTree(res)
    kept = final_objects([["moved", 0.9, motion, ia, ib_table]], pts, col, res, res_col, *trees, sup, cfg)
    assert [o.change for o in kept] == ["moved"]       # both scans hold the table: kept
    assert kept[0].rescan is not None and len(kept[0].rescan.points) >= cfg.min_points
    dropped = final_objects([["moved", 0.9, motion, ia, ib_floor]], pts, col, res, res_col, *trees, sup, cfg)
    assert dropped == []                                 # its rescan side was floor only


def test_step4_a_move_clear_of_its_old_place_does_not_grow_into_its_neighbours(crop):
    # growth makes a small move whole (its body lies where it lay); a move clear of its old place
    # has both places changed whole, and growing it only takes in what stands by it: here 59 points
    # of the real table's neighbours (real suite: touching-scene0002_01-7036 precision 0.82 -> 0.97).
    # objects.grow_min_overlap is off by default (synthetic small moves), so it is set here
    from pipeline.objects import _grow_moved
    pts = crop[0]
    for shift, clear in ((0.6, True), (0.1, False)):
        table, motion, res, _ = _moved_table(crop, shift)
        ia = np.flatnonzero(table)
        ib = np.flatnonzero(cKDTree(transform_points(motion, pts[table])).query(res)[0] < 0.02)
        args = (motion, pts, res, cKDTree(pts), cKDTree(res))
        sup = (_floor_support(pts), _floor_support(res))
        ga, gb = _grow_moved(ia, ib, *args, ObjectsConfig(grow_min_overlap=0.05), sup)
        if clear:
            assert np.array_equal(ga, ia) and np.array_equal(gb, ib)
            every, _ = _grow_moved(ia, ib, *args, ObjectsConfig(grow_min_overlap=0), sup)
            assert (~table[every]).sum() > 20     # what growing it anyway takes in
        else:
            assert len(gb) > 1.5 * len(ib)        # a small move still grows whole


def test_step4_a_chair_turned_in_place_does_not_grow_into_the_table_it_touches():
    # a real chair against a table, turned in place by 60 deg: growth takes the points of the
    # chair's extent that the turn carries onto the rescan, and the table top inside the chair's
    # bounding box is carried onto itself. Its changed points are most of it (the box would grow
    # them by less than grow_hull_gain), so growth keeps within the convex hull of the chair (its two
    # sides brought together) and leaves most of the table out (whole real suite: mean IoU
    # 0.89 -> 0.90, precision 0.95 -> 0.96; moved-scene0002_01 0.87 -> 0.93, touching-scene0008_00
    # 0.92 -> 0.97)
    from pipeline.evaluation.realscan import clearance
    from pipeline.objects import _grow_moved
    pts, col, ins, nyu = _room("scene0006_02", (-1.07, 0.21), 1.2)
    chair = ins == 7
    assert chair.sum() > 300 and np.isin(nyu[~chair], [TABLE]).any()
    c = pts[chair].mean(axis=0)
    a = np.radians(60)
    turn = np.eye(4)
    turn[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    turn[:3, 3] = c - turn[:3, :3] @ c
    placed = transform_points(turn, pts[chair])
    assert clearance(placed, pts[~chair & (nyu != 2)]) >= 0.01    # it touches, it does not interpenetrate
    assert clearance(pts[chair], pts[~chair & (nyu == TABLE)]) < 0.03
    res, res_col = _rescan(np.concatenate([pts[~chair], placed]), np.concatenate([col[~chair], col[chair]]))
    res_chair = cKDTree(placed).query(res)[0] < 0.03
    ia, ib = np.flatnonzero(chair), np.flatnonzero(res_chair)   # step 1 flags most of a turned chair
    sup = (_floor_support(pts), _floor_support(res))
    args = (turn, pts, res, cKDTree(pts), cKDTree(res))
    # the hull alone (grow_link, which keeps growth to what joins the chair, off in both)
    box_a, box_b = _grow_moved(ia, ib, *args, ObjectsConfig(grow_hull_margin=0.0, grow_link=0.0), sup)
    hull_a, hull_b = _grow_moved(ia, ib, *args, ObjectsConfig(grow_link=0.0), sup)
    extra = lambda ga, gb: (~chair[ga]).sum() + (~res_chair[gb]).sum()   # noqa: E731
    assert extra(box_a, box_b) > 300                         # the box takes the table top in
    assert extra(hull_a, hull_b) < 0.5 * extra(box_a, box_b)
    assert res_chair[hull_b].sum() == res_chair.sum()   # the chair itself stays whole


def test_step4_growth_of_a_chair_turned_under_a_table_keeps_to_the_chair():
    # a real chair (scene0006_02) turned 30 deg in place under a real table: the chair's box holds
    # the table top, and a turn about the vertical carries a level top onto itself, so growth took
    # it in (real suite, turned-scene0006_02: precision 0.70; a 30 deg turn grows the chair's
    # changed points by more than grow_hull_gain, so the hull of the test above does not apply).
    # What growth adds must join the chair's own points through the points of its box (no floor)
    # no farther apart than grow_link (5 cm)
    pts, col, ins, nyu = _room("scene0006_02", (-1.1, 0.2), 1.5)
    chair, table = ins == 7, 11
    assert nyu[chair][0] == 5 and nyu[ins == table][0] == TABLE     # ScanNet's chair 7 and table 11
    res, res_col, res_ins = _turned_capture(pts, col, ins, chair, 30.0)

    def moved(**config):
        o = _moved_one(pts, col, res, res_col, **config)
        ri, si = o.reference.index, o.rescan.index
        return (int((ins[ri] == table).sum() + (res_ins[si] == table).sum()),
                int((ins[ri] == 7).sum() + (res_ins[si] == 7).sum()))
    # grow_link alone (held_distance, the last trim, also takes table points out: off in both)
    table_without, own_without = moved(grow_link=0.0, held_distance=0.0)
    table_with, own = moved(held_distance=0.0)
    assert table_without > 40                  # without the check: the table top grows into the chair
    assert table_with < 0.2 * table_without
    assert own >= 0.9 * own_without            # the chair itself stays


def test_step4_what_a_neighbour_holds_in_place_leaves_a_chair_turned_under_a_table():
    # a real chair (scene0006_02) turned 45 deg in place beside a real cabinet, under a real table:
    # the edges of what it touches come along with it (step 3's supervoxels straddle the contact,
    # growth takes what lies in the chair's hull), points that the motion also carries near some
    # surface. The other scan holds them at their own place with the neighbour itself, and the
    # object's last trim drops what something other than its own other side holds within
    # held_distance (farther, up to held_far_distance, where the motion carries it no nearer); the
    # chair's own turned points stand where it stood and stay (real suite, turned-scene0006_02:
    # precision 0.85 -> 0.92 -> 0.98; touching-scene0002_01 0.87 -> 0.93 -> 0.97)
    pts, col, ins, nyu = _room("scene0006_02", (-1.1, 0.2), 1.5)
    chair = ins == 7
    res, res_col, res_ins = _turned_capture(pts, col, ins, chair, 45.0)

    def moved(**config):
        o = _moved_one(pts, col, res, res_col, **config)
        ri, si = o.reference.index, o.rescan.index
        return (int((ins[ri] != 7).sum() + (res_ins[si] != 7).sum()),
                int((ins[ri] == 7).sum() + (res_ins[si] == 7).sum()))
    other_without, own_without = moved(held_distance=0.0)
    other_near, own_near = moved(held_far_distance=0.0)
    other_with, own_with = moved()
    assert other_without > 40                     # without the trim: the neighbours' edges come along
    assert other_near < 0.6 * other_without       # what they hold within 2 cm
    assert other_with < 0.8 * other_near          # and within 4 cm, where the motion explains no better
    assert own_with >= 0.95 * own_without          # the chair itself stays


def test_held_by_others_ignores_the_objects_own_other_side():
    from pipeline.objects import held_by_others
    other = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [2.015, 0, 0]])
    pts = np.array([[0.01, 0, 0], [1.01, 0, 0], [2.0, 0, 0.01], [5.0, 0, 0]])
    own = np.array([1, 2])   # the object's other side: points 1 and 2 of the other scan
    near_only = ObjectsConfig(held_far_distance=0.0)
    held = held_by_others(pts, own, cKDTree(other), len(other), np.eye(4), near_only)
    # held by point 0 (not the object's); only its own point 1 near; point 3 (not its own) within
    # 2 cm though its own point 2 is nearer; nothing near
    assert held.tolist() == [True, False, True, False]


def test_held_farther_only_where_the_motion_explains_no_better():
    from pipeline.objects import held_by_others
    other = np.array([[0.0, 0, 0], [1.0, 0, 0]])      # a neighbour's point; the object's own (moved)
    tree, own, pt = cKDTree(other), np.array([1]), np.array([[0.03, 0, 0]])   # 3 cm from the neighbour
    onto_own = np.eye(4)
    onto_own[:3, 3] = [0.97, 0, 0]                    # the motion carries it onto its own point
    beside_own = np.eye(4)
    beside_own[:3, 3] = [1.0, 0, 0]                   # ... to 3 cm from it: no nearer than the neighbour
    config = ObjectsConfig()                          # held_distance 2 cm, held_far_distance 4 cm
    assert not held_by_others(pt, own, tree, 2, onto_own, config)[0]
    assert held_by_others(pt, own, tree, 2, beside_own, config)[0]
    assert not held_by_others(pt, own, tree, 2, beside_own, ObjectsConfig(held_far_distance=0.0))[0]


def test_step4_a_few_stray_points_do_not_keep_a_move_from_pairing(crop):
    # a real table moved 0.6 m: its old place is a reference-only candidate, its new place a
    # rescan-only one. Step 3 took a few points of a neighbour 1 m away into the old place (4, 1.5 %
    # of it): the whole bounding box's diagonal then says the old place is half again the size of
    # the new one and the pairing refused it (real suite, touching-scene0002_00-7040: diagonals 2.06 /
    # 1.44 m, a moved chair reported removed + added, mean IoU 0.73; measured between the 2nd and 98th
    # percentiles, 1.65 / 1.26, it pairs: moved, 0.78, precision 0.87 -> 0.97)
    from pipeline.objects import _pair_one_sided
    pts, col, _, nyu = crop
    table, motion, res, res_col = _moved_table(crop, 0.6)
    old = np.flatnonzero(table)[::2]   # about as many points as the rescan's sparser sampling holds
    new = np.flatnonzero(cKDTree(transform_points(motion, pts[table])).query(res)[0] < 0.02)
    far = np.linalg.norm(pts[:, :2] - pts[table, :2].mean(axis=0), axis=1)
    stray = np.flatnonzero((far > 1.6) & (nyu != 2))[:4]   # a neighbour's specks, 1.5 % of the old place
    cands = [[np.concatenate([old, stray]), new[:0]], [old[:0], new]]

    def changes(**config):
        out = _pair_one_sided(cands, pts, res, col, res_col, ObjectsConfig(**config))
        return sorted("moved" if len(a) and len(b) else "one-sided" for a, b in out)
    assert changes(pair_robust_extent=False) == ["one-sided", "one-sided"]    # refused by the box's size
    assert changes(pair_robust_extent=True) == ["moved"]


def _slid_beside_the_wall(crop, spill: float = 0.1):
    """The crop's largest real table slid 0.25 m along the wall and curtain it stands by, captured
    anew without misalignment (as the alignment stage leaves it), with step 3's spill: the wall and
    curtain points within ``spill`` m of the table changed in both scans. Returns (table (N,) bool,
    rescan table (M,) bool, wall spill (N,) bool, rescan wall spill (M,) bool, motion, rescan points,
    rescan colours, reference changed, rescan changed)."""
    pts, col, ins, nyu = crop
    table = ins == np.bincount(ins[nyu == TABLE]).argmax()
    motion = np.eye(4)
    motion[1, 3] = 0.25
    order = np.concatenate([np.flatnonzero(~table), np.flatnonzero(table)])
    after = np.concatenate([pts[~table], transform_points(motion, pts[table])])
    idx, info = simulate_rescan(after, col[order], np.zeros((0, 3)), np.random.default_rng(0), CLEAN)
    res, res_col, res_nyu, res_table = info["points"], col[order][idx], nyu[order][idx], table[order][idx]
    wall_a = np.isin(nyu, [1, 16]) & (cKDTree(pts[table]).query(pts)[0] < spill)
    wall_b = np.isin(res_nyu, [1, 16]) & (cKDTree(res[res_table]).query(res)[0] < spill)
    return (table, res_table, wall_a, wall_b, motion, res, res_col,
            _gaps(pts, res) | wall_a, _gaps(res, pts) | wall_b)


def test_step4_what_the_other_scan_holds_in_place_leaves_a_moved_candidate(crop):
    # a real table slid along the wall: the wall strip that step 3's supervoxels took along slides
    # onto the wall too, so the motion "explains" it and it stayed in the moved candidate (and its
    # growth box). The other scan holds it at its own place (median 1.5 cm off): it is the
    # surroundings, and with objects.moved_static_distance (2 cm) it leaves before growth (real
    # suite with the robust pairing extent: mean IoU 0.908 -> 0.910, precision 0.977 -> 0.980;
    # turned-scene0006_02 0.76 -> 0.82, moved-scene0002_01 0.92 -> 0.94)
    pts, col = crop[0], crop[1]
    table, res_table, wall_a, wall_b, _, res, res_col, ca, cb = _slid_beside_the_wall(crop)

    def seed(**config):   # the moved candidate as step 4 keeps it, before growth and the final trims
        objs = extract_objects(pts, col, ca, res, res_col, cb, [],
                               ObjectsConfig(grow_moved=False, trim_moved=0.0, held_distance=0.0,
                                             isolated_distance=0.0, **config))
        assert [o.change for o in objs] == ["moved"]
        o = objs[0]
        return (int(wall_a[o.reference.index].sum() + wall_b[o.rescan.index].sum()),
                int(table[o.reference.index].sum() + res_table[o.rescan.index].sum()))
    wall_without, table_without = seed(moved_static_distance=0.0)
    wall_with, table_with = seed(moved_static_distance=0.02)
    assert wall_without > 0.5 * (wall_a.sum() + wall_b.sum())      # without: most of the strip stays
    assert wall_with < 0.4 * wall_without
    assert table_with >= 0.95 * table_without                       # the table's changed points stay


def test_step4_growth_starts_from_the_seed_points_that_the_motion_explains(crop):
    # objects.trim_seeds: the points of a moved object that no motion explains better (the final
    # trim's test, static_better) leave before growth, so growth's box and hull are the object's
    # own; without it they leave only after growth, and the box they widened has taken in what
    # stands by the object (real suite: mean IoU 0.9097 -> 0.9104, precision 0.980 -> 0.981;
    # turned-scene0006_02 0.82 -> 0.84, touching-scene0004_00 0.90 -> 0.91)
    from pipeline.objects import _merge_and_grow, static_better
    pts = crop[0]
    table, res_table, _, _, motion, res, _, ca, cb = _slid_beside_the_wall(crop)
    cabinet = np.isin(crop[3], [CABINET]) & (cKDTree(pts[table]).query(pts)[0] < 0.1)   # step 3's spill
    ia = np.union1d(np.flatnonzero(table & ca), np.flatnonzero(cabinet))
    ib = np.flatnonzero(res_table & cb)
    trees, sup = (cKDTree(pts), cKDTree(res)), (_floor_support(pts), _floor_support(res))
    flagged = ia[static_better(pts[ia], motion, trees[1], ObjectsConfig())]
    assert np.isin(flagged, np.flatnonzero(cabinet)).mean() > 0.8 and len(flagged) >= 10

    def grown(**config):
        (_, _, _, ga, gb), = _merge_and_grow([["moved", 0.9, motion, ia, ib]], pts, res, *trees,
                                             ObjectsConfig(**config), sup)
        return ga, gb
    ga, gb = grown(trim_seeds=False)
    assert np.isin(flagged, ga).all()                 # without: they stay through growth
    others_without, table_without, res_without = (~table[ga]).sum(), table[ga].sum(), res_table[gb].sum()
    ga, gb = grown(trim_seeds=True)
    assert np.isin(flagged, ga).mean() < 0.3          # with: most left before it (the box re-takes a few)
    assert (~table[ga]).sum() < 0.8 * others_without  # and the growth took in less beside the table
    assert table[ga].sum() >= 0.95 * table_without and res_table[gb].sum() >= 0.95 * res_without   # the table stays



def test_step4_the_growth_box_fits_the_footprint_not_its_principal_axes():
    # a real chair (scene0004_00) slid 0.21 m along the large surface it stands against: its
    # footprint is near square, so its principal axes lie 44 deg off its sides and the box built on
    # them covers 1.05 m^2 instead of 0.66; the growth then took in more of that surface (real
    # suite, floor-coloured-scene0004_00-7044: 0.84 -> 0.94, precision 0.86 -> 0.96;
    # objects.grow_min_area_box)
    from pipeline.objects import _grow_moved, footprint_axes
    pts, col, ins, _ = _room("scene0004_00", (-0.78, -2.09), 1.2)
    chair = ins == 10
    assert chair.sum() > 500
    t = np.radians(-2.23)   # the suite case's motion: 2.2 deg about the room's vertical axis, 0.21 m along y
    m = np.array([[np.cos(t), -np.sin(t), 0, 0.084], [np.sin(t), np.cos(t), 0, 0.21], [0, 0, 1, 0.004], [0, 0, 0, 1]])
    order = np.concatenate([np.flatnonzero(~chair), np.flatnonzero(chair)])
    after = np.concatenate([pts[~chair], transform_points(m, pts[chair])])
    idx, info = simulate_rescan(after, col[order], np.zeros((0, 3)), np.random.default_rng(0), CLEAN)
    res, res_chair = info["points"], chair[order][idx]
    ia, ib = np.flatnonzero(chair & _gaps(pts, res)), np.flatnonzero(res_chair & _gaps(res, pts))
    xy = np.concatenate([pts[ia], transform_points(np.linalg.inv(m), res[ib])])[:, :2]
    xy -= xy.mean(axis=0)
    area = {ma: float(np.prod(np.ptp(xy @ footprint_axes(xy, ma).T, axis=0))) for ma in (False, True)}
    assert area[True] < 0.75 * area[False]
    args = (m, pts, res, cKDTree(pts), cKDTree(res))
    sup = (_floor_support(pts), _floor_support(res))
    grown = {ma: _grow_moved(ia, ib, *args, ObjectsConfig(grow_min_area_box=ma), sup) for ma in (False, True)}
    others = {ma: int((~chair[ga]).sum() + (~res_chair[gb]).sum()) for ma, (ga, gb) in grown.items()}
    assert others[True] < 0.9 * others[False]
    ga, gb = grown[True]
    assert chair[ga].sum() >= chair[grown[False][0]].sum() and res_chair[gb].sum() >= 0.98 * res_chair[grown[False][1]].sum()


def test_footprint_axes_are_the_sides_of_the_smallest_rectangle():
    from pipeline.objects import footprint_axes
    rng = np.random.default_rng(0)
    box = rng.uniform([-0.5, -0.35], [0.5, 0.35], (800, 2))
    for deg in (0.0, 20.0, 45.0, 70.0):
        t = np.radians(deg)
        xy = box @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
        axes = footprint_axes(xy - xy.mean(axis=0))
        assert np.allclose(axes @ axes.T, np.eye(2), atol=1e-9)
        extent = np.sort(np.ptp(xy @ axes.T, axis=0))
        assert np.allclose(extent, [0.7, 1.0], atol=0.02)          # the rectangle's own sides
