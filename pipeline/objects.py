"""Step 4: from changed points to objects with a change type and a transform.

1. **Fuse.** The changed points of each side (points of changed supervoxels) are put on a
   ``voxel_size`` grid (10 cm, as the paper) and split into 26-connected components. A
   component that several components of the other side land on by the dominant
   transforms (objects apart in one scan, touching in the other) is split by which of them
   explains each point (:func:`split_by_partners`).
2. **Link.** A reference and a rescan component are one object when a dominant transform
   T carries at least half of each onto the other (each component takes its best partner
   only, and their colours must agree), or when they share at least ``overlap_link`` of the
   smaller one's voxels (a small motion, a change in place). Components left with a
   single side are paired by shape too: a "removed" and an "added" component of similar
   size are one moved object when a rigid fit (ICP from a yaw sweep about the vertical
   axis through their centroids) carries one onto the other, and their mean colours
   agree when both scans have colour.
3. **Type.** An object with points on only one side (a side holding less than
   ``side_min_share`` of its points counts as absent) is ``removed`` (reference side
   only) or ``added`` (rescan side only). An object with both sides is ``moved`` when a
   rigid transform - the best of the dominant transforms and the yaw-sweep candidates,
   refined by point-to-point ICP on the object's own points - carries at least
   ``moved_fitness`` of each side within ``icp_distance`` of the other, and moves some
   point by at least ``min_motion``; else, when its two sides overlap, ``changed``
   (non-rigid or unexplained), and when they do not, one ``removed`` and one ``added``. When
   several fits are equally good (a symmetric object), the smallest rotation is taken.
   Points of a moved object that its motion does not explain (farther than twice
   ``icp_distance`` from the other side's changed points once moved) leave it: those the other scan explains
   without motion are static surroundings, the others are split off into objects of their
   own (a moved object touching an added one gives two objects). The motion is fitted and
   scored against all points of both scans around the object (``fit_on_scene``), not only
   the changed ones: after a small move the changed points are slabs, which a half turn or
   a jump explains as well as the true motion; among equally good fits the smallest motion
   is taken.
3b. **Make whole** (``grow_moved``). Moved objects with one motion within ``merge_distance``
   of each other are parts of one object (its front and back after a small move) and are
   merged; each moved object then takes every point of its extent (its footprint-aligned
   box, above the floor) that its motion explains, but no point of another object, and its
   transform is refined by ICP on the whole object.
4. **Observed.** A removed (added) object is kept only when the rescan (reference) covers its
   place: most of its surroundings (``surround_radius``) must be in the other scan
   too (``observed_share``, :func:`observed_share`); where the other scan merely ends, the
   object is unobserved, not gone. Nor is it kept when it is a piece cut out of a surface that
   goes on unchanged (``max_continuation``, :func:`continuation_share`): objects go or come
   whole, and a gap in the other scan (a hole) cuts pieces out of whatever it covers. Nor when
   more than ``max_support_share`` of it is support (:func:`support_mask`, the floor): floor
   revealed where something stood, or a gap in the floor, is no object. A kept one-sided object
   keeps only its points that the other scan does not hold (``trim_one_sided``).
5. **Filter.** Objects with fewer than ``min_points`` points (a moved one: on either side, once
   the floor and the points its motion explains worse than no motion have left it), a
   bounding-box diagonal under ``min_extent``, or thinner than ``min_thickness`` (a flat patch:
   a hole in one scan that the other scan fills) are dropped, and so are objects the other scan explains
   without motion: their *absent share* (the share of their points with no point of the
   other scan within ``absent_distance``, averaged over their sides) is under ``min_absent``.
6. **Score** in [0, 1]: for ``moved``, the mean of the two sides' ICP fitness; for the
   other types, the absent share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .alignment import robust_extent
from .config import ObjectsConfig
from .io import transform_points
from .registration import plausible_motions


@dataclass(frozen=True)
class ObjectSide:
    """An object's points on one side: points (N, 3) m, colors (N, 3) in [0, 1] or None,
    index (N,) indices into that scan's working points."""

    points: np.ndarray
    colors: np.ndarray | None
    index: np.ndarray

    def summary(self) -> dict:
        return {"num_points": int(len(self.points)),
                "centroid": self.points.mean(axis=0).round(4).tolist(),
                "bbox_min": self.points.min(axis=0).round(4).tolist(),
                "bbox_max": self.points.max(axis=0).round(4).tolist()}


@dataclass(frozen=True)
class ChangedObject:
    """One discovered object. ``transform`` (4, 4) carries reference-side points onto the
    rescan-side position (moved objects only, else None)."""

    id: int
    change: str
    score: float
    transform: np.ndarray | None
    reference: ObjectSide | None
    rescan: ObjectSide | None


def voxel_components(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) component id of each (N, 3) point: 26-connected components of occupied voxels."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    key = np.floor(points / voxel).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 3
    flat = (key[:, 0] + 1) * dims[1] * dims[2] + (key[:, 1] + 1) * dims[2] + (key[:, 2] + 1)
    uniq, inv = np.unique(flat, return_inverse=True)
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                off = dx * dims[1] * dims[2] + dy * dims[2] + dz
                if off <= 0:
                    continue
                nb = uniq + off
                pos = np.searchsorted(uniq, nb)
                pos = np.minimum(pos, len(uniq) - 1)
                hit = uniq[pos] == nb
                rows.append(np.flatnonzero(hit))
                cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(len(uniq), len(uniq)))
    _, comp = connected_components(graph, directed=False)
    return comp[inv.ravel()]


def _voxel_keys(points: np.ndarray, voxel: float) -> list:
    return list(map(tuple, np.floor(points / voxel).astype(np.int64)))


MAX_COLOR_DIFFERENCE = 0.12   # largest difference of mean colour (per channel, [0, 1]) of one object's sides


def colours_agree(ref_colors: np.ndarray | None, ia: np.ndarray, res_colors: np.ndarray | None,
                  ib: np.ndarray, tolerance: float = MAX_COLOR_DIFFERENCE) -> bool:
    """Do reference points ``ia`` and rescan points ``ib`` have the same mean colour (every
    channel within ``tolerance``)? True when either scan has no colour."""
    if ref_colors is None or res_colors is None:
        return True
    return bool(np.abs(ref_colors[ia].mean(axis=0) - res_colors[ib].mean(axis=0)).max() <= tolerance)


def _share_within(src: np.ndarray, tree: cKDTree, d: float) -> float:
    if len(src) == 0:
        return 0.0
    dist, _ = tree.query(src, distance_upper_bound=d)
    return float(np.isfinite(dist).mean())


ICP_POINTS = 3000


def _icp(src: np.ndarray, dst: np.ndarray, init: np.ndarray, dist: float, iters: int,
         coarse: bool = True) -> np.ndarray:
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iters)
    # coarse-to-fine: a wide first pass pulls a rough candidate in, the tight one refines
    t = init
    for d in ((3 * dist, dist) if coarse else (dist,)):
        t = o3d.pipelines.registration.registration_icp(a, b, d, t, est, crit).transformation
    return np.asarray(t)


def yaw_candidates(src: np.ndarray, dst: np.ndarray, steps: int = 12) -> list[np.ndarray]:
    """Transforms that rotate ``src`` about the vertical through its centroid and move the
    centroid onto ``dst``'s centroid, at ``steps`` yaw angles."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    out = []
    for k in range(steps):
        a = 2 * np.pi * k / steps
        r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = cd - r @ cs
        out.append(m)
    return out


def fit_rigid(src: np.ndarray, dst: np.ndarray, candidates: list[np.ndarray],
              config: ObjectsConfig, src_scene: np.ndarray | None = None,
              dst_scene: np.ndarray | None = None) -> tuple[np.ndarray | None, float]:
    """Best ICP-refined transform src -> dst from ``candidates``: (matrix, fitness).

    Without scenes, fitness = mean of the shares of src carried within icp_distance of dst
    and of dst carried back within icp_distance of src. With ``src_scene`` / ``dst_scene``
    (all points of each scan around the object, changed or not), src is fitted onto
    dst_scene and fitness = mean of the shares of src carried onto dst_scene and of dst
    carried back onto src_scene: after a small motion the changed points are two slabs (the
    place the object left, the place it took) and the true motion carries each onto the
    object's unchanged body, which the changed points alone do not hold.
    """
    if len(src) < 3 or len(dst) < 3 or not candidates:
        return None, 0.0
    # fits on at most ICP_POINTS points per side (seeded subsample): the object's shape, faster
    rng = np.random.default_rng(0)
    src = src[rng.permutation(len(src))[:ICP_POINTS]]
    dst = dst[rng.permutation(len(dst))[:ICP_POINTS]]
    d = config.icp_distance
    scenes = src_scene is not None and dst_scene is not None
    target = dst_scene if scenes else dst
    tree_d = cKDTree(target)
    tree_back = cKDTree(src_scene) if scenes else None
    # rank the candidates cheaply, refine the best few
    shares = [_share_within(transform_points(m, src), tree_d, 3 * d) for m in candidates]
    order = np.argsort(shares)[::-1]
    rough = [candidates[i] for i in order[:4] if shares[i] >= 0.7 * shares[order[0]]]
    fits = []

    def score(m):
        moved = transform_points(m, src)
        back = (_share_within(transform_points(np.linalg.inv(m), dst), tree_back, d) if scenes
                else _share_within(dst, cKDTree(moved), d))
        return 0.5 * (_share_within(moved, tree_d, d) + back)

    def refine(init):
        m = _icp(src, target, init, d, config.icp_iterations)
        fits.append((score(m), m))

    for init in rough:
        refine(init)
    best = max(fits, key=lambda x: x[0])[1]
    for turn in yaw_candidates(src, src, 4)[1:]:   # the best fit after a quarter / half turn of src
        refine(best @ turn)
    if config.furniture_motions:   # furniture turns about the vertical and stays on the floor
        ok = plausible_motions(np.stack([m for _, m in fits]), np.repeat(src.mean(axis=0)[None], len(fits), axis=0),
                               config.max_tilt_deg, config.max_lift)
        fits = [fit for fit, good in zip(fits, ok) if good]
        if not fits:
            return None, 0.0
    best_fit = max(f for f, _ in fits)
    # several fits are equally good for a symmetric object (a half turn) or a flat part (a
    # slide along its plane): take the smallest motion (mean point displacement) that moves
    # the object at all (min_motion), or the smallest one when none does
    near = []
    for i, (f, m) in enumerate(fits):
        if f >= best_fit - 0.03:
            disp = np.linalg.norm(transform_points(m, src) - src, axis=1)
            near.append((disp.max() < config.min_motion, float(disp.mean()), -f, i))
    f, m = fits[min(near)[3]]
    return m, f


def rotation_angle(m: np.ndarray) -> float:
    """Rotation angle (degrees) of a 4x4 rigid transform."""
    return float(np.degrees(np.arccos(np.clip((np.trace(m[:3, :3]) - 1) / 2, -1, 1))))


class _UnionFind:
    def __init__(self, n: int):
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, i: int, j: int) -> None:
        self.parent[self.find(i)] = self.find(j)


@dataclass(frozen=True)
class ScanGeometry:
    """What step 4 needs of a whole scan besides its points: ``tree`` its cKDTree, ``normals``
    (N, 3) (:func:`estimate_normals`) and ``floor_z`` (N,) m (:func:`floor_height`). It depends on
    that scan alone, so a scene computes the reference's once (:func:`scan_geometry`)."""

    tree: cKDTree
    normals: np.ndarray
    floor_z: np.ndarray


def scan_geometry(points: np.ndarray, tree: cKDTree | None = None) -> ScanGeometry:
    """:class:`ScanGeometry` of the (N, 3) ``points`` (m, z up); ``tree``: their cKDTree if built."""
    return ScanGeometry(cKDTree(points) if tree is None else tree, estimate_normals(points), floor_height(points))


def extract_objects(ref_points: np.ndarray, ref_colors: np.ndarray | None, ref_changed: np.ndarray,
                    res_points: np.ndarray, res_colors: np.ndarray | None, res_changed: np.ndarray,
                    transforms: list[np.ndarray], config: ObjectsConfig | None = None,
                    geometry: tuple[ScanGeometry, ScanGeometry] | None = None) -> list[ChangedObject]:
    """Step 4 (see module docstring).

    ref_points (N_S, 3), ref_changed (N_S,) bool; res_points (N_R, 3), res_changed (N_R,) bool;
    transforms: 4x4 reference -> rescan. ``geometry``: both scans' :class:`ScanGeometry` when
    already made (else made here). Returns objects ordered by size, ids 0..
    """
    config = config or ObjectsConfig()
    ri, si = np.flatnonzero(ref_changed), np.flatnonzero(res_changed)
    a_all, b_all = ref_points[ri], res_points[si]
    if len(ri) + len(si) == 0:
        return []
    # components per side; reference components are 0..na-1, rescan ones na..na+nb-1
    comp_a = voxel_components(a_all, config.voxel_size)
    comp_b = voxel_components(b_all, config.voxel_size)
    if len(a_all) and len(b_all) and transforms:
        # objects touching on one side and apart on the other: split such a component
        # by the partner (and transform) that explains each of its points
        inverses = [np.linalg.inv(t) for t in transforms]
        col_a = ref_colors[ri] if ref_colors is not None else None
        col_b = res_colors[si] if res_colors is not None else None
        comp_b = split_by_partners(b_all, comp_b, a_all, comp_a, list(transforms), config, col_b, col_a)
        comp_a = split_by_partners(a_all, comp_a, b_all, comp_b, inverses, config, col_a, col_b)
    na = int(comp_a.max()) + 1 if len(comp_a) else 0
    comp_b = comp_b + na
    n_comp = na + (int(comp_b.max()) + 1 - na if len(comp_b) else 0)
    uf = _UnionFind(n_comp)
    d = config.icp_distance
    tree_b = cKDTree(b_all) if len(b_all) else None
    tree_a = cKDTree(a_all) if len(a_all) else None
    # link (a) by a dominant transform: T carries at least half of reference component i onto
    # rescan component j and T^-1 half of j back onto i; one partner per component (the best),
    # colours alike when both scans have colour (two similar chairs must not be chained)
    share = {}
    for t in transforms:
        inv = np.linalg.inv(t)
        for c in range(n_comp):
            pts, tree, m, target = ((a_all[comp_a == c], tree_b, t, comp_b) if c < na
                                    else (b_all[comp_b == c], tree_a, inv, comp_a))
            if tree is None or len(pts) < config.min_points:
                continue
            dist, j = tree.query(transform_points(m, pts), distance_upper_bound=d)
            ok = np.isfinite(dist)
            hits = np.bincount(target[j[ok]], minlength=n_comp) / len(pts)
            for other in np.flatnonzero(hits >= 0.5):
                key = (c, int(other)) if c < na else (int(other), c)
                share.setdefault((key, id(t)), [0.0, 0.0])[0 if c < na else 1] = float(hits[other])
    scored = sorted(((min(v), key) for (key, _), v in share.items() if min(v) >= 0.5), reverse=True)
    partnered: set[int] = set()
    for _, (ca, cb) in scored:
        if ca in partnered or cb in partnered:
            continue
        if not colours_agree(ref_colors, ri[comp_a == ca], res_colors, si[comp_b == cb]):
            continue
        partnered.update((ca, cb))
        uf.union(ca, cb)
    # link (b) by overlap: a reference and a rescan component sharing voxels (small motions,
    # non-rigid changes in place)
    if len(a_all) and len(b_all):
        key_a = _voxel_keys(a_all, config.voxel_size)
        key_b = _voxel_keys(b_all, config.voxel_size)
        pairs = {}
        for ka, ca in zip(key_a, comp_a):
            pairs.setdefault(ka, set()).add(int(ca))
        shared: dict[tuple[int, int], int] = {}
        for kb, cb in set(zip(key_b, comp_b.tolist())):
            for ca in pairs.get(kb, ()):
                shared[(ca, cb)] = shared.get((ca, cb), 0) + 1
        nvox = {}
        for keys, comps in ((key_a, comp_a), (key_b, comp_b)):
            for k, c in set(zip(keys, comps.tolist())):
                nvox[c] = nvox.get(c, 0) + 1
        for (ca, cb), n in shared.items():
            if n >= config.overlap_link * min(nvox[ca], nvox[cb]):
                uf.union(ca, cb)
    groups: dict[int, list[int]] = {}
    for c in range(n_comp):
        groups.setdefault(uf.find(c), []).append(c)

    # candidate objects: (reference indices, rescan indices) into the scans
    cands = []
    for members in groups.values():
        ma, mb = np.isin(comp_a, members), np.isin(comp_b, members)
        ia, ib = ri[ma], si[mb]
        total = len(ia) + len(ib)
        if total < config.min_points:
            continue
        if len(ia) < config.side_min_share * total:
            ia = ia[:0]
        if len(ib) < config.side_min_share * total:
            ib = ib[:0]
        cands.append([ia, ib])
    cands = _pair_one_sided(cands, ref_points, res_points, ref_colors, res_colors, config)

    if geometry is None:
        geometry = (scan_geometry(ref_points), scan_geometry(res_points))
    tree_ref, tree_res = geometry[0].tree, geometry[1].tree
    normals = (geometry[0].normals, geometry[1].normals)
    floor_z = (geometry[0].floor_z, geometry[1].floor_z)       # the floor under each point
    low = (support_mask(ref_points, floor_z[0]), support_mask(res_points, floor_z[1]))  # near it
    support = (low[0] & level(normals[0]), low[1] & level(normals[1]))    # each scan's floor itself
    sides: list = [None, None]   # each scan's _SideContext, made when a one-sided object first needs it
    found = []   # [change, score, matrix, reference indices, rescan indices]
    rejected = []   # (side, indices): one-sided candidates that are no whole change
    queue = sorted(cands, key=lambda c: -(len(c[0]) + len(c[1])))
    while queue:
        ia, ib = queue.pop(0)
        if not _substantial(ref_points[ia], res_points[ib], config):
            continue
        a, b = ref_points[ia], res_points[ib]
        change, matrix, score = "changed", None, 0.0
        if len(ia) and len(ib):
            cands_t = list(transforms) + yaw_candidates(a, b)
            m, fit = _fit_pair(a, b, cands_t, config, ref_points, res_points, config.fit_on_scene)
            motion = float(np.linalg.norm(transform_points(m, a) - a, axis=1).max()) if m is not None else 0.0
            if m is not None and fit >= config.moved_fitness and motion >= config.min_motion:
                change, matrix, score = "moved", m, fit
                # points the motion explains stay; points explained only without motion are
                # static surroundings and leave; the rest belong to something else (a touching object)
                onto_b, onto_a = (tree_res, tree_ref) if config.fit_on_scene else (tree_b, tree_a)
                keep_a = onto_b.query(transform_points(m, a), distance_upper_bound=2 * d)[0] < np.inf
                keep_b = onto_a.query(transform_points(np.linalg.inv(m), b), distance_upper_bound=2 * d)[0] < np.inf
                r = config.moved_static_distance   # distance to the other scan at their own place, once
                at_a = tree_res.query(a, distance_upper_bound=max(d, r))[0]
                at_b = tree_ref.query(b, distance_upper_bound=max(d, r))[0]
                static_a, static_b = ~keep_a & (at_a < d), ~keep_b & (at_b < d)
                for rest, side in ((ia[~keep_a & ~static_a], 0), (ib[~keep_b & ~static_b], 1)):
                    pts = (ref_points if side == 0 else res_points)[rest]
                    if len(rest) < config.min_points:
                        continue
                    comp = voxel_components(pts, config.voxel_size)
                    for c in np.unique(comp):
                        part = rest[comp == c]
                        if len(part) >= config.min_points:
                            queue.append([part, ib[:0]] if side == 0 else [ia[:0], part])
                if r > 0:   # what the other scan holds at its own place is the surroundings, not the object
                    keep_a &= ~(at_a < r)
                    keep_b &= ~(at_b < r)
                ia, ib = ia[keep_a], ib[keep_b]
                a, b = ref_points[ia], res_points[ib]
                moved = transform_points(m, a)
                score = 0.5 * (_share_within(moved, cKDTree(b), d) + _share_within(b, cKDTree(moved), d))
        absent = []   # share of each side that the other scan does not explain without motion
        if len(ia):
            absent.append(1 - _share_within(a, tree_res, config.absent_distance))
        if len(ib):
            absent.append(1 - _share_within(b, tree_ref, config.absent_distance))
        if float(np.mean(absent)) < config.min_absent:
            continue   # the other scan has the same surface there: no change
        if change != "moved" and len(ia) and len(ib) and not _overlap(a, b, config):
            # no rigid motion and not in the same place: two things, one gone and one new
            queue.extend([[ia, ib[:0]], [ia[:0], ib]])
            continue
        if change != "moved":
            if len(ia) and not len(ib):
                change = "removed"
            elif len(ib) and not len(ia):
                change = "added"
            if change in ("removed", "added"):
                side = 0 if change == "removed" else 1
                if sides[side] is None:
                    sides[side] = _SideContext(*((ref_points, ref_colors, tree_ref) if side == 0
                                                 else (res_points, res_colors, tree_res)), normals[side], low[side],
                                                 floor_z[side], removal=side == 0)
                if not sides[side].whole_change(ia if side == 0 else ib, (tree_res, tree_ref)[side], config):
                    rejected.append((side, ia if side == 0 else ib))
                    continue
            score = float(np.mean(absent))
        found.append([change, round(float(np.clip(score, 0, 1)), 4), matrix, ia, ib])
    if config.pair_rejected and rejected:
        found = _pair_with_rejected(found, rejected, ref_points, res_points, ref_colors, res_colors, config)
    if config.grow_moved:
        found = _merge_and_grow(found, ref_points, res_points, tree_ref, tree_res, config, support)
    return final_objects(found, ref_points, ref_colors, res_points, res_colors, tree_ref, tree_res, support, config)


def final_objects(found: list, ref_points: np.ndarray, ref_colors: np.ndarray | None, res_points: np.ndarray,
                  res_colors: np.ndarray | None, tree_ref: cKDTree, tree_res: cKDTree,
                  support: tuple[np.ndarray, np.ndarray], config: ObjectsConfig) -> list["ChangedObject"]:
    """The objects of step 4's candidates ``found`` ([change, score, 4x4 or None, reference indices,
    rescan indices] each), trimmed and filtered: the floor leaves every object (``drop_support``;
    ``support`` (N,), (M,) bool per scan), a removed / added one keeps what the other scan does not
    hold (``trim_one_sided``), a moved one loses the points that no motion explains better
    (``trim_moved``, :func:`static_better`) and those that something else of the other scan holds at
    their own place (``held_distance``, :func:`held_by_others`); every one loses its specks, points
    with no other of its points near (``isolated_distance``, :func:`isolated`). An object left with fewer than ``min_points`` points
    is dropped, and so is a moved one left with fewer than ``min_points`` on either side: both
    scans must still hold what moved. tree_ref / tree_res: the scans' cKDTrees."""
    objects = []
    for change, score, matrix, ia, ib in found:
        if config.drop_support:   # the floor an object stands on is not part of it
            ia, ib = ia[~support[0][ia]], ib[~support[1][ib]]
        if config.trim_one_sided and change in ("removed", "added"):
            # what is gone (new) is what the other scan does not hold; the rest (the wall behind,
            # a neighbour's edge that step 3 took along) is still there
            if change == "removed":
                ia = ia[~np.isfinite(tree_res.query(ref_points[ia], distance_upper_bound=config.absent_distance)[0])]
            else:
                ib = ib[~np.isfinite(tree_ref.query(res_points[ib], distance_upper_bound=config.absent_distance)[0])]
        inv = np.linalg.inv(matrix) if change == "moved" else None
        if config.trim_moved > 0 and change == "moved":
            ia = ia[~static_better(ref_points[ia], matrix, tree_res, config)]
            ib = ib[~static_better(res_points[ib], inv, tree_ref, config)]
        if config.held_distance > 0 and change == "moved" and len(ia) and len(ib):
            # what something that stayed holds at its own place is that thing's, not the object's
            held_a = held_by_others(ref_points[ia], ib, tree_res, len(res_points), matrix, config)
            held_b = held_by_others(res_points[ib], ia, tree_ref, len(ref_points), inv, config)
            if held_a.mean() <= config.held_max_share:
                ia = ia[~held_a]
            if held_b.mean() <= config.held_max_share:
                ib = ib[~held_b]
        if config.isolated_distance > 0:   # specks: no other point of the object near
            ia = ia[~isolated(ref_points[ia], config.isolated_distance)]
            ib = ib[~isolated(res_points[ib], config.isolated_distance)]
        if len(ia) + len(ib) < config.min_points:
            continue
        if change == "moved" and min(len(ia), len(ib)) < config.min_points:
            continue   # a move both scans no longer hold (the floor or the trim took one side)
        side_a = ObjectSide(ref_points[ia], ref_colors[ia] if ref_colors is not None else None, ia) if len(ia) else None
        side_b = ObjectSide(res_points[ib], res_colors[ib] if res_colors is not None else None, ib) if len(ib) else None
        objects.append(ChangedObject(len(objects), change, score, matrix, side_a, side_b))
    return objects


def static_better(points: np.ndarray, m: np.ndarray, other_tree: cKDTree, config: ObjectsConfig) -> np.ndarray:
    """(N,) bool: the points (N, 3) of one side of a moved object that are better explained without
    motion than by its motion ``m`` (4x4, this side -> the other): ``m`` carries them farther than
    ``trim_moved`` (m) from the other scan (``other_tree``, its cKDTree), and the other scan holds a
    point at their own place nearer than ``trim_moved_ratio`` times that distance."""
    if not len(points):
        return np.zeros(0, dtype=bool)
    d_motion = other_tree.query(transform_points(m, points))[0]
    d_static = other_tree.query(points)[0]
    return (d_motion > config.trim_moved) & (d_static < config.trim_moved_ratio * d_motion)


def isolated(points: np.ndarray, distance: float) -> np.ndarray:
    """(N,) bool: the points (N, 3) m with no other of them within ``distance`` (m)."""
    if len(points) < 2:
        return np.zeros(len(points), dtype=bool)
    return ~np.isfinite(cKDTree(points).query(points, k=2, distance_upper_bound=distance)[0][:, 1])


HELD_NEIGHBOURS = 8   # nearest points of the other scan looked at per point by held_by_others


def held_by_others(points: np.ndarray, own: np.ndarray, other_tree: cKDTree, n_other: int, m: np.ndarray,
                   config: ObjectsConfig) -> np.ndarray:
    """(N,) bool: the points (N, 3) m of one side of a moved object that the other scan holds at
    their own place with something that is not the object: the nearest of their
    ``HELD_NEIGHBOURS`` nearest points of the other scan (``other_tree``, ``n_other`` points) that
    is not one of ``own`` (indices into the other scan: the object's own other side, which may
    stand where it stood, turned in place) lies within ``held_distance``, or within
    ``held_far_distance`` and no farther than the object's motion ``m`` (4x4, this side -> the
    other) carries the point from the other scan."""
    if not len(points):
        return np.zeros(0, dtype=bool)
    reach = max(config.held_distance, config.held_far_distance)
    d, j = other_tree.query(points, k=HELD_NEIGHBOURS, distance_upper_bound=reach, workers=-1)
    is_own = np.zeros(n_other + 1, dtype=bool)   # j == n_other: no neighbour within reach
    is_own[own] = True
    d = np.where(np.isfinite(d) & ~is_own[j], d, np.inf).min(axis=1)
    held = d < config.held_distance
    far = np.flatnonzero(~held & np.isfinite(d))
    if len(far):
        carried = other_tree.query(transform_points(m, points[far]), workers=-1)[0]
        held[far[d[far] <= carried]] = True
    return held


def observed_share(points: np.ndarray, tree: cKDTree, other_tree: cKDTree, index: np.ndarray,
                   config: ObjectsConfig) -> float:
    """Share of a one-sided object's surroundings that the other scan also holds.

    An object found on one side only is gone (or new) only where the other scan covers the
    place; where the other scan merely ends (part of the room unscanned, a gap in coverage)
    it says nothing. The surroundings are this side's other points within ``surround_radius``
    (m) of the object's points ``points[index]`` (the floor around it, the wall behind); the
    share of them with a point of the other scan within ``absent_distance`` is returned (1.0
    when the object has no surroundings). points (N, 3) with its cKDTree ``tree``;
    other_tree: the other scan's cKDTree.
    """
    sub = points[index][:: max(1, len(index) // 2000)]
    near = tree.query_ball_point(sub, config.surround_radius)
    ring = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near])) if len(near) else index[:0]
    ring = np.setdiff1d(ring, index, assume_unique=True)
    if not len(ring):
        return 1.0
    d, _ = other_tree.query(points[ring], distance_upper_bound=config.absent_distance)
    return float(np.isfinite(d).mean())


SUPPORT_CELL = 0.5     # m: the xy grid on which the local support (floor) height is taken
SUPPORT_BAND = 0.05    # m: points this close above the local support height are support


SUPPORT_WINDOW = 5     # cells: a cell's floor is at most SUPPORT_RISE above the lowest cell this near
SUPPORT_RISE = 0.1     # m
SUPPORT_STEP = 0.05    # m: ...unless it continues a floor cell beside it within this height (a warped floor)


def floor_height(points: np.ndarray) -> np.ndarray:
    """(N,) the height (m, z up) of the floor under each point.

    Per ``SUPPORT_CELL`` xy cell, the cell's 3rd-percentile height; where that lies more than
    ``SUPPORT_RISE`` above the lowest cell within ``SUPPORT_WINDOW`` cells (a cell covered by a
    sofa seat or a bed, whose floor is never seen), the floor there is that lowest height, unless
    the cell continues the floor: its height within ``SUPPORT_STEP`` of a floor cell beside it
    (8-neighbours, grown from the cells within the rise; :func:`_floor_continued`). Real floors vary
    by a few centimetres over a room (some by 30 cm); a single lowest point does not model them,
    and a reconstruction's warped floor rises by 10-15 cm over a metre or two (scene0001_01),
    gradually, where a seat or a bed stands up from the floor at once.
    """
    from scipy.ndimage import minimum_filter
    cell = np.floor(points[:, :2] / SUPPORT_CELL).astype(np.int64)
    cell -= cell.min(axis=0)
    shape = cell.max(axis=0) + 1
    flat = cell[:, 0] * shape[1] + cell[:, 1]
    order = np.lexsort((points[:, 2], flat))
    uniq, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
    grid = np.full(shape[0] * shape[1], np.inf)
    grid[uniq] = points[order[starts + (0.03 * (counts - 1)).astype(np.int64)], 2]
    grid = grid.reshape(shape)
    lowest = minimum_filter(grid, size=SUPPORT_WINDOW, mode="constant", cval=np.inf)
    seen = _floor_continued(grid, grid <= lowest + SUPPORT_RISE, SUPPORT_STEP)
    floor = np.where(seen, grid, lowest).ravel()
    return floor[flat]


def _floor_continued(grid: np.ndarray, floor: np.ndarray, step: float) -> np.ndarray:
    """(H, W) bool: the ``floor`` cells of the (H, W) height ``grid`` (m, ``inf`` where a cell is
    empty), grown into every cell whose height lies within ``step`` (m) of a floor cell beside it
    (8-neighbours), until none is added."""
    floor = floor & np.isfinite(grid)
    h, w = grid.shape
    heights = np.pad(grid, 1, constant_values=np.inf)
    while True:
        beside = np.pad(floor, 1, constant_values=False)
        grow = np.zeros_like(floor)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if dx or dy:
                    nb = (slice(1 + dx, 1 + dx + h), slice(1 + dy, 1 + dy + w))
                    with np.errstate(invalid="ignore"):   # inf - inf beside empty cells
                        grow |= beside[nb] & (np.abs(grid - heights[nb]) <= step)
        grow &= ~floor & np.isfinite(grid)
        if not grow.any():
            return floor
        floor |= grow


def support_mask(points: np.ndarray, floor_z: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: points near the floor (z up), within ``SUPPORT_BAND`` of :func:`floor_height`
    (the floor, and the lowest few centimetres of what stands on it). floor_z (N,) m: that
    floor height, when already computed."""
    return np.abs(points[:, 2] - (floor_height(points) if floor_z is None else floor_z)) < SUPPORT_BAND


def level(normals: np.ndarray) -> np.ndarray:
    """(N,) bool: a level surface (normal within 45 degrees of the vertical) at each of the (N, 3)
    normals: with :func:`support_mask`, the floor itself and not the sides of what stands on it."""
    return np.abs(normals[:, 2]) > 0.7


def estimate_normals(points: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals by PCA of each point's 16 nearest neighbours (Open3D), unoriented."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    return np.asarray(pcd.normals)


BASE_CELL = 0.1    # m: the footprint grid of :meth:`_SideContext.base_observed`
BASE_BELOW = 0.1   # m: the band around an object's lowest point in which the other scan shows its base
BASE_ABOVE = 0.05
REVEAL_SEEN = 0.95  # share of a removed object's footprint cells under which the reference holds its base: it hid nothing

CONTINUATION_COLOUR = 0.1   # largest colour difference (per channel, [0, 1]) across a continuing surface


class _SideContext:
    """One scan for :meth:`whole_change`: points (N, 3) m, colors (N, 3) in [0, 1] or None, tree
    its cKDTree, normals (N, 3) (:func:`estimate_normals`), support (N,) bool: near the floor
    (:func:`support_mask`), floor_z (N,) m: :func:`floor_height` of ``points`` if already known;
    removal: this is the reference (its one-sided objects are removed ones, :meth:`reveals`)."""

    def __init__(self, points: np.ndarray, colors: np.ndarray | None, tree: cKDTree, normals: np.ndarray,
                 support: np.ndarray, floor_z: np.ndarray | None = None, removal: bool = False):
        self.points, self.colors, self.tree, self.normals, self.support = points, colors, tree, normals, support
        self.removal = removal
        self.present: np.ndarray | None = None   # points the other scan holds too, made when first needed
        self.floor_z = floor_z   # (N,) the floor under each point (:func:`floor_height`); None: made when needed
        self.support_index: np.ndarray | None = None   # np.flatnonzero(support), made when first needed
        sample = points[:: max(1, len(points) // 5000)]
        self.spacing = float(np.median(tree.query(sample, k=2)[0][:, 1]))

    def whole_change(self, index: np.ndarray, other_tree: cKDTree, config: ObjectsConfig) -> bool:
        """Is the one-sided object ``points[index]`` something gone (or new) as a whole, seen by the
        other scan? Not when the other scan does not cover its place (``observed_share``), when it
        is mostly support (``max_support_share``), when the floor around it is missing from the other
        scan too (``floor_observed_share``), when it is a piece cut out of a surface that goes on
        unchanged (``max_continuation``), when it stands on nothing (``max_rest_height``,
        :meth:`rests`), when the other scan does not show what it stood on (``base_observed_share``,
        :meth:`base_observed`), or, for a removed object, when the rescan shows nothing that it hid
        (``min_revealed_cells``, :meth:`reveals`). other_tree: the other scan's cKDTree."""
        if config.observed_share > 0 and observed_share(self.points, self.tree, other_tree, index, config) < config.observed_share:
            return False   # the other scan does not cover the place: unobserved, not gone / new
        if self.support[index].mean() > config.max_support_share:
            return False   # mostly floor: floor revealed where something stood, or a gap in it
        if config.floor_observed_share > 0 and self.floor_observed(index, other_tree, config) < config.floor_observed_share:
            return False   # the floor around it is missing too: a gap in coverage, not a change
        if config.max_continuation < 1 and self.continuation(index, other_tree, config) > config.max_continuation:
            return False   # a piece cut out of a surface that is still there: a gap, not a change
        if config.max_rest_height > 0 and not self.rests(index, other_tree, config):
            return False   # it stands on nothing: a piece a hole cut out of something higher up
        if config.base_observed_share > 0 and self.base_observed(index, other_tree) < config.base_observed_share:
            return False   # the surface it stood on is missing from the other scan too: a gap in coverage
        if self.removal and config.min_revealed_cells > 0 and not self.reveals(index, other_tree, config):
            return False   # the rescan holds only what the reference held: less of the place, not a thing gone
        return True

    def _footprint(self, index: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(lowest z, unique footprint cell keys, grid origin, grid span) of ``points[index]``
        on the ``BASE_CELL`` xy grid."""
        pts = self.points[index]
        key = np.floor(pts[:, :2] / BASE_CELL).astype(np.int64)
        lo = key.min(axis=0)
        key -= lo
        span = key.max(axis=0) + 1
        return float(pts[:, 2].min()), np.unique(key[:, 0] * span[1] + key[:, 1]), lo, span

    @staticmethod
    def _base_band(points: np.ndarray, bottom: float, lo: np.ndarray, span: np.ndarray):
        """(indices into ``points`` (M, 3), their footprint cell keys): the points from ``BASE_BELOW``
        below to ``BASE_ABOVE`` above ``bottom`` inside the footprint grid [lo, lo + span)."""
        band = np.flatnonzero((points[:, 2] >= bottom - BASE_BELOW) & (points[:, 2] <= bottom + BASE_ABOVE))
        okey = np.floor(points[band, :2] / BASE_CELL).astype(np.int64) - lo
        inside = np.all((okey >= 0) & (okey < span), axis=1)
        return band[inside], okey[inside, 0] * span[1] + okey[inside, 1]

    def reveals(self, index: np.ndarray, other_tree: cKDTree, config: ObjectsConfig) -> bool:
        """Does the rescan show something the removed object ``points[index]`` hid? In at least
        ``min_revealed_cells`` of its footprint's ``BASE_CELL`` xy cells (z up; all of them when it
        has fewer) the rescan holds a point near its base (``BASE_BELOW`` below to ``BASE_ABOVE``
        above its lowest point) that the reference does not (none within ``absent_distance``): the
        floor or desk top under it, in view once it is gone. Where the rescan merely lacks the place
        (a hole in its coverage), what it holds there the reference held too. An object under which
        the reference holds that surface already (its other points near the base in at least
        ``REVEAL_SEEN`` of the footprint's cells: a complete model, or points sampled from one) hid
        nothing, and passes."""
        bottom, cells, lo, span = self._footprint(index)
        held, held_keys = self._base_band(self.points, bottom, lo, span)
        if np.isin(cells, held_keys[~np.isin(held, index)]).mean() >= REVEAL_SEEN:
            return True
        band, keys = self._base_band(other_tree.data, bottom, lo, span)
        inside = np.isin(keys, cells)
        band, keys = band[inside], keys[inside]
        if len(band):
            new = ~np.isfinite(self.tree.query(other_tree.data[band], distance_upper_bound=config.absent_distance)[0])
            keys = keys[new]
        return len(np.unique(keys)) >= min(config.min_revealed_cells, len(cells))

    def base_observed(self, index: np.ndarray, other_tree: cKDTree) -> float:
        """Share of the one-sided object's footprint (``BASE_CELL`` xy cells of ``points[index]``, z up)
        in which the other scan has a point from ``BASE_BELOW`` below to ``BASE_ABOVE`` above the
        object's lowest point: the floor (or the desk top) it stood on, in view once it is gone, and
        in view before it came. A gap in the other scan's coverage takes that surface with it."""
        bottom, cells, lo, span = self._footprint(index)
        return float(np.isin(cells, self._base_band(other_tree.data, bottom, lo, span)[1]).mean())

    def rests(self, index: np.ndarray, other_tree: cKDTree, config: ObjectsConfig) -> bool:
        """Does the one-sided object ``points[index]`` stand on something? Its lowest point is at
        most ``max_rest_height`` above the floor under it (:func:`floor_height`), or its lowest
        points (within 3 cm of the lowest) have, for at least half of them, a level surface that the
        other scan holds too (within ``absent_distance``) up to 10 cm below them, within 10 cm
        sideways (a monitor on a desk)."""
        if self.floor_z is None:
            self.floor_z = floor_height(self.points)
        pts = self.points[index]
        above = pts[:, 2] - self.floor_z[index]
        if above.min() <= config.max_rest_height:
            return True
        self._present(other_tree, config)
        mine = np.zeros(len(self.points), dtype=bool)
        mine[index] = True
        bottom = pts[above <= above.min() + 0.03]
        bottom = bottom[:: max(1, len(bottom) // 200)]
        held = 0
        for b, near in zip(bottom, self.tree.query_ball_point(bottom, 0.1)):
            near = np.asarray(near, dtype=np.int64)
            near = near[~mine[near] & self.present[near]]
            dz = b[2] - self.points[near, 2]
            near = near[(dz >= 0) & (dz <= 0.1)]
            held += bool(len(near) and level(self.normals[near]).any())
        return held >= 0.5 * len(bottom)

    def floor_observed(self, index: np.ndarray, other_tree: cKDTree, config: ObjectsConfig) -> float:
        """Share of the floor (support points) within ``floor_radius`` of the object ``points[index]``,
        its own points left out, that the other scan holds too (within ``absent_distance``); 1.0 when
        fewer than ``floor_min_points`` floor points lie that near."""
        self._present(other_tree, config)
        sub = self.points[index][:: max(1, len(index) // 1000)]
        r = config.floor_radius
        if self.support_index is None:
            self.support_index = np.flatnonzero(self.support)
        # the support points within r of a point of ``sub``: those in its bounding box grown by r,
        # each tested against its nearest point of ``sub`` (the set a ball query per point of
        # ``sub`` gives, without gathering every ball)
        cand = self.support_index
        pts = self.points[cand]
        box = np.all((pts >= sub.min(axis=0) - r) & (pts <= sub.max(axis=0) + r), axis=1)
        cand, pts = cand[box], pts[box]
        d = cKDTree(sub).query(pts, distance_upper_bound=np.nextafter(r, np.inf))[0] if len(cand) else np.zeros(0)
        ring = np.setdiff1d(cand[d <= r], index)
        if len(ring) < config.floor_min_points:
            return 1.0
        return float(self.present[ring].mean())

    def _present(self, other_tree: cKDTree, config: ObjectsConfig) -> None:
        if self.present is None:
            self.present = np.isfinite(other_tree.query(self.points, distance_upper_bound=config.absent_distance,
                                                         workers=-1)[0])

    def continuation(self, index: np.ndarray, other_tree: cKDTree, config: ObjectsConfig) -> float:
        """Share of a one-sided object's contact with what the other scan still holds that is the
        same surface going on (:func:`continuation_share`)."""
        self._present(other_tree, config)
        return continuation_share(self.points, self.normals, self.colors, self.tree, self.support,
                                  self.present, index, 2.5 * self.spacing, max(0.01, 0.5 * self.spacing))


def continuation_share(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None, tree: cKDTree,
                       support: np.ndarray, present: np.ndarray, index: np.ndarray, contact: float,
                       offset: float) -> float:
    """How much of a one-sided object's edge is a cut through a surface that goes on unchanged.

    Objects go or come whole. A removed chair touches unchanged points only where it stood (the
    floor, its support) or leaned (a wall, a neighbour: another surface, at an angle, a gap or
    another colour). A piece that a gap in the other scan cut out of a sofa (a hole) touches the
    rest of the sofa along the whole cut, and there the surface simply goes on: same plane
    (offset along the normal under ``offset`` m), same orientation (normals within 37 degrees),
    same colour (every channel within ``CONTINUATION_COLOUR``). Of the object's points
    ``points[index]`` that have a point within ``contact`` (m) that the other scan holds too
    (``present``: what is still there; the part of a removed object that step 1 did not flag is
    not), the share that have one on which their surface goes on (support points excluded) is
    returned; 0 when none touches. points, normals (N, 3); colors (N, 3) or None; tree: cKDTree
    of points; support, present (N,) bool.
    """
    mine = np.zeros(len(points), dtype=bool)
    mine[index] = True
    touching = going_on = 0
    for i, near in zip(index, tree.query_ball_point(points[index], contact)):
        near = np.asarray(near, dtype=np.int64)
        near = near[~mine[near] & present[near]]
        if not len(near):
            continue
        touching += 1
        near = near[~support[near]]
        if not len(near):
            continue
        same = (np.abs((points[i] - points[near]) @ normals[i]) < offset) & (np.abs(normals[near] @ normals[i]) > 0.8)
        if colors is not None:
            same &= np.abs(colors[near] - colors[i]).max(axis=1) < CONTINUATION_COLOUR
        going_on += bool(same.any())
    return going_on / touching if touching else 0.0


def _pair_with_rejected(found: list, rejected: list, ref_points: np.ndarray, res_points: np.ndarray,
                        ref_colors: np.ndarray | None, res_colors: np.ndarray | None, config: ObjectsConfig) -> list:
    """A removed (added) object that is a moved object's one side, its other side a part of a
    larger candidate that was no whole change (``rejected``: (side, indices)).

    After a short move out of a group (a chair slid from under a table) the old place's changed
    points form one component with the neighbour's flagged edge; that component is no whole
    removal, so the new place is left alone as "added". Each one-sided object in ``found`` is
    fitted into every rejected candidate of the other side whose centroid lies within
    ``pair_radius`` (m): turns about the vertical at 30 deg steps, its centroid put on points of
    the candidate, the best refined by ICP onto the candidate. When at least ``pair_share`` of
    the object lands within ``icp_distance`` of the candidate, it is moved: its other side is
    the candidate's points it lands on (within 2 ``icp_distance``; the neighbours' edges it grazes
    leave later by ``trim_moved``). Returns the new ``found``.
    """
    d = config.icp_distance
    rng = np.random.default_rng(0)
    out = []
    for obj in found:
        change, side = obj[0], (0 if obj[0] == "removed" else 1)
        if change not in ("removed", "added"):
            out.append(obj)
            continue
        own_pts = (ref_points, res_points)[side][obj[3] if side == 0 else obj[4]]
        src = own_pts[rng.permutation(len(own_pts))[:ICP_POINTS // 3]]
        best = None
        for other_side, idx in rejected:
            if other_side == side or len(idx) < config.min_points:
                continue
            cand = (ref_points, res_points)[other_side][idx]
            if np.linalg.norm(cand.mean(axis=0) - own_pts.mean(axis=0)) > config.pair_radius:
                continue
            tree = cKDTree(cand)
            keys = np.floor(cand / 0.1).astype(np.int64)   # the candidate's points on a 10 cm grid as centres
            _, first = np.unique(keys, axis=0, return_index=True)
            centres = cand[first][:: max(1, len(first) // 60)]
            seeds = []
            c0 = src.mean(axis=0)
            for turn in yaw_candidates(src, src, 12):
                for c in centres:
                    m = turn.copy()
                    m[:3, 3] += np.array([c[0] - c0[0], c[1] - c0[1], 0.0])
                    seeds.append(m)
            shares = [_share_within(transform_points(m, src), tree, 2 * d) for m in seeds]
            for k in np.argsort(shares)[::-1][:4]:
                m = _icp(src, cand, seeds[k], d, config.icp_iterations)
                if config.furniture_motions and not plausible_motions(m[None], c0[None], config.max_tilt_deg,
                                                                      config.max_lift)[0]:
                    continue
                share = _share_within(transform_points(m, src), tree, d)
                if share < config.pair_share or (best is not None and share <= best[0]):
                    continue
                # the part it lands on is its match: alike in size and colour, and carried back onto it
                landed = idx[cKDTree(transform_points(m, own_pts)).query(cand, distance_upper_bound=2 * d)[0] < np.inf]
                if not 0.5 <= len(landed) / len(own_pts) <= 2.0:
                    continue
                own_idx = obj[3] if side == 0 else obj[4]
                if not colours_agree(*((ref_colors, own_idx, res_colors, landed) if side == 0
                                       else (ref_colors, landed, res_colors, own_idx))):
                    continue
                back = _share_within(transform_points(np.linalg.inv(m), (ref_points, res_points)[other_side][landed]),
                                     cKDTree(own_pts), d)
                if back < config.moved_fitness:
                    continue
                best = (share, m, landed)
        if best is None:
            out.append(obj)
            continue
        share, m, landed = best
        motion = m if side == 0 else np.linalg.inv(m)   # reference -> rescan
        ia, ib = (obj[3], landed) if side == 0 else (landed, obj[4])
        out.append(["moved", round(float(share), 4), motion, np.sort(ia), np.sort(ib)])
    return out


def _merge_and_grow(found: list, ref_points: np.ndarray, res_points: np.ndarray, tree_ref: cKDTree,
                    tree_res: cKDTree, config: ObjectsConfig, support: tuple[np.ndarray, np.ndarray]) -> list:
    """Moved objects made whole: parts with one motion merged, then grown (:func:`_grow_moved`).

    After a small move an object's changed points are separate parts (the slab it left and
    the face it now covers at the back, the same at the front). Two moved objects whose
    motions agree (within 2 ``icp_distance`` on their points) and whose points lie within
    ``merge_distance`` of each other on either side are one object (the first one's motion); each
    moved object then grows over its extent. A point two objects claim stays with the first.
    found : [change, score, matrix, reference indices, rescan indices] per object, largest first;
    support : (N_S,), (N_R,) bool floor masks (growth never takes the floor).
    """
    d = config.icp_distance
    merged: list = []
    for obj in found:
        twin = None
        if obj[0] == "moved":
            twin = next((o for o in merged if o[0] == "moved" and _same_motion(o, obj, ref_points, res_points, config)),
                        None)
        if twin is not None:
            twin[3], twin[4] = np.union1d(twin[3], obj[3]), np.union1d(twin[4], obj[4])
        else:
            merged.append(list(obj))
    # growth takes no point another object holds before growing (a touching neighbour)
    owner_a, owner_b = np.full(len(ref_points), -1), np.full(len(res_points), -1)
    for k, obj in enumerate(merged):
        owner_a[obj[3][owner_a[obj[3]] < 0]] = k
        owner_b[obj[4][owner_b[obj[4]] < 0]] = k
    for k, obj in enumerate(merged):
        if obj[0] == "moved":
            if config.trim_seeds:   # the growth box is the object's own, not its neighbours'
                sa = obj[3][~static_better(ref_points[obj[3]], obj[2], tree_res, config)]
                sb = obj[4][~static_better(res_points[obj[4]], np.linalg.inv(obj[2]), tree_ref, config)]
                if min(len(sa), len(sb)) >= config.min_points:
                    obj[3], obj[4] = sa, sb
            ia, ib = _grow_moved(obj[3], obj[4], obj[2], ref_points, res_points, tree_ref, tree_res, config, support)
            ia, ib = ia[(owner_a[ia] < 0) | (owner_a[ia] == k)], ib[(owner_b[ib] < 0) | (owner_b[ib] == k)]
            if len(ia) >= 3 and len(ib) >= 3:   # the whole object pins its motion down better
                sub_a = ref_points[ia][:: max(1, len(ia) // ICP_POINTS)]
                sub_b = res_points[ib][:: max(1, len(ib) // ICP_POINTS)]
                refined = _icp(sub_a, sub_b, obj[2], d, config.icp_iterations, coarse=False)
                if not config.furniture_motions or plausible_motions(
                        refined[None], sub_a.mean(axis=0)[None], config.max_tilt_deg, config.max_lift)[0]:
                    obj[2] = refined   # (a refinement that tilts the object is no furniture motion)
            obj[3], obj[4] = ia, ib
        owner_a[obj[3][owner_a[obj[3]] < 0]] = k
        owner_b[obj[4][owner_b[obj[4]] < 0]] = k
        obj[3], obj[4] = obj[3][owner_a[obj[3]] == k], obj[4][owner_b[obj[4]] == k]
    return [o for o in merged if len(o[3]) + len(o[4]) >= config.min_points]


def _same_motion(first: list, other: list, ref_points: np.ndarray, res_points: np.ndarray,
                 config: ObjectsConfig) -> bool:
    """Do two found moved objects [change, score, matrix, ia, ib] move their points alike (within
    2 ``icp_distance``) and lie within ``merge_distance`` of each other (either side)?"""
    sides = [(ref_points[first[3]], ref_points[other[3]]), (res_points[first[4]], res_points[other[4]])]
    near = any(len(p) and len(q) and cKDTree(p).query(q[:: max(1, len(q) // 2000)])[0].min() <= config.merge_distance
               for p, q in sides)
    if not near:
        return False
    pts = np.concatenate([ref_points[first[3]], ref_points[other[3]]])
    pts = pts[:: max(1, len(pts) // 2000)]
    gap = np.linalg.norm(transform_points(first[2], pts) - transform_points(other[2], pts), axis=1)
    return bool(gap.max() <= 2 * config.icp_distance)


def _fit_pair(a: np.ndarray, b: np.ndarray, candidates: list[np.ndarray], config: ObjectsConfig,
              ref_points: np.ndarray, res_points: np.ndarray, on_scene: bool) -> tuple[np.ndarray | None, float]:
    """:func:`fit_rigid` of ``a`` (reference side) onto ``b`` (rescan side); with ``on_scene``
    fitted and scored against both scans within 3 ``icp_distance`` of their joint bounding box."""
    if not on_scene:
        return fit_rigid(a, b, candidates, config)
    d = config.icp_distance
    lo = np.minimum(a.min(axis=0), b.min(axis=0)) - 3 * d
    hi = np.maximum(a.max(axis=0), b.max(axis=0)) + 3 * d
    return fit_rigid(a, b, candidates, config, _crop(ref_points, lo, hi), _crop(res_points, lo, hi))


def _crop(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, limit: int = 4 * ICP_POINTS) -> np.ndarray:
    """The points inside the box [lo, hi], at most ``limit`` of them (a seeded subsample)."""
    inside = points[np.all((points >= lo) & (points <= hi), axis=1)]
    if len(inside) > limit:
        inside = inside[np.random.default_rng(0).permutation(len(inside))[:limit]]
    return inside


def _grow_moved(ia: np.ndarray, ib: np.ndarray, m: np.ndarray, ref_points: np.ndarray, res_points: np.ndarray,
                tree_ref: cKDTree, tree_res: cKDTree, config: ObjectsConfig,
                support: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A moved object's sides grown by the points of its extent that its motion explains.

    After a small motion most of an object lies where it lay before: those points are
    consistent with no motion too, so step 3 leaves them static and the object is found as
    two slabs, so the object grows. Its extent in the reference frame is the bounding box of its
    reference side and its rescan side moved back by ``m^-1``; every reference point inside it
    (1 cm margin) that ``m`` carries within ``icp_distance`` of the rescan joins the reference
    side, and likewise for the rescan side; floor points (``support``, :func:`support_mask`) never
    join: a motion along the floor carries the floor onto the floor. A move whose changed points
    were most of the object already (the box grows it by less than ``grow_hull_gain``: a turn in
    place) takes only the points within ``grow_hull_margin`` of the convex hull of its points: its
    box also holds what stands beside it. A move whose extent where it stands (its reference side
    and its rescan side carried back, moved by ``m``) overlaps its extent where it stood by less
    than ``grow_min_overlap`` of the smaller one (plan-view bounding boxes) does not grow: it left
    its old place, both its places are changed whole, and growth would only take in neighbours.
    ia, ib : indices into ref_points (N_S, 3) / res_points (N_R, 3); m : 4x4 reference -> rescan.
    Returns the grown (ia, ib), sorted.
    """
    inv = np.linalg.inv(m)
    share = place_overlap(ia, ib, m, ref_points, res_points) if len(ia) and len(ib) else 1.0
    if share < config.grow_min_overlap:
        return np.sort(ia), np.sort(ib)
    sides = _box_growth(ia, ib, m, inv, ref_points, res_points, tree_ref, tree_res, config, support)
    if config.grow_hull_margin > 0 and (sum(len(np.union1d(own, add)) for own, add, _, _ in sides)
                                        < config.grow_hull_gain * (len(ia) + len(ib))):
        # the changed points were most of the object already (a turn in place, not the two slabs of
        # a small move, which the box grows to several times their size): what the box adds is
        # mostly what stands beside the object, and growth keeps to the convex hull of its points
        sides = [(own, add[_in_hull(body, pts[add], config.grow_hull_margin)], body, box)
                 for (own, add, body, box), pts in zip(sides, (ref_points, res_points))]
    if config.grow_link > 0:   # what growth adds must join the object, not merely lie in its box
        sides = [(own, add[_joined(pts[own], pts[add], pts[box], max(config.grow_link, 2 * _spacing(pts[box])))],
                  body, box)
                 for (own, add, body, box), pts in zip(sides, (ref_points, res_points))]
    return np.union1d(sides[0][0], sides[0][1]), np.union1d(sides[1][0], sides[1][1])


def place_overlap(ia: np.ndarray, ib: np.ndarray, m: np.ndarray, ref_points: np.ndarray,
                  res_points: np.ndarray) -> float:
    """Share of the smaller plan-view box that a moved object's extent where it stood (its
    reference side ``ref_points[ia]`` and its rescan side ``res_points[ib]`` carried back by
    m^-1) and that extent where it stands (moved by ``m``, 4x4 reference -> rescan) have in
    common: 0 for a move clear of its old place, near 1 for a turn in place."""
    ext = np.concatenate([ref_points[ia], transform_points(np.linalg.inv(m), res_points[ib])])
    old, new = ext[:, :2], transform_points(m, ext)[:, :2]
    lo = np.maximum(old.min(axis=0), new.min(axis=0))
    hi = np.minimum(old.max(axis=0), new.max(axis=0))
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    area = min(float(np.prod(old.max(axis=0) - old.min(axis=0))), float(np.prod(new.max(axis=0) - new.min(axis=0))))
    return inter / max(area, 1e-12)


def _spacing(points: np.ndarray) -> float:
    """Median distance (m) from a point of ``points`` (N, 3) to its nearest other point (0 if N < 2)."""
    if len(points) < 2:
        return 0.0
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


def _joined(own: np.ndarray, add: np.ndarray, via: np.ndarray, link: float) -> np.ndarray:
    """(A,) bool: the points ``add`` (A, 3) that a chain of points, each within ``link`` (m) of the
    next, joins to a point of ``own`` (O, 3); the chain may pass through ``add`` and ``via`` (V, 3)
    (the points of the object's box that are not floor: the parts of it that its motion does not
    carry onto the other scan join what it does to its changed points)."""
    if not len(add) or not len(own):
        return np.zeros(len(add), dtype=bool)
    pts = np.concatenate([own, add, via])
    pairs = cKDTree(pts).query_pairs(link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    _, label = connected_components(graph, directed=False)
    return np.isin(label[len(own):len(own) + len(add)], label[:len(own)])


def _box_growth(ia: np.ndarray, ib: np.ndarray, m: np.ndarray, inv: np.ndarray, ref_points: np.ndarray,
                res_points: np.ndarray, tree_ref: cKDTree, tree_res: cKDTree, config: ObjectsConfig,
                support: tuple[np.ndarray, np.ndarray] | None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`_grow_moved`'s growth within the box of the object's extent (``inv`` = m^-1): per side
    (reference, rescan), (its indices, the indices the box adds, the object's points in that
    side's frame (its own side and the other side carried over), (K, 3), and the indices of every
    point in the box but the floor)."""
    d, margin = config.icp_distance, 0.01
    out = []
    floors = support if support is not None else (np.zeros(len(ref_points), bool), np.zeros(len(res_points), bool))
    for own, other, pts, opts, t, back, tree_own, tree_other, floor in (
            (ia, ib, ref_points, res_points, m, inv, tree_ref, tree_res, floors[0]),
            (ib, ia, res_points, ref_points, inv, m, tree_res, tree_ref, floors[1])):
        if not len(own) or not len(other):
            out.append((own, own[:0], pts[own], own[:0]))
            continue
        both = np.concatenate([pts[own], transform_points(back, opts[other])])
        # the box is aligned with the footprint (footprint_axes) and starts 2 cm above the
        # object's lowest point (the floor it stands on is not part of it)
        xy = both[:, :2] - both[:, :2].mean(axis=0)
        frame = np.eye(3)
        frame[:2, :2] = footprint_axes(xy, config.grow_min_area_box)
        local = both @ frame.T
        lo, hi = local.min(axis=0) - margin, local.max(axis=0) + margin
        lo[2] += margin + 0.02
        centre_l, half = (lo + hi) / 2, (hi - lo) / 2
        centre = frame.T @ centre_l
        near = np.asarray(tree_own.query_ball_point(centre, float(np.linalg.norm(half))), dtype=np.int64)
        inside = near[np.all(np.abs(pts[near] @ frame.T - centre_l) <= half, axis=1)]
        inside = inside[~floor[inside]]
        ok = tree_other.query(transform_points(t, pts[inside]), distance_upper_bound=d)[0] < np.inf
        out.append((own, inside[ok], both, inside))
    return out


def footprint_axes(xy: np.ndarray, min_area: bool = True) -> np.ndarray:
    """(2, 2) rows: the plan-view axes of a footprint ``xy`` (N, 2, m), for a box around it.

    With ``min_area`` the sides of the smallest-area rectangle that holds the points (one side
    lies on an edge of their convex hull, so the hull's edge directions are tried); otherwise
    the principal axes of the points, which for a near-square footprint can lie far off its
    sides (a chair: 19 deg off, a box a third larger in area)."""
    if min_area and len(xy) >= 3:
        try:
            hull = xy[ConvexHull(xy).vertices]
        except QhullError:
            hull = None
        if hull is not None:
            edges = np.roll(hull, -1, axis=0) - hull
            angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
            c, s = np.cos(angles), np.sin(angles)
            u = hull[None, :, 0] * c[:, None] + hull[None, :, 1] * s[:, None]      # (A, H) along each side
            v = -hull[None, :, 0] * s[:, None] + hull[None, :, 1] * c[:, None]     # and across it
            best = int(np.argmin(np.ptp(u, axis=1) * np.ptp(v, axis=1)))
            return np.array([[c[best], s[best]], [-s[best], c[best]]])
    _, _, axes = np.linalg.svd(xy[:: max(1, len(xy) // 5000)], full_matrices=False)
    return axes


def _in_hull(body: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """(P,) bool: ``points`` (P, 3) within ``margin`` (m) of the convex hull of ``body`` (B, 3) or
    inside it; all True when the hull is degenerate (flat or too few points)."""
    if len(points) == 0 or len(body) < 5:
        return np.ones(len(points), dtype=bool)
    try:
        hull = ConvexHull(body[:: max(1, len(body) // 4000)])
    except QhullError:
        return np.ones(len(points), dtype=bool)
    # facet planes n.x + c <= 0 inside (unit outward normals)
    return np.all(points @ hull.equations[:, :3].T + hull.equations[:, 3] <= margin, axis=1)


def split_by_partners(points: np.ndarray, comp: np.ndarray, other: np.ndarray, other_comp: np.ndarray,
                      to_this_side: list[np.ndarray], config: ObjectsConfig, colors: np.ndarray | None = None,
                      other_colors: np.ndarray | None = None) -> np.ndarray:
    """Split components of one side that several components of the other side land on.

    Several objects that moved apart in one scan may touch in the other and form one
    component there. For every component ``o`` of the other side and every transform ``T``
    (4x4, other side -> this side), ``T`` carries ``o`` onto a component ``c`` of this side
    when at least half of ``o``'s points land within ``icp_distance`` of ``c`` (and, when
    both sides have colours (N, 3) / (M, 3), the points landed on have ``o``'s mean colour:
    a wrong transform carrying another object there does not count). A component
    that two or more other-side components land on (by the same or different transforms) is
    split: each of its points goes to the landed partner nearest to it, when within
    ``icp_distance``; the points no partner explains go with their nearest explained point.
    The split is kept only when at least two parts have ``min_points`` points and the
    partners explain at least half of the component.

    points (N, 3), comp (N,) int labels 0..; other (M, 3), other_comp (M,) int labels.
    Returns (N,) int labels 0.. (a refinement of ``comp``).
    """
    d = config.icp_distance
    if not len(points) or not len(other):
        return comp
    tree = cKDTree(points)
    n_comp = int(comp.max()) + 1
    landings: dict[int, dict[int, list[np.ndarray]]] = {}   # this-side component -> partner -> landed points
    for o in np.unique(other_comp):
        idx_o = np.flatnonzero(other_comp == o)
        if len(idx_o) < config.min_points:
            continue
        for t in to_this_side:
            moved = transform_points(t, other[idx_o])
            dist, j = tree.query(moved, distance_upper_bound=d)
            ok = np.isfinite(dist)
            hits = np.bincount(comp[j[ok]], minlength=n_comp) / len(idx_o)
            for c in np.flatnonzero(hits >= 0.5):
                landed = j[ok][comp[j[ok]] == c]
                if colours_agree(other_colors, idx_o, colors, landed):
                    landings.setdefault(int(c), {}).setdefault(int(o), []).append(moved)
    out = comp.copy()
    next_label = n_comp
    for c, partners in landings.items():
        if len(partners) < 2:      # one partner (by one or more transforms): nothing to split
            continue
        idx = np.flatnonzero(comp == c)
        pts = points[idx]
        parts = [np.concatenate(sets) for sets in partners.values()]
        dist = np.stack([cKDTree(p).query(pts, distance_upper_bound=d)[0] for p in parts])
        label = np.argmin(dist, axis=0)
        explained = np.isfinite(dist.min(axis=0))
        if explained.sum() < 0.5 * len(idx):
            continue
        counts = np.bincount(label[explained], minlength=len(parts))
        if (counts >= config.min_points).sum() < 2:
            continue
        if not explained.all():   # the rest goes with its nearest explained point
            _, near = cKDTree(pts[explained]).query(pts[~explained])
            label[~explained] = label[explained][near]
        for k in np.unique(label)[1:]:
            out[idx[label == k]] = next_label
            next_label += 1
    _, out = np.unique(out, return_inverse=True)
    return out.astype(comp.dtype, copy=False)


def _overlap(a: np.ndarray, b: np.ndarray, config: ObjectsConfig) -> bool:
    """Do the two sides occupy the same place (shared voxels >= overlap_link of the smaller)?"""
    va, vb = set(_voxel_keys(a, config.voxel_size)), set(_voxel_keys(b, config.voxel_size))
    return len(va & vb) >= config.overlap_link * min(len(va), len(vb))


def _substantial(a: np.ndarray, b: np.ndarray, config: ObjectsConfig) -> bool:
    """Enough points, a large enough extent, and not a flat patch (a hole filled in one scan)."""
    pts = np.concatenate([a, b])
    if len(pts) < config.min_points:
        return False
    if np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)) < config.min_extent:
        return False
    centred = pts - pts.mean(axis=0)
    axis = np.linalg.svd(centred[:: max(1, len(pts) // 5000)], full_matrices=False)[2][-1]
    lo, hi = np.percentile(centred @ axis, [2, 98])
    return bool(hi - lo >= config.min_thickness)


def _pair_one_sided(cands: list, ref_points: np.ndarray, res_points: np.ndarray,
                    ref_colors: np.ndarray | None, res_colors: np.ndarray | None,
                    config: ObjectsConfig, max_pairs: int = 400, max_color_difference: float = MAX_COLOR_DIFFERENCE) -> list:
    """Merge a reference-only and a rescan-only candidate that one rigid motion relates
    (similar size, similar mean colour when both scans have colour, and a rigid fit).

    Where the two places overlap in plan view (a turn in place, a short move), the changed
    points are the slabs the object left and took, which no motion carries onto each other:
    with ``fit_on_scene`` the fit is then scored against both scans around them, as a
    two-sided candidate's is (a real table turned 25 deg in place: fitness 0.59 on its slabs,
    0.94 on the scene)."""
    removed = [i for i, (ia, ib) in enumerate(cands) if len(ia) and not len(ib)]
    added = [i for i, (ia, ib) in enumerate(cands) if len(ib) and not len(ia)]
    if not removed or not added or len(removed) * len(added) > max_pairs:
        return cands

    def extent(points: np.ndarray) -> float:   # a few stray points do not make it larger
        if config.pair_robust_extent:
            return robust_extent(points)
        return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    extents = {j: extent(res_points[cands[j][1]]) for j in added}
    scored = []
    for i in removed:
        a = ref_points[cands[i][0]]
        ea = extent(a)
        for j in added:
            b = res_points[cands[j][1]]
            eb = extents[j]
            ratio = len(a) / len(b)
            if not (0.5 <= ratio <= 2.0 and 0.7 <= ea / max(eb, 1e-6) <= 1.4):
                continue
            if not colours_agree(ref_colors, cands[i][0], res_colors, cands[j][1], max_color_difference):
                continue
            overlap = np.all(np.maximum(a.min(axis=0), b.min(axis=0))[:2] < np.minimum(a.max(axis=0), b.max(axis=0))[:2])
            m, fit = _fit_pair(a, b, yaw_candidates(a, b), config, ref_points, res_points,
                               config.fit_on_scene and overlap)
            if m is not None and fit >= config.moved_fitness:
                scored.append((fit, i, j))
    used, out_pairs = set(), []
    for fit, i, j in sorted(scored, reverse=True):
        if i in used or j in used:
            continue
        used.update((i, j))
        out_pairs.append([cands[i][0], cands[j][1]])
    return [c for k, c in enumerate(cands) if k not in used] + out_pairs
