"""The alignment stage: bring the rescan into the reference's frame before step 1.

A revisit is captured in a new session with a new origin (an AR device starts a new world
frame; ScanNet's rescans of one room are turned by 90 or 180 degrees against each other),
while the method assumes aligned scans and names residual misalignment its main failure.
This stage, run right after loading (and after a given ``--rescan-to-reference``, which it
starts from), finds the rigid 4x4 ``M`` (rescan -> reference) that lines the scans up on
their static majority:

``off``
    nothing is moved (the overlap is still measured and reported).
``refine``
    robust point-to-plane ICP (Open3D, Tukey kernel) from the current pose, twice (coarse,
    then fine correspondence distance). The Tukey kernel gives zero weight to residuals
    beyond its width, so moved furniture does not pull the fit. Then the *polish*: the fine
    distance once more with a kernel as wide as the coarse distance, so that every surface
    within reach counts by its area, not only the closest-fitting ones, on the rescan points
    whose normals lie near one of the reference's dominant normal directions (a room's floor and
    wall directions: its structure; clutter and rounded furniture mostly not), :func:`_polish_source`
    (on the real revisits the structure RMS comes closer to the best rigid fit of the labelled
    structure: 3.12 -> 2.93 cm on the pair furthest from it). A refinement that moves no
    point of the scan by more than ``keep_motion``, or that does not lower the truncated
    point-to-plane cost (residuals capped at ``tight_distance``) of the current pose, is not
    applied: scans that already agree within noise keep the identity exactly.
``auto`` (default)
    the coarse ICP from the current pose; when it reaches ``agree_overlap`` with a
    correction of at most ``agree_motion`` / ``agree_rotation_deg`` at the rescan's centroid,
    the scans already agree: the fine ICP runs and its pose is kept as in ``refine`` (cheap:
    a few ICP runs on 5 cm voxels; the coarse runs on ``screen_points`` against the reference
    on 10 cm voxels). Otherwise a global search the changes cannot fool: both
    scans are levelled by their up directions (:func:`estimate_up`; the reference's up is also
    tried for the rescan when the two differ, :func:`_up_candidates`), yaw hypotheses come from
    the dominant wall directions of each (a room's walls give its yaw modulo 90 degrees), the
    translation of each hypothesis from the peak of the 3D cross-correlation of the two
    occupancy grids (FFT); the best distinct hypotheses (and Open3D's FPFH + RANSAC when they
    are unclear, :func:`_needs_fallback`) are screened by one coarse ICP each, the one with the
    largest overlap wins (the current pose wins within ``prefer_margin``) and is refined (fine
    run, polish).

Overlap is the share of one scan's voxel points on surfaces that are not horizontal (walls,
furniture sides: a floor overlaps under any slide along it) with a point of the other within
``overlap_distance``, the larger of the two shares (a partial rescan lies wholly inside its
reference); :func:`overlap_share`. Too little overlap to trust raises :class:`InputError`
``alignment_failed``; extents and spacings that differ by a factor near 10, 100 or 1000 raise
``units_mismatch`` (:func:`check_units`).

All lengths are metres, angles degrees; point arrays are (N, 3) float64; matrices (4, 4)
act on column vectors (``p' = M[:3, :3] p + M[:3, 3]``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .config import AlignmentConfig
from .errors import InputError

_REG = o3d.pipelines.registration


@dataclass
class Alignment:
    """What the stage found.

    matrix : (4, 4) rescan -> reference, the one applied (identity when nothing moved).
    mode : the configured mode; method : what produced ``matrix`` ("identity", "icp",
        "structure+icp", "fpfh-ransac+icp", "off").
    fitness : share of the ICP's rescan points (a subsample of its voxel points) with a
        reference point within the fine ICP distance (half ``icp_distance``) after alignment
        (Open3D's fitness); inlier_rmse_m : RMS point-to-point distance of those
        correspondences (m).
    overlap : see the module docstring; confidence : in [0, 1], how far the overlap is above
        ``min_overlap`` towards ``agree_overlap`` (1 at or above it), times the margin over the
        second-best global hypothesis when one ran (1 - its overlap / the best's, scaled so
        that a margin of 0.25 or more counts fully).
    up_reference : :class:`UpEstimate` of the reference (always estimated); up_rescan : the
        rescan's, in its own frame (only when the global search ran, else None).
    seconds : time the stage took; candidates : (method, overlap) of every pose compared;
    search_seconds : time of the global search within it (None when it did not run).
    """

    matrix: np.ndarray
    mode: str
    method: str
    fitness: float
    inlier_rmse_m: float
    overlap: float
    confidence: float
    up_reference: "UpEstimate | None" = None
    up_rescan: "UpEstimate | None" = None
    seconds: float = 0.0
    candidates: list = field(default_factory=list)
    search_seconds: float | None = None

    def to_dict(self) -> dict:
        """``inputs.alignment`` of result.json (matrix row-major)."""
        return {"mode": self.mode, "method": self.method,
                "matrix": np.round(self.matrix, 6).tolist(),
                "fitness": round(float(self.fitness), 4), "inlier_rmse_m": round(float(self.inlier_rmse_m), 4),
                "overlap": round(float(self.overlap), 4), "confidence": round(float(self.confidence), 4)}


# ----------------------------------------------------------------------------------------------
# units


def robust_extent(points: np.ndarray) -> float:
    """Diagonal (m) of the 2nd-98th percentile box of (N, 3) points: the scene's size
    without stray points."""
    lo, hi = np.percentile(points, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo))


def unit_spacing(spacing: float, vertices: np.ndarray | None = None, triangles: np.ndarray | None = None) -> float:
    """The scan's spacing in its file's units, for the units check: a mesh's median triangle
    edge length (its working points are sampled at the configured spacing whatever the units,
    so their spacing says nothing about them), else the point spacing ``spacing``.
    vertices (V, 3), triangles (F, 3) int."""
    if vertices is None or triangles is None or len(triangles) == 0:
        return float(spacing)
    tri = triangles[:: max(1, len(triangles) // 20000)]
    edges = np.linalg.norm(vertices[tri[:, 0]] - vertices[tri[:, 1]], axis=1)
    edges = edges[edges > 0]
    return float(np.median(edges)) if len(edges) else float(spacing)


def check_units(ref_points: np.ndarray, res_points: np.ndarray, ref_spacing: float, res_spacing: float,
                cfg: AlignmentConfig) -> None:
    """Raise ``units_mismatch`` when the rescan looks like it is in other units than the reference.

    Both the robust extent ratio (rescan / reference) and the point-spacing ratio must lie
    within a factor ``units_tolerance`` of one of 10, 100, 1000 (or their inverses): a rescan in
    centimetres against a reference in metres is 100 times larger with 100 times the spacing
    (before thinning; the loader thins both to one voxel, so the spacing ratio of working points
    is only required to point the same way, by more than a factor 3). A partial rescan
    (smaller extent, same spacing) never matches.

    ref_points, res_points : (N, 3), (M, 3) working points; ref_spacing, res_spacing : their
    spacings in the files' units (:func:`unit_spacing`).
    """
    e_ref, e_res = robust_extent(ref_points), robust_extent(res_points)
    if e_ref <= 0 or e_res <= 0:
        return
    ratio = e_res / e_ref
    spacing_ratio = res_spacing / max(ref_spacing, 1e-12)
    for factor in (10.0, 100.0, 1000.0):
        for r, word in ((factor, "larger"), (1.0 / factor, "smaller")):
            if abs(np.log(ratio / r)) <= np.log(cfg.units_tolerance) and \
                    (spacing_ratio > 3.0 if r > 1 else spacing_ratio < 1.0 / 3.0):
                unit = {10.0: "decimetres", 100.0: "centimetres", 1000.0: "millimetres"}[factor]
                hint = (f"the rescan looks like {unit} against a reference in metres" if r > 1
                        else f"the reference looks like {unit} against a rescan in metres")
                raise InputError(
                    f"alignment: the rescan's extent is {ratio:.3g} times the reference's ({e_res:.3g} vs "
                    f"{e_ref:.3g}); {hint}: likely factor {factor:.0f}, convert both scans to metres",
                    "units_mismatch")


# ----------------------------------------------------------------------------------------------
# working clouds


def voxel_cloud(points: np.ndarray, voxel: float, max_points: int, normal_radius: float,
                seed: int = 0, normals: bool = True) -> o3d.geometry.PointCloud:
    """Open3D cloud of (N, 3) points thinned on a ``voxel`` (m) grid (then a seeded random
    subsample down to ``max_points``), with PCA normals over ``normal_radius`` (m) unless
    ``normals`` is False."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pcd = pcd.voxel_down_sample(voxel)
    n = len(pcd.points)
    if n > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False))
        pcd = pcd.select_by_index(idx.tolist())
    if normals:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=20))
    return pcd


def pca_normals(tree: cKDTree, points: np.ndarray, query: np.ndarray, radius: float, k: int = 20) -> np.ndarray:
    """Unit normals (Q, 3) at the (Q, 3) ``query`` points from their at most ``k`` nearest of the
    (N, 3) ``points`` (in ``tree``) within ``radius`` (m): the covariance's smallest eigenvector, as
    Open3D's hybrid search gives, sign arbitrary; +z where fewer than 3 neighbours. For a subset
    of a scan's points it is 4 times cheaper than Open3D's normals of the whole scan."""
    d, j = tree.query(query, k=k, distance_upper_bound=radius)
    valid = np.isfinite(d)
    nb = np.vstack([points, np.zeros((1, 3))])[j]              # (Q, k, 3); the sentinel where missing
    cnt = valid.sum(axis=1)
    mean = (nb * valid[..., None]).sum(axis=1) / np.maximum(cnt, 1)[:, None]
    c = (nb - mean[:, None]) * valid[..., None]
    _, vec = np.linalg.eigh(np.einsum("qki,qkj->qij", c, c))
    out = vec[:, :, 0].copy()
    out[cnt < 3] = [0.0, 0.0, 1.0]
    return out


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for a (N, K) ``a`` and a (K, M) or (K,) ``b``, without BLAS: OpenBLAS threads these
    thin products, which on a loaded 2-core machine made them 20 times slower (14 ms for a
    (200, 3) x (3, 2500) product; the up estimate took 0.27 s instead of 0.03 s)."""
    return np.einsum("ij,jk->ik", a, b) if b.ndim == 2 else np.einsum("ij,j->i", a, b)


def transform_rigid(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) points moved by the 4x4 ``m``."""
    return np.einsum("ij,nj->ni", m[:3, :3], points) + m[:3, 3]


def overlap_share(ref_tree: cKDTree, res_tree: cKDTree, ref_probe: np.ndarray, res_probe: np.ndarray,
                  res_probe_normals: np.ndarray, up: np.ndarray, m: np.ndarray, distance: float,
                  max_up_cos: float = 0.5) -> tuple[float, float]:
    """Overlap of the scans under ``m`` (rescan -> reference), on surfaces that are not horizontal.

    Returns (share of the rescan probe points that ``m`` moves within ``distance`` of a reference
    point, share of the reference probe points within it of a moved rescan point), both over the
    probe points whose normals (moved by ``m``) make |n . up| < ``max_up_cos`` with the
    reference's ``up``: a floor or a ceiling overlaps under any slide along it (two different
    rooms overlap by 23-32 % on all points, by at most 27 % on these; revisits of one room by
    45-96 %). The trees hold each scan's voxel points in its own frame (the reference probe is
    moved by ``m``'s inverse instead of rebuilding a tree); ``ref_probe`` (P, 3) holds only
    non-horizontal reference points, ``res_probe`` (Q, 3) with its unit normals (Q, 3) all kinds.
    """
    keep = np.abs(_mm(_mm(res_probe_normals, m[:3, :3].T), up)) < max_up_cos
    d_res, _ = ref_tree.query(transform_rigid(m, res_probe[keep]), distance_upper_bound=distance)
    d_ref, _ = res_tree.query(transform_rigid(np.linalg.inv(m), ref_probe), distance_upper_bound=distance)
    share_res = float(np.isfinite(d_res).mean()) if len(d_res) else 0.0
    share_ref = float(np.isfinite(d_ref).mean()) if len(d_ref) else 0.0
    return share_res, share_ref


def max_motion(m: np.ndarray, points: np.ndarray) -> float:
    """Largest displacement (m) the 4x4 ``m`` gives any corner of the (N, 3) points' bounding box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return float(np.linalg.norm(transform_rigid(m, corners) - corners, axis=1).max())


def rotation_angle_deg(m: np.ndarray) -> float:
    """Rotation angle (deg) of the 3x3 part of ``m``."""
    c = (np.trace(m[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def robust_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray,
               cfg: AlignmentConfig, scales: tuple[float, ...] = (1.0, 0.5),
               kernel: float | None = None) -> tuple[np.ndarray, float, float]:
    """Tukey-robust point-to-plane ICP of ``source`` (rescan) onto ``target`` (reference, with
    normals) from ``init``: one run per scale s, at correspondence distance s x ``icp_distance``
    and kernel width s x ``tukey_k`` (default: coarse, then fine), or ``kernel`` (m) when given.
    Returns (4x4, fitness, inlier RMSE m) of the last run."""
    m = np.asarray(init, dtype=np.float64)
    res = None
    for scale in scales:
        est = _REG.TransformationEstimationPointToPlane(_REG.TukeyLoss(k=kernel or cfg.tukey_k * scale))
        res = _REG.registration_icp(source, target, cfg.icp_distance * scale, m, est,
                                    _REG.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5,
                                                                max_iteration=cfg.icp_iterations))
        m = np.asarray(res.transformation).copy()
    return m, float(res.fitness), float(res.inlier_rmse)


# ----------------------------------------------------------------------------------------------
# up direction


@dataclass
class UpEstimate:
    """vector : (3,) unit up in the scan's frame; method : "floor" (the dominant horizontal plane
    with most of the scan above it) or "poses" (the cameras' upright axes); confidence in [0, 1]."""

    vector: np.ndarray
    method: str
    confidence: float

    def to_dict(self) -> dict:
        """``inputs.up`` of result.json: the vector, the nearest signed axis and its tilt (deg)."""
        v = self.vector
        k = int(np.argmax(np.abs(v)))
        axis = ("+" if v[k] > 0 else "-") + "xyz"[k]
        tilt = float(np.degrees(np.arccos(min(1.0, abs(v[k])))))
        return {"vector": np.round(v, 4).tolist(), "axis": axis, "tilt_deg": round(tilt, 2),
                "method": self.method, "confidence": round(float(self.confidence), 3)}


def _normal_axes(normals: np.ndarray, weights_cos: float) -> list[np.ndarray]:
    """Candidate plane axes: the means of the densest clusters of (N, 3) unit normals (sign-free),
    found greedily (the densest normal, its cluster within ``weights_cos``, removed, repeat)."""
    rng = np.random.default_rng(0)
    n = normals[rng.choice(len(normals), min(len(normals), 2500), replace=False)]
    probe = n[rng.choice(len(n), min(len(n), 200), replace=False)]
    out = []
    alive = np.ones(len(n), dtype=bool)
    for _ in range(6):
        if alive.sum() < 0.03 * len(n):
            break
        dots = np.abs(_mm(probe, n[alive].T))             # (P, A)
        best = int(np.argmax((dots > weights_cos).sum(axis=1)))
        sel = np.abs(_mm(n, probe[best])) > weights_cos
        sel &= alive
        if sel.sum() < 0.03 * len(n):
            break
        s = n[sel] * np.sign(_mm(n[sel], probe[best]))[:, None]
        axis = s.mean(axis=0)
        out.append(axis / np.linalg.norm(axis))
        alive &= ~sel
    return out


def estimate_up(points: np.ndarray, normals: np.ndarray | None = None, voxel: float = 0.05,
                axes: list[np.ndarray] | None = None) -> UpEstimate:
    """The up direction of a scan from its geometry: the floor.

    Candidate axes are the dominant directions of the surface normals (planes: floor, ceiling,
    walls, table tops). For each signed candidate u the points are binned by height p . u; the
    *floor score* is the share of points in the lowest well-supported 4 cm layer whose normals
    are parallel to u (a floor is one large plane at the bottom), times the share of points
    in the lower half of the height range (furniture stands on the floor; the ceiling, when
    scanned at all, is the emptier end). The best-scoring signed axis is up (confidence
    1 - second best / best), refined to the principal direction of the normals near it
    (:func:`refine_axis`) and then to the normal of a plane fitted by RANSAC to the points of
    its floor layer.

    points : (N, 3) m; normals : (N, 3) unit or None (estimated on a ``voxel`` grid); axes : the
    candidate axes when already found (:func:`_normal_axes` of these normals, 15 deg clusters).
    Returns an :class:`UpEstimate` with method "floor".
    """
    if normals is None or len(normals) != len(points):
        pcd = voxel_cloud(points, voxel, 40000, 2.5 * voxel)
        pts, nrm = np.asarray(pcd.points), np.asarray(pcd.normals)
    else:
        pts, nrm = np.asarray(points), np.asarray(normals)
    axes = list(axes) if axes is not None else _normal_axes(nrm, np.cos(np.radians(15)))
    for a in np.eye(3):   # the coordinate axes always compete (a capture with few planes)
        if all(abs(a @ b) < 0.97 for b in axes):
            axes.append(a)
    scores = []
    for axis in axes:
        par = np.abs(_mm(nrm, axis)) > np.cos(np.radians(20))
        for sign in (1.0, -1.0):
            u = sign * axis
            h = _mm(pts, u)
            lo, hi = np.percentile(h, [0.5, 99.5])
            if hi - lo < 1e-6:
                scores.append((0.0, u, 0.0))
                continue
            # the lowest layer of parallel-normal points holding at least 2 % of the points
            layer = 0.04
            bins = np.floor((h[par] - lo) / layer).astype(int)
            counts = np.bincount(np.clip(bins, 0, None))
            need = 0.02 * len(h)
            low_bins = np.nonzero(counts[: max(1, int(0.25 * (hi - lo) / layer) + 1)] >= need)[0]
            if len(low_bins) == 0:
                scores.append((0.0, u, 0.0))
                continue
            b = low_bins[0]
            floor_share = counts[b: b + 2].sum() / len(h)
            lower_half = float(np.mean(h < lo + 0.5 * (hi - lo)))
            scores.append((floor_share * lower_half, u, lo + (b + 1) * layer))
    scores.sort(key=lambda s: -s[0])
    best, u, floor_h = scores[0]
    second = scores[1][0] if len(scores) > 1 else 0.0
    if best <= 0:
        return UpEstimate(np.array([0.0, 0.0, 1.0]), "default", 0.0)
    u = refine_axis(nrm, u)
    # the floor itself: a plane fitted (RANSAC, 2 cm) to the parallel-normal points of its layer
    near = (np.abs(_mm(pts, u) - floor_h) < 0.08) & (np.abs(_mm(nrm, u)) > np.cos(np.radians(20)))
    if near.sum() >= 100:
        n, inliers = plane_ransac(pts[near], 0.02, 300, np.random.default_rng(0))
        if inliers >= 0.5 * near.sum() and abs(n @ u) > np.cos(np.radians(10)):
            u = n * np.sign(n @ u)
    return UpEstimate(u, "floor", float(1.0 - second / best))


def plane_ransac(points: np.ndarray, distance: float, iterations: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """(unit normal (3,), inlier count) of the plane through the most of the (N, 3) ``points``
    (m) within ``distance`` (m): ``iterations`` planes through three points drawn by ``rng`` (the
    first of the best on a tie), then the least-squares plane of that one's inliers. Open3D's
    ``segment_plane`` is not reproducible from run to run on several threads even when seeded
    (isl-org/Open3D#7270): on a real ScanNet room the up it gave, and so the working frame and
    every later stage, differed in 2 of 10 runs under load, turning a moved chair into removed +
    added. This one gives the same plane every time."""
    pts = np.asarray(points, dtype=float)
    tri = pts[np.stack([rng.choice(len(pts), 3, replace=False) for _ in range(iterations)])]   # (I, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    normals[ok] /= length[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, tri[:, 0])
    counts = np.zeros(iterations, dtype=np.int64)
    for start in range(0, len(pts), 20000):     # (chunk, I) distances, a chunk at a time
        counts += (np.abs(pts[start:start + 20000] @ normals.T + offsets) <= distance).sum(axis=0)
    counts[~ok] = 0
    best = int(np.argmax(counts))
    inl = pts[np.abs(pts @ normals[best] + offsets[best]) <= distance]
    if len(inl) < 3:
        return normals[best], int(counts[best])
    centred = inl - inl.mean(axis=0)
    n = np.linalg.svd(centred, full_matrices=False)[2][2]
    return n / np.linalg.norm(n), int(counts[best])


def refine_axis(normals: np.ndarray, u: np.ndarray, angles_deg=(10.0, 5.0, 3.0)) -> np.ndarray:
    """The axis ``u`` (3,) refined to the principal direction of the (N, 3) unit normals within
    each of ``angles_deg`` of it in turn (sign kept): the normal clusters are 15 degrees wide,
    the floor, table tops and ceiling agree much closer."""
    for a in angles_deg:
        sel = normals[np.abs(_mm(normals, u)) > np.cos(np.radians(a))]
        if len(sel) < 10:
            break
        w, v = np.linalg.eigh(_mm(sel.T, sel))
        new = v[:, -1] * np.sign(v[:, -1] @ u)
        u = new / np.linalg.norm(new)
    return u


def up_from_poses(camera_to_world: list[np.ndarray]) -> UpEstimate | None:
    """Up from camera poses (OpenCV convention: x right, y down): handheld and robot cameras
    are held without roll, so their x axes are horizontal; up is the direction most orthogonal
    to all of them (the smallest eigenvector of sum x x^T), signed against the mean image-down
    axis. None for fewer than 3 poses or when the x axes span no plane."""
    if len(camera_to_world) < 3:
        return None
    xs = np.array([np.asarray(p)[:3, 0] for p in camera_to_world])
    downs = np.array([np.asarray(p)[:3, 1] for p in camera_to_world])
    w, v = np.linalg.eigh(xs.T @ xs)
    if w[1] < 0.05 * w[2]:      # all cameras face one way: the x axes give no plane
        return None
    u = v[:, 0]
    if u @ downs.mean(axis=0) > 0:
        u = -u
    return UpEstimate(u, "poses", float(1.0 - w[0] / max(w[1], 1e-12)))


def rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking the unit vector ``a`` onto ``b`` by the smallest angle."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:   # opposite: a half turn about any axis orthogonal to a
        p = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


# ----------------------------------------------------------------------------------------------
# global search over the room's structure


def wall_yaws(points: np.ndarray, normals: np.ndarray, peaks: int = 1) -> list[float]:
    """Dominant wall directions (deg in [0, 90)) of a levelled scan (z up): the peaks of the
    histogram of the yaw of near-horizontal normals (vertical surfaces) modulo 90 degrees,
    smoothed over 3 degrees; at most ``peaks``, each at least 20 % of the highest."""
    vert = np.abs(normals[:, 2]) < 0.3
    if vert.sum() < 20:
        return [0.0]
    yaw = np.degrees(np.arctan2(normals[vert, 1], normals[vert, 0])) % 90.0
    hist = np.bincount(np.floor(yaw).astype(int) % 90, minlength=90).astype(float)
    k = np.array([0.25, 0.5, 1.0, 0.5, 0.25])
    smooth = np.array([sum(k[j] * hist[(i + j - 2) % 90] for j in range(5)) for i in range(90)])
    out = []
    for i in np.argsort(-smooth):
        if len(out) >= peaks or smooth[i] < 0.2 * smooth.max():
            break
        if all(min(abs(i - o), 90 - abs(i - o)) > 10 for o in out):
            out.append(float(i) + 0.5)
    return out


def _occupancy(points: np.ndarray, origin: np.ndarray, cell: float, shape) -> np.ndarray:
    idx = np.floor((points - origin) / cell).astype(int)
    ok = np.all((idx >= 0) & (idx < np.array(shape)), axis=1)
    grid = np.zeros(tuple(shape), dtype=np.float32)
    grid[tuple(idx[ok].T)] = 1.0
    return grid


class OccupancyCorrelator:
    """Translation search against one reference: the FFT of its blurred binary occupancy grid
    (``cell`` m, blurred over its 26 neighbours so that a shift of a cell still counts) is made
    once, for rescan grids up to ``max_res_extent`` (m, per axis)."""

    def __init__(self, ref_xyz: np.ndarray, cell: float, max_res_extent: np.ndarray):
        import scipy.fft
        self._fft = scipy.fft
        self.cell, self.lo = cell, ref_xyz.min(axis=0)
        sa = np.floor((ref_xyz.max(axis=0) - self.lo) / cell).astype(int) + 1
        self.sb = np.floor(np.asarray(max_res_extent) / cell).astype(int) + 1
        self.shape = tuple(int(v) for v in sa + self.sb)
        blur = _occupancy(ref_xyz, self.lo, cell, sa)
        for ax in range(3):
            blur = blur + 0.5 * (np.roll(blur, 1, axis=ax) + np.roll(blur, -1, axis=ax))
        self.fa = scipy.fft.rfftn(blur, s=self.shape, workers=-1)

    def translations(self, res_xyz: np.ndarray, top: int = 2) -> list[np.ndarray]:
        """The ``top`` translations t (m) that make ``res_xyz + t`` (N, 3) cover the reference
        best: peaks of the cross-correlation of the occupancy grids, at least 3 cells apart."""
        lo_b = res_xyz.min(axis=0)
        b = _occupancy(res_xyz, lo_b, self.cell, self.sb)
        fb = self._fft.rfftn(b[::-1, ::-1, ::-1], s=self.shape, workers=-1)
        corr = self._fft.irfftn(self.fa * fb, s=self.shape, workers=-1)
        k_best = min(corr.size, 200)
        flat = np.argpartition(corr, -k_best, axis=None)[-k_best:]
        flat = flat[np.argsort(corr.flat[flat])[::-1]]
        out: list[np.ndarray] = []
        for f in flat:
            k = np.array(np.unravel_index(f, self.shape))
            if all(np.abs(k - o).max() >= 3 for o in out):
                out.append(k)
            if len(out) >= top:
                break
        # full-correlation index k: grid b (reversed) shifted by k - (sb - 1) cells onto grid a
        return [self.lo - lo_b + (k - (self.sb - 1)) * self.cell for k in out]


def _yaw_matrix(deg: float) -> np.ndarray:
    a = np.radians(deg)
    m = np.eye(3)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def structure_hypotheses(ref_xyz: np.ndarray, ref_normals: np.ndarray, res_xyz: np.ndarray,
                         res_normals: np.ndarray, up_ref: np.ndarray, up_res: np.ndarray,
                         cfg: AlignmentConfig) -> list[np.ndarray]:
    """Rescan -> reference 4x4 hypotheses from the room's structure: both scans levelled
    (their up onto +z), the yaw of each hypothesis from the dominant wall directions
    (reference's minus rescan's, plus k x 90 deg; :func:`wall_yaws`) and its translations from
    the occupancy correlation (:class:`OccupancyCorrelator`). (N, 3) points and unit normals; the
    rescan's normals may be those of a subset of its points (only their directions are used)."""
    ra, rb = rotation_onto(up_ref, np.array([0, 0, 1.0])), rotation_onto(up_res, np.array([0, 0, 1.0]))
    pa, pb = _mm(ref_xyz, ra.T), _mm(res_xyz, rb.T)
    ya = wall_yaws(pa, _mm(ref_normals, ra.T), cfg.wall_peaks)
    yb = wall_yaws(pb, _mm(res_normals, rb.T), cfg.wall_peaks)
    yaws: list[float] = []
    for a in ya:
        for b in yb:
            for k in range(4):
                y = (a - b + 90.0 * k) % 360.0
                if all(min(abs(y - o), 360 - abs(y - o)) > 5 for o in yaws):
                    yaws.append(y)
    centre = pb.mean(axis=0)
    radius = np.linalg.norm(pb[:, :2] - centre[:2], axis=1).max()
    ext = np.array([2 * radius, 2 * radius, np.ptp(pb[:, 2])]) + 2 * cfg.correlation_cell
    corr = OccupancyCorrelator(pa, cfg.correlation_cell, ext)
    out = []
    for y in yaws:
        rz = _yaw_matrix(y)
        for t in corr.translations(_mm(pb, rz.T), top=cfg.translations_per_yaw):
            m = np.eye(4)
            m[:3, :3] = ra.T @ rz @ rb
            m[:3, 3] = ra.T @ t
            out.append(m)
    return out


def fpfh_ransac(ref: o3d.geometry.PointCloud, res: o3d.geometry.PointCloud, cfg: AlignmentConfig) -> np.ndarray:
    """Open3D's FPFH + RANSAC global registration (rescan -> reference) on clouds thinned to
    ``fpfh_voxel``; the fallback when the structure hypotheses are poor (rooms without walls,
    object scans)."""
    v = cfg.fpfh_voxel
    a, b = ref.voxel_down_sample(v), res.voxel_down_sample(v)
    for c in (a, b):
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * v, max_nn=30))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100)
    fa = _REG.compute_fpfh_feature(a, param)
    fb = _REG.compute_fpfh_feature(b, param)
    o3d.utility.random.seed(cfg.seed)
    r = _REG.registration_ransac_based_on_feature_matching(
        b, a, fb, fa, True, 1.5 * v, _REG.TransformationEstimationPointToPoint(False), 3,
        [_REG.CorrespondenceCheckerBasedOnEdgeLength(0.9), _REG.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
        _REG.RANSACConvergenceCriteria(cfg.ransac_iterations, 0.999))
    return np.asarray(r.transformation).copy()


# ----------------------------------------------------------------------------------------------
# the stage


class ReferenceCloud(NamedTuple):
    """The reference's side of :func:`align_scans`, which depends on the reference and the config
    alone (a scene computes it once): the thinned cloud's ``points`` (N, 3) m and unit ``normals``
    (N, 3); the ICP screening's coarse target, ``coarse_points`` (C, 3) and ``coarse_normals``
    (C, 3); ``tree`` the cKDTree of ``points``; ``axes`` its dominant normal directions."""

    points: np.ndarray
    normals: np.ndarray
    coarse_points: np.ndarray
    coarse_normals: np.ndarray
    tree: cKDTree
    axes: list


def reference_cloud(ref_points: np.ndarray, cfg: AlignmentConfig) -> ReferenceCloud:
    """:class:`ReferenceCloud` of the (N, 3) reference points (m) under ``cfg``."""
    ref = voxel_cloud(ref_points, cfg.voxel, cfg.max_points, cfg.normal_radius, cfg.seed)
    # the target of the screening ICP runs (10 cm correspondences): the reference on a grid twice
    # as coarse, normals averaged; a quarter of the points to search makes each run 2-3 times faster
    coarse = ref.voxel_down_sample(2 * cfg.voxel)
    coarse.normalize_normals()
    xyz, normals = np.asarray(ref.points).copy(), np.asarray(ref.normals).copy()
    # the reference's dominant normal directions: candidates of its up, and the polish's planes
    return ReferenceCloud(xyz, normals, np.asarray(coarse.points).copy(), np.asarray(coarse.normals).copy(),
                          cKDTree(xyz), _normal_axes(normals, np.cos(np.radians(15))))


def _cloud(points: np.ndarray, normals: np.ndarray) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    return pcd


MATRIX_DECIMALS = 10   # the applied transform's entries are rounded to this many decimals


def align_scans(ref_points: np.ndarray, res_points: np.ndarray, cfg: AlignmentConfig,
                ref_spacing: float | None = None, res_spacing: float | None = None,
                up_reference: UpEstimate | None = None, reference: ReferenceCloud | None = None) -> Alignment:
    """The rescan -> reference rigid transform that lines the scans up (see the module docstring).

    ref_points (N, 3), res_points (M, 3) : working points in metres (the rescan already moved by
        any given transform; the result is relative to that).
    cfg : :class:`~pipeline.config.AlignmentConfig`.
    ref_spacing, res_spacing : point spacings (m) for the units check (None: skipped).
    up_reference : the reference's up when known otherwise (e.g. from the poses).
    reference : :func:`reference_cloud` of ``ref_points`` and ``cfg`` when already made.

    Both scans are thinned to ``cfg.voxel`` (at most ``cfg.max_points`` each, with normals); the
    ICP runs a seeded subsample of ``cfg.icp_points`` rescan points against all reference points,
    overlaps are measured on ``cfg.probe_points`` of each. Raises :class:`InputError`
    ``units_mismatch`` or ``alignment_failed``.
    """
    t0 = time.perf_counter()
    if cfg.check_units and ref_spacing is not None and res_spacing is not None:
        check_units(ref_points, res_points, ref_spacing, res_spacing, cfg)
    if reference is None:
        reference = reference_cloud(ref_points, cfg)
    ref = _cloud(reference.points, reference.normals)
    # the rescan's normals only where they are used (the overlap probe, its up and wall directions;
    # the ICP moves it onto the reference's normals): pca_normals below
    res = voxel_cloud(res_points, cfg.voxel, cfg.max_points, cfg.normal_radius, cfg.seed + 1, normals=False)
    ref_xyz, ref_normals, res_xyz = reference.points, reference.normals, np.asarray(res.points)
    rng = np.random.default_rng(cfg.seed)

    def subsample(n_all, n):
        return np.sort(rng.choice(n_all, n, replace=False)) if n_all > n else np.arange(n_all)

    src = res.select_by_index(subsample(len(res_xyz), cfg.icp_points).tolist())
    screen = res.select_by_index(subsample(len(res_xyz), cfg.screen_points).tolist())
    ref_coarse = _cloud(reference.coarse_points, reference.coarse_normals)
    ref_tree, res_tree = reference.tree, cKDTree(res_xyz)
    ref_axes = reference.axes
    up_ref = up_reference or estimate_up(ref_xyz, ref_normals, axes=ref_axes)
    ref_side = np.nonzero(np.abs(_mm(ref_normals, up_ref.vector)) < 0.5)[0]
    ref_probe = ref_xyz[ref_side[subsample(len(ref_side), cfg.probe_points)]]
    res_pick = subsample(len(res_xyz), 2 * cfg.probe_points)
    res_probe = res_xyz[res_pick]
    res_probe_normals = pca_normals(res_tree, res_xyz, res_probe, cfg.normal_radius)

    def overlap(m, step=1):     # step: every step-th probe point only (ranking raw hypotheses)
        return max(overlap_share(ref_tree, res_tree, ref_probe[::step], res_probe[::step],
                                 res_probe_normals[::step], up_ref.vector, m, cfg.overlap_distance))

    src_xyz = np.asarray(src.points)

    def fit_cost(m):    # the truncated point-to-plane cost of the ICP's rescan points (m^2)
        q = transform_rigid(m, src_xyz)
        d, j = ref_tree.query(q, distance_upper_bound=cfg.tight_distance)
        r = np.full(len(q), cfg.tight_distance)
        hit = np.isfinite(d)
        r[hit] = np.minimum(np.abs(np.einsum("ij,ij->i", q[hit] - ref_xyz[j[hit]], ref_normals[j[hit]])),
                            cfg.tight_distance)
        return float(np.mean(r ** 2))

    def fit_stats(m):
        ev = _REG.evaluate_registration(src, ref, 0.5 * cfg.icp_distance, m)
        return float(ev.fitness), float(ev.inlier_rmse)

    eye = np.eye(4)
    if cfg.mode == "off":
        fit, rmse = fit_stats(eye)
        ov_eye = overlap(eye)
        return Alignment(eye, "off", "off", fit, rmse, ov_eye, _confidence(ov_eye, cfg), up_ref,
                         seconds=time.perf_counter() - t0)

    # the coarse ICP run first; its fine run only where the pose will be kept or refined anyway.
    # auto: on the screening points and the coarse target, as the global hypotheses are (it only
    # has to tell whether the scans agree; 0.25-0.6 s less on the real revisits, which mostly do not)
    m_icp, _, _ = (robust_icp(screen, ref_coarse, eye, cfg, scales=(1.0,)) if cfg.mode == "auto"
                   else robust_icp(src, ref, eye, cfg, scales=(1.0,)))
    centre = res_xyz.mean(axis=0)
    shift = float(np.linalg.norm(transform_rigid(m_icp, centre[None])[0] - centre))
    small = shift <= cfg.agree_motion and rotation_angle_deg(m_icp) <= cfg.agree_rotation_deg
    agree = small and overlap(m_icp) >= cfg.agree_overlap
    fine = agree or cfg.mode == "refine"
    if fine:
        m_icp, _, _ = robust_icp(src, ref, m_icp, cfg, scales=(0.5,))
    search = cfg.mode == "auto" and not agree
    # the current pose's overlap is compared only in the search (else the polished pose's is the one)
    ov_icp = overlap(m_icp) if search else None
    candidates = [("icp", m_icp, ov_icp)]
    margin = 1.0
    up_res = None
    search_s = None
    if search:
        ts = time.perf_counter()
        up_res = estimate_up(res_probe, res_probe_normals)
        hyps = []
        for up_b in _up_candidates(up_res.vector, up_ref.vector):
            hyps += structure_hypotheses(ref_xyz, ref_normals, res_xyz, res_probe_normals,
                                         up_ref.vector, up_b, cfg)
        # ranked on a quarter of the probe points (a hypothesis' overlap is only compared with
        # the others' here; the screened poses are measured on all of them)
        scored = sorted(((overlap(h, 4), h) for h in hyps), key=lambda s: -s[0])
        picked: list[np.ndarray] = []
        for _, h in scored:      # the best distinct hypotheses, screened by one coarse ICP each
            if len(picked) < cfg.refine_hypotheses and not any(_same_pose(h, g, res_xyz) for g in picked):
                picked.append(h)
        for h in picked:
            m, _, _ = robust_icp(screen, ref_coarse, h, cfg, scales=(1.0,))
            candidates.append(("structure+icp", m, overlap(m)))
        if _needs_fallback([c for c in candidates[1:]], res_xyz, cfg):
            m, _, _ = robust_icp(screen, ref_coarse, fpfh_ransac(ref, res, cfg), cfg, scales=(1.0,))
            candidates.append(("fpfh-ransac+icp", m, overlap(m)))
        candidates.sort(key=lambda c: -c[2])
        if candidates[0][0] != "icp" or not fine:    # the winner refined like an agreeing pose is
            name, m0, _ = candidates[0]   # every candidate had its coarse ICP: the fine run is left
            m, _, _ = robust_icp(src, ref, m0, cfg, scales=(0.5,))
            candidates[0] = (name, m, overlap(m))
        candidates.sort(key=lambda c: -c[2])
        # the current pose wins when it is as good (symmetric rooms)
        if small and ov_icp >= candidates[0][2] - cfg.prefer_margin:
            candidates.sort(key=lambda c: c[0] != "icp")
        best = candidates[0]
        # the runner-up among the other poses (a coarse copy of the winner is no other pose)
        other = [c for c in candidates[1:] if not _same_pose(c[1], best[1], res_xyz, tol=0.3)]
        if other:
            margin = float(np.clip((1.0 - other[0][2] / max(best[2], 1e-9)) / 0.25, 0.0, 1.0))
        search_s = time.perf_counter() - ts
    name, m, ov = candidates[0]
    # the polish: the fine correspondences again with a kernel as wide as the coarse distance, so
    # that every surface within reach counts by its area (walls and floor most) rather than only
    # the closest-fitting ones. On the real revisits it lowered the structure RMS by up to 0.2 cm
    # (on every ICP point: scene0000_00/02 3.08 -> 2.97 cm, scene0006_01/02 2.98 -> 2.77 cm), towards the best rigid fit
    # of the labelled structure itself; moved furniture beyond the fine distance still has no pull.
    # Only the points on the reference's dominant plane directions (_polish_source): furniture that
    # stays also pulls, the structure lies on those planes (scene0006_00/01 3.12 -> 2.93 cm).
    m = robust_icp(_polish_source(res, res_pick, res_probe_normals, ref_axes, m, cfg, src), ref, m, cfg,
                   scales=(0.5,), kernel=cfg.icp_distance)[0]
    ov = overlap(m)
    if name == "icp" and (max_motion(m, res_xyz) <= cfg.keep_motion or fit_cost(m) >= fit_cost(eye)):
        name, m, ov = "identity", eye, overlap(eye)   # a refinement that fits no closer is not applied
    if candidates[0][2] is None:
        candidates[0] = (candidates[0][0], candidates[0][1], ov)
    # Open3D's threaded ICP differs in the last bits from run to run (~1e-16); the later stages
    # amplify that (the rescan's descriptors, then which matches are mutual: on a real pair 1 run
    # in 8 under load lost its transform). Rounded to 1e-10 (m, and per matrix entry) every run
    # applies the same transform.
    m = np.round(m, MATRIX_DECIMALS)
    fit, rmse = fit_stats(m)
    conf = _confidence(ov, cfg) * margin
    if ov < cfg.min_overlap:
        raise InputError(f"alignment: the scans overlap too little to trust an alignment ({100 * ov:.0f} % of "
                         f"their wall and furniture points within {100 * cfg.overlap_distance:.0f} cm after the best "
                         f"alignment found, need {100 * cfg.min_overlap:.0f} %); are they scans of one scene?",
                         "alignment_failed")
    return Alignment(m, cfg.mode, name, fit, rmse, ov, conf, up_ref, up_res,
                     time.perf_counter() - t0, [(c[0], round(c[2], 3)) for c in candidates], search_s)


def _polish_source(res: o3d.geometry.PointCloud, pick: np.ndarray, pick_normals: np.ndarray,
                   ref_axes: list[np.ndarray], m: np.ndarray, cfg: AlignmentConfig,
                   fallback: o3d.geometry.PointCloud) -> o3d.geometry.PointCloud:
    """The rescan points the polish moves: those of the overlap probe (indices ``pick`` into the
    rescan's voxel cloud ``res``, unit normals (P, 3) ``pick_normals`` in the rescan's frame) whose
    normals, turned by ``m``, lie within ``polish_axes_deg`` of one of the reference's
    ``polish_axes`` dominant normal directions (``ref_axes``, densest first, :func:`_normal_axes`):
    a room's floor, ceiling and walls lie on its few dominant plane directions, clutter, chairs and
    rounded furniture mostly do not. ``fallback`` (the ICP's points) where the setting is off or
    fewer than ``polish_min_share`` of the probe points qualify (scenes without dominant planes)."""
    if cfg.polish_axes_deg <= 0 or cfg.polish_axes <= 0:
        return fallback
    axes = ref_axes[: cfg.polish_axes]
    if not axes:
        return fallback
    turned = _mm(pick_normals, m[:3, :3].T)
    keep = (np.abs(_mm(turned, np.array(axes).T)) > np.cos(np.radians(cfg.polish_axes_deg))).any(axis=1)
    if keep.sum() < max(cfg.polish_min_share * len(keep), 100):
        return fallback
    return res.select_by_index(pick[keep].tolist())


def _up_candidates(up_res: np.ndarray, up_ref: np.ndarray, tol_deg: float = 10.0) -> list[np.ndarray]:
    """The rescan's up directions to search under: its own estimate, and the reference's up
    (the same vector in the rescan's frame) when the two differ by more than ``tol_deg``: scans
    from gravity-aware devices share their up, and a rescan's floor estimate can pick a wall
    (seen on a real ScanNet rescan turned by a random offset: 90 deg off, the search then failed)."""
    out = [up_res]
    if np.degrees(np.arccos(np.clip(up_res @ up_ref, -1.0, 1.0))) > tol_deg:
        out.append(up_ref)
    return out


def _needs_fallback(candidates: list, pts: np.ndarray, cfg: AlignmentConfig) -> bool:
    """Whether FPFH + RANSAC should run after the structure hypotheses ((method, 4x4, overlap)
    each): not when one reaches ``agree_overlap``, nor when the best reaches ``min_overlap`` with
    every distinct other at most 75 % of its overlap (the search found one clear pose; on the real
    revisit scene0001_00/01, overlap 0.47, the fallback cost 1-1.4 s and found the same pose)."""
    if not candidates:
        return True
    best = max(candidates, key=lambda c: c[2])
    if best[2] >= cfg.agree_overlap:
        return False
    others = [c[2] for c in candidates if not _same_pose(c[1], best[1], pts, tol=0.3)]
    return best[2] < cfg.min_overlap or (bool(others) and max(others) > 0.75 * best[2])


def _same_pose(a: np.ndarray, b: np.ndarray, pts: np.ndarray, tol: float = 0.1) -> bool:
    return max_motion(np.linalg.inv(a) @ b, pts) <= tol


def _confidence(ov: float, cfg: AlignmentConfig) -> float:
    return float(np.clip((ov - cfg.min_overlap) / max(cfg.agree_overlap - cfg.min_overlap, 1e-9), 0.0, 1.0))
