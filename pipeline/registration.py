"""Step 2: dominant rigid transforms from descriptor matches.

1. At most ``max_keypoints`` points per side (a seeded uniform subsample bounds the cost of
   exact matching), then nearest neighbours in descriptor space (FAISS, exact L2) from reference to rescan,
   and back; with ``mutual`` only pairs that are each other's nearest neighbour survive
   (the released code's check compares an index with itself and never filters).
2. Static filter: matches whose endpoints are closer than ``static_distance`` (m) are
   static background and dropped.
3. Iterative RANSAC: fit a rigid transform (3-point samples, half of them spatially
   local, Kabsch), remove its inliers
   (residual below ``inlier_distance``), repeat. The loop stops when fewer than 3 matches
   remain, when the best model of a round has fewer than ``min_inliers`` inliers, or after
   ``max_rounds`` rounds: it always ends.
   With ``furniture_motions`` (default), a hypothesis that tilts the vertical or lifts its
   points is ruled out before it is scored (:func:`plausible_motions`): furniture stays on
   the floor, and on real scans such models are chance fits.
4. The ``top_k`` transforms with most inliers are kept.

A descriptor that is not rotation invariant (the DGCNN) describes the rescan several times,
turned about the vertical; each turn is matched and static-filtered on its own and the
union of the matches enters the RANSAC (``views_b`` of :func:`dominant_transforms`).

Transforms map reference coordinates to rescan coordinates (both in the reference frame
after the optional alignment): ``T @ [p, 1]`` is where a reference point p went.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import faiss
import numpy as np
from scipy.spatial import cKDTree

from .config import RegistrationConfig
from .io import transform_points


@dataclass(frozen=True)
class RigidTransform:
    """A 4x4 transform (reference -> rescan) with the RANSAC inliers that support it.

    ``inlier_index`` (optional): the supporting correspondences, (inliers,) indices into the
    correspondences given to :func:`iterative_ransac`, or - from :func:`dominant_transforms` -
    (inliers, 2) pairs (i, j) of indices into ``points_a`` / ``points_b``.
    """

    matrix: np.ndarray
    inliers: int
    inlier_index: np.ndarray | None = field(default=None, compare=False, repr=False)


def nearest_neighbours(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q,) index of each query's nearest database row (exact L2 on float32, FAISS)."""
    index = faiss.IndexFlatL2(database.shape[1])
    index.add(np.ascontiguousarray(database, dtype=np.float32))
    _, idx = index.search(np.ascontiguousarray(queries, dtype=np.float32), 1)
    return idx[:, 0].astype(np.int64)


def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, mutual: bool = True) -> np.ndarray:
    """(K, 2) pairs (i in a, j in b) of nearest neighbours; with ``mutual``, i is also j's NN."""
    if len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    ab = nearest_neighbours(desc_a, desc_b)
    pairs = np.stack([np.arange(len(desc_a)), ab], axis=1)
    if mutual:
        ba = nearest_neighbours(desc_b, desc_a)
        pairs = pairs[ba[ab] == np.arange(len(desc_a))]
    return pairs


def static_filter(points_a: np.ndarray, points_b: np.ndarray, pairs: np.ndarray,
                  static_distance: float) -> np.ndarray:
    """Drop pairs whose endpoints lie closer than ``static_distance`` (m)."""
    if len(pairs) == 0:
        return pairs
    d = np.linalg.norm(points_a[pairs[:, 0]] - points_b[pairs[:, 1]], axis=1)
    return pairs[d >= static_distance]


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transforms mapping src onto dst.

    src, dst : (..., M, 3) corresponding points; returns (..., 4, 4) (det +1 rotations).
    """
    cs, cd = src.mean(axis=-2, keepdims=True), dst.mean(axis=-2, keepdims=True)
    h = np.swapaxes(src - cs, -1, -2) @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    fix = np.ones(h.shape[:-2] + (3,))
    fix[..., 2] = np.where(d == 0, 1.0, d)
    r = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    t = cd[..., 0, :] - (r @ cs[..., 0, :, None])[..., 0]
    out = np.zeros(h.shape[:-2] + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _count_inliers(ts: np.ndarray, src32: np.ndarray, dst32: np.ndarray, d2: np.float32) -> np.ndarray:
    """(m,) inliers of m hypotheses (m, 4, 4) over correspondences (K, 3): one GEMM for all,
    resid[k, i] = R_i src_k + t_i - dst_k."""
    k, m = len(src32), len(ts)
    rot = ts[:, :3, :3].transpose(2, 0, 1).reshape(3, 3 * m).astype(np.float32)
    resid = (src32 @ rot).reshape(k, m, 3)
    resid += ts[None, :, :3, 3].astype(np.float32)
    resid -= dst32[:, None, :]
    return (np.einsum("kmi,kmi->km", resid, resid) < d2).sum(axis=0)


def _triples(k: int, m: int, rng: np.random.Generator, neighbours: np.ndarray | None = None) -> np.ndarray:
    """(m, 3) random index triples of distinct indices in [0, k). With ``neighbours`` (K, n)
    (each correspondence's nearest correspondences in source space), half of the triples
    are local: a random first index and two of its neighbours (NAPSAC-style sampling; an
    object's correct matches lie close together, so local triples are far more often all
    inliers when the object holds only a few percent of the matches)."""
    out = rng.integers(0, k, size=(m, 3))
    if neighbours is not None and neighbours.shape[1] >= 2:
        half = m // 2
        cols = np.argsort(rng.random((half, neighbours.shape[1])), axis=1)[:, :2]
        out[:half, 1:] = np.take_along_axis(neighbours[out[:half, 0]], cols, axis=1)
    bad = (out[:, 0] == out[:, 1]) | (out[:, 0] == out[:, 2]) | (out[:, 1] == out[:, 2])
    while bad.any():
        out[bad] = rng.integers(0, k, size=(int(bad.sum()), 3))
        bad = (out[:, 0] == out[:, 1]) | (out[:, 0] == out[:, 2]) | (out[:, 1] == out[:, 2])
    return out


def plausible_motions(ts: np.ndarray, centres: np.ndarray, max_tilt_deg: float, max_lift: float) -> np.ndarray:
    """(m,) bool: which of the transforms ts (m, 4, 4) move furniture as furniture moves.

    A piece of furniture stands on the floor before and after: its motion turns it about the
    vertical (z up) and keeps its height. A transform whose rotation tilts the vertical by more
    than ``max_tilt_deg`` degrees, or that lifts ``centres`` (m, 3) (the points it moves, e.g.
    a RANSAC sample's centroid) by more than ``max_lift`` m up or down, is implausible: on real
    scans such models come from chance matches (a seat onto a table top, a wall onto a door).
    """
    tilt = np.degrees(np.arccos(np.clip(ts[:, 2, 2], -1.0, 1.0)))
    lift = np.einsum("mj,mj->m", ts[:, 2, :3], centres) + ts[:, 2, 3] - centres[:, 2]
    return (tilt <= max_tilt_deg) & (np.abs(lift) <= max_lift)


def ransac_rigid(src: np.ndarray, dst: np.ndarray, inlier_distance: float, iterations: int,
                 rng: np.random.Generator, batch: int = 500, preview: int = 1024,
                 prior=None) -> tuple[np.ndarray, np.ndarray]:
    """One RANSAC fit over correspondences src[i] <-> dst[i] ((K, 3) each, K >= 3).

    Hypotheses come from 3-point Kabsch fits, ``batch`` at a time, half of them from
    spatially local triples (see :func:`_triples`). With more than
    ``preview`` correspondences, each batch is first scored on a fixed random subset of
    ``preview`` of them and only its best 3 are scored on all. At most ``iterations``
    hypotheses, fewer once the best inlier ratio w makes log(0.001) / log(1 - w^3) samples
    enough. ``prior(ts, centres) -> (m,) bool`` (optional, e.g. :func:`plausible_motions`) rules
    hypotheses out before they are scored (``centres``: their samples' source centroids).
    Returns the 4x4 transform refitted on its inliers and the (K,) inlier mask (all False
    when no hypothesis passes the prior).
    """
    k = len(src)
    best_count, best_t = -1, np.eye(4)
    done, needed = 0, iterations
    src32, dst32, d2 = src.astype(np.float32), dst.astype(np.float32), np.float32(inlier_distance ** 2)
    sub = rng.choice(k, preview, replace=False) if k > preview else None
    neighbours = None
    if k > 8:
        _, neighbours = cKDTree(src).query(src, k=min(33, k))
        neighbours = neighbours[:, 1:]
    while done < min(iterations, needed):
        m = min(batch, iterations - done)
        done += m
        samples = _triples(k, m, rng, neighbours)
        ts = kabsch(src[samples], dst[samples])                     # (m, 4, 4)
        if prior is not None:
            ts = ts[prior(ts, src[samples].mean(axis=1))]
            if not len(ts):
                continue
        if sub is not None:
            top = np.argsort(_count_inliers(ts, src32[sub], dst32[sub], d2))[-3:]
            ts = ts[top]
        counts = _count_inliers(ts, src32, dst32, d2)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best_t = int(counts[j]), ts[j]
            # adaptive stop: enough samples for one all-inlier triple with probability 0.999
            w = best_count / k
            if w >= 1.0:
                needed = 0
            elif w > 0:
                needed = int(np.ceil(np.log(1e-3) / np.log1p(-w ** 3)))
    if best_count < 0:
        return best_t, np.zeros(k, dtype=bool)
    inl = np.linalg.norm(transform_points(best_t, src) - dst, axis=1) < inlier_distance
    if inl.sum() >= 3:
        refit = kabsch(src[inl], dst[inl])
        inl2 = np.linalg.norm(transform_points(refit, src) - dst, axis=1) < inlier_distance
        ok = prior is None or bool(prior(refit[None], src[inl].mean(axis=0)[None])[0])
        if ok and inl2.sum() >= inl.sum():
            best_t, inl = refit, inl2
    return best_t, inl


def iterative_ransac(src: np.ndarray, dst: np.ndarray, config: RegistrationConfig | None = None,
                     prior=None) -> list[RigidTransform]:
    """Dominant transforms of correspondences src[i] -> dst[i], most inliers first, top-k
    (``prior``: see :func:`ransac_rigid`)."""
    config = config or RegistrationConfig()
    rng = np.random.default_rng(config.seed)
    remaining = np.arange(len(src))
    found: list[RigidTransform] = []
    for _ in range(config.max_rounds):
        if len(remaining) < 3:
            break
        t, inl = ransac_rigid(src[remaining], dst[remaining], config.inlier_distance,
                              config.ransac_iterations, rng, prior=prior)
        if inl.sum() < config.min_inliers:
            break
        found.append(RigidTransform(t, int(inl.sum()), remaining[inl]))
        remaining = remaining[~inl]
    found.sort(key=lambda r: -r.inliers)
    return found[:config.top_k]


def _keypoints(n: int, most: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of at most ``most`` of ``n`` points (a seeded uniform subsample)."""
    if n <= most:
        return np.arange(n)
    return np.sort(rng.choice(n, most, replace=False))


def dominant_transforms(points_a: np.ndarray, desc_a: np.ndarray, points_b: np.ndarray,
                        desc_b: np.ndarray, config: RegistrationConfig | None = None,
                        views_b: np.ndarray | None = None) -> tuple[list[RigidTransform], dict]:
    """Step 2 end to end: match, filter, iterative RANSAC. Returns transforms and counts.

    points_a (Na, 3), desc_a (Na, D); points_b (Nb, 3), desc_b (Nb, D). With ``views_b``
    (V, 4, 4), desc_b is (V, Nb, D): row v holds the descriptors of points_b moved by
    views_b[v] (e.g. turned copies for a descriptor that is not rotation invariant). Each
    view is matched on its own, its static filter compares points_a with the moved points_b
    (a match whose ends coincide in that view is background seen through the view's own
    motion), and the union of the surviving pairs enters the RANSAC on the unmoved points.
    With ``furniture_motions``, only motions that turn about the vertical and keep the height
    are hypotheses (:func:`plausible_motions`).
    """
    config = config or RegistrationConfig()
    rng = np.random.default_rng(config.seed)
    if views_b is None:
        desc_b, views_b = desc_b[None], np.eye(4)[None]
    if len(views_b) != len(desc_b):
        raise ValueError(f"views_b has {len(views_b)} views, desc_b {len(desc_b)}")
    ia = _keypoints(len(desc_a), config.max_keypoints, rng)
    ib = _keypoints(len(points_b), config.max_keypoints, rng)
    kept, n_matches = [], 0
    for view, d_b in zip(views_b, desc_b):
        pairs = match_descriptors(desc_a[ia], d_b[ib], config.mutual)
        pairs = np.stack([ia[pairs[:, 0]], ib[pairs[:, 1]]], axis=1) if len(pairs) else pairs
        n_matches += len(pairs)
        kept.append(static_filter(points_a, transform_points(view, points_b), pairs, config.static_distance))
    pairs = np.unique(np.concatenate(kept), axis=0) if len(kept) > 1 else kept[0]
    every = config.model_copy(update={"top_k": config.max_rounds}) if config.refine else config
    prior = None
    if config.furniture_motions:
        def prior(ts, centres):
            return plausible_motions(ts, centres, config.max_tilt_deg, config.max_lift)
    transforms = iterative_ransac(points_a[pairs[:, 0]], points_b[pairs[:, 1]], every, prior) if len(pairs) else []
    transforms = [replace(t, inlier_index=pairs[t.inlier_index]) for t in transforms]
    if config.refine and transforms:
        transforms = refine_transforms(points_a, points_b, transforms, points_a, points_b,
                                       radius=config.refine_radius, distance=config.refine_distance)
        transforms = merge_duplicates(transforms, points_a, config.inlier_distance)[:config.top_k]
    return transforms, {"matches": n_matches, "non_static_matches": int(len(pairs))}


def merge_duplicates(transforms: list[RigidTransform], points_a: np.ndarray, tolerance: float) -> list[RigidTransform]:
    """Transforms that move each other's support alike merged into one, most inliers first.

    A transform is a copy of an earlier (larger) one when, on its own support points
    (``points_a[inlier_index[:, 0]]``), the two move them less than ``tolerance`` (m) apart
    on average; its inliers are then added to the earlier one's.
    """
    kept: list[RigidTransform] = []
    for t in sorted(transforms, key=lambda r: -r.inliers):
        sup = points_a[t.inlier_index[:, 0]] if t.inlier_index is not None and len(t.inlier_index) else None
        for k, other in enumerate(kept):
            if sup is not None and np.linalg.norm(
                    transform_points(t.matrix, sup) - transform_points(other.matrix, sup), axis=1).mean() < tolerance:
                idx = other.inlier_index if t.inlier_index is None else np.concatenate([other.inlier_index, t.inlier_index])
                kept[k] = replace(other, inliers=other.inliers + t.inliers, inlier_index=idx)
                break
        else:
            kept.append(t)
    return sorted(kept, key=lambda r: -r.inliers)


def refine_transforms(points_a: np.ndarray, points_b: np.ndarray, transforms: list[RigidTransform],
                      support_a: np.ndarray, support_b: np.ndarray, radius: float = 0.15,
                      distance: float = 0.03) -> list[RigidTransform]:
    """Each transform refined by point-to-point ICP on the scan points around its RANSAC
    support (``support_a`` / ``support_b``: the matched points; the transform's
    ``inlier_index`` pairs index them): points_a within ``radius`` of its inliers onto points_b
    within ``radius`` of theirs, correspondences 2x then 1x ``distance``. A refined transform
    replaces the RANSAC one only when it carries more of those points within ``distance``."""
    import open3d as o3d
    out = []
    tree_a, tree_b = cKDTree(points_a), cKDTree(points_b)
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
    for t in transforms:
        if t.inlier_index is None or len(t.inlier_index) < 3:
            out.append(t)
            continue
        ia = np.unique(np.concatenate(tree_a.query_ball_point(support_a[t.inlier_index[:, 0]], radius)).astype(np.int64))
        ib = np.unique(np.concatenate(tree_b.query_ball_point(support_b[t.inlier_index[:, 1]], radius)).astype(np.int64))
        if len(ia) < 10 or len(ib) < 10:
            out.append(t)
            continue
        a, b = points_a[ia], points_b[ib]
        pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
        pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
        m = t.matrix
        for d in (2 * distance, distance):
            m = np.asarray(o3d.pipelines.registration.registration_icp(pa, pb, d, m, est, crit).transformation)
        tb = cKDTree(b)

        def fit(mat):
            return float(np.isfinite(tb.query(a @ mat[:3, :3].T + mat[:3, 3], distance_upper_bound=distance)[0]).mean())

        out.append(replace(t, matrix=m) if fit(m) > fit(t.matrix) else t)
    return out
