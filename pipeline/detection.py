"""Step 1: initial change detection by depth-map comparison.

For every camera both scans are rendered (``pipeline/render.py``). A pixel is *valid*
only where both renders hit a surface: unobserved space says nothing. The absolute
differences |D_S - D_R| (m) of all valid pixels of all views are pooled into one
histogram and thresholded with GHT (``pipeline/threshold.py``), with a hard floor
``min_difference`` under it: an absolute threshold in metres, not a per-view relative one
(the released code's per-frame 8-bit normalisation finds "changes" in every view).

Changed pixels are back-projected with the nearer of the two depths (paper, eq. 9): where
the reference is nearer the point lies on the reference's surface (something stood there
that is gone or moved: the *reference side*), else on the rescan's (the *rescan side*).
Both sides are kept, so removed objects and the old places of moved ones are found.

Tolerance to misalignment and sampling: a changed pixel is taken back to the scan point it
shows, and that point is kept only when the other scan has no point within the tolerance of
it. On a point cloud the splat records which point drew each pixel
(:func:`pipeline.render.splat_depth_index`); on a mesh the pixel is back-projected and
snapped to the nearest point of the scan (detections of all views merged on a
``dedup_voxel`` grid first). The tolerance is measured on the pair
(``surface_tolerance='auto'``: a multiple of the median point-to-scan distance, which holds
the two samplings' spacing, the noise and the residual misalignment) and grows with the
square of the viewing range (real depth errors do). Testing the back-projected pixel
centre instead flags 12-20 % of an unchanged real room: on splatted point clouds it lies
1.6-2.5 cm off the surface.

The kept scan points, and their neighbours within ``assign_radius`` that are as far from
the other scan, are *initially changed*.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .config import DetectionConfig
from .render import DepthRenderer
from .scan import Scan
from .threshold import ght, histogram
from .views import Camera, backproject, project


@dataclass(frozen=True)
class InitialDetections:
    """Result of step 1.

    reference_points (Ns, 3) / rescan_points (Nr, 3): merged changed points on each side (m).
    reference_changed (N_S,) / rescan_changed (N_R,) bool: initially changed scan points.
    threshold : the depth-difference threshold used (m).
    valid_pixels, changed_pixels : counts over all views.
    coverage : share of the reference's points seen by at least one view (on a 20k-point sample).
    tolerance : the point-to-scan distance (m) under which a point is explained without change
        (before the range term; see :func:`surface_gap_tolerance`).
    """

    reference_points: np.ndarray
    rescan_points: np.ndarray
    reference_changed: np.ndarray
    rescan_changed: np.ndarray
    threshold: float
    valid_pixels: int
    changed_pixels: int
    coverage: float
    tolerance: float = 0.0


class Renders(NamedTuple):
    """A scan rendered from every camera.

    depths : per view, (H_i, W_i) float32 depth (m; ``inf`` = no hit).
    shown : per view, (H_i, W_i) int32 index of the scan point each pixel shows (-1: none), or
        ``None`` for a mesh (ray cast: its pixels are back-projected and snapped instead).
    """

    depths: list[np.ndarray]
    shown: list[np.ndarray] | None


def render_scan(scan: Scan, cameras: list[Camera], splat_radius: float,
                progress: Callable[[float], None] | None = None) -> Renders:
    """:class:`Renders` of ``scan`` from every camera."""
    renderer = DepthRenderer(scan, splat_radius)
    depths, shown = [], []
    for i, cam in enumerate(cameras):
        d, idx = renderer.render_indexed(cam)
        depths.append(d)
        shown.append(idx)
        if progress:
            progress((i + 1) / len(cameras))
    return Renders(depths, None if scan.kind == "mesh" else shown)


def difference_threshold(diffs: np.ndarray, config: DetectionConfig) -> float:
    """GHT threshold (m) of pooled absolute depth differences, never below ``min_difference``."""
    if diffs.size == 0:
        return float("inf")
    counts, centres = histogram(diffs, config.histogram_bins, config.max_difference)
    return histogram_threshold(counts, centres, config)


def histogram_threshold(counts: np.ndarray, centres: np.ndarray, config: DetectionConfig) -> float:
    """:func:`difference_threshold` from the histogram (``counts`` (B,), bin ``centres`` (B,) m)
    of the absolute differences clipped to [0, ``max_difference``] on ``histogram_bins`` bins."""
    total = counts.sum()
    if total == 0:
        return float("inf")
    t, _ = ght(np.asarray(counts, dtype=np.float64) / total, centres, config.ght_nu, config.ght_tau,
               config.ght_kappa, config.ght_omega)
    return float(max(t, config.min_difference))


def pooled_differences(d_s: list[np.ndarray], d_r: list[np.ndarray], config: DetectionConfig
                       ) -> tuple[float, int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Step 1's threshold over the pixels of every view, in one pass over the renders.

    ``d_s``, ``d_r``: per view, the (H, W) depth renders (m, ``inf`` where nothing is hit) of
    the reference and the rescan. A pixel is valid where both hit a surface (D_S - D_R finite:
    inf - inf is nan, inf - x is inf); the |D_S - D_R| of the valid pixels of all views form one
    histogram (:func:`pipeline.threshold.histogram`'s bins), thresholded as
    :func:`difference_threshold` does on the pooled values (the same counts, so the same
    threshold), without holding the pooled values. Returns the threshold (m), the number of
    valid pixels and, per view, the valid pixels over ``min_difference`` (the only ones a
    threshold can pass): their flat pixel indices (K,), |D_S - D_R| (K,) and whether the
    reference is the nearer side there (K,) bool.
    """
    counts, centres, candidates, n_valid = 0.0, None, [], 0
    for a, b in zip(d_s, d_r):
        with np.errstate(invalid="ignore"):
            d = (a - b).ravel()
        ad = np.abs(d)
        v = ad[ad < np.inf]   # nan (both missed) compares false
        n_valid += v.size
        view_counts, centres = histogram(v, config.histogram_bins, config.max_difference)
        counts = counts + view_counts
        c = np.flatnonzero(ad > config.min_difference)
        c = c[ad[c] < np.inf]
        candidates.append((c, ad[c], d[c] < 0))
    threshold = histogram_threshold(counts, centres, config) if n_valid else float("inf")
    return threshold, n_valid, candidates


def dedup(points: np.ndarray, voxel: float) -> np.ndarray:
    """One row (the mean) per occupied voxel of size ``voxel`` (m) of (N, 3 + C) rows: xyz and
    C more columns (averaged too)."""
    if len(points) == 0:
        return points.reshape(0, points.shape[1] if points.ndim == 2 else 3)
    key = np.floor(points[:, :3] / voxel).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.stack([np.bincount(inv, weights=points[:, i], minlength=len(counts))
                    for i in range(points.shape[1])], axis=1)
    return out / counts[:, None]


def seen_mask(points: np.ndarray, depths: list[np.ndarray], cameras: list[Camera], tol: float) -> np.ndarray:
    """(N,) bool: points that some view sees (in frame, depth within ``tol`` of the render)."""
    seen = np.zeros(len(points), dtype=bool)
    for depth, cam in zip(depths, cameras):
        u, v, z = project(points, cam)
        ui, vi = np.rint(u), np.rint(v)
        ok = (z > 0) & (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height)
        idx = np.flatnonzero(ok)
        d = depth[vi[idx].astype(np.int64), ui[idx].astype(np.int64)]
        seen[idx[np.abs(d - z[idx]) < tol]] = True
    return seen


def detect_initial_changes(reference: Scan, rescan: Scan, cameras: list[Camera],
                           config: DetectionConfig | None = None,
                           progress: Callable[[float], None] | None = None,
                           renders: tuple[Renders, Renders] | None = None,
                           coverage: float | None = None,
                           trees: tuple[cKDTree, cKDTree] | None = None,
                           gaps: tuple[np.ndarray, np.ndarray] | None = None) -> InitialDetections:
    """Step 1 on two aligned scans seen from ``cameras`` (see module docstring).

    ``renders`` may pass the pre-rendered (reference, rescan) :class:`Renders`; else they are
    rendered.
    ``coverage`` may pass :func:`reference_coverage` of this reference, these cameras and its
    depths (it depends on the reference alone: a scene caches it); else it is computed.
    ``trees`` may pass the (reference, rescan) cKDTrees of the scans' points; else they are built.
    ``gaps`` may pass :func:`scan_gaps` of the reference and of the rescan; else the distances
    are queried where needed.
    ``progress`` receives the fraction of this step done.
    """
    config = config or DetectionConfig()
    if renders is None:
        def sub(a, b):
            return (lambda f: progress(a + (b - a) * f)) if progress else None
        renders = (render_scan(reference, cameras, config.splat_radius_factor * reference.spacing, sub(0.0, 0.4)),
                   render_scan(rescan, cameras, config.splat_radius_factor * rescan.spacing, sub(0.4, 0.8)))
    (d_s, shown_s), (d_r, shown_r) = renders
    threshold, n_valid, candidates = pooled_differences(d_s, d_r, config)

    # per side, per view: the changed pixels where that side is nearer, as (point index, depth)
    # pairs where the render says which point each pixel shows, else back-projected (x, y, z, depth)
    ref_det, res_det, changed_px = [], [], 0
    for i, ((px, diff, ref_nearer), a, b, cam) in enumerate(zip(candidates, d_s, d_r, cameras)):
        changed = diff > threshold
        changed_px += int(np.count_nonzero(changed))
        for depth, shown, pick, out in ((a, shown_s, changed & ref_nearer, ref_det),
                                        (b, shown_r, changed & ~ref_nearer, res_det)):
            if not pick.any():
                continue
            sel = px[pick]
            if shown is not None:
                out.append((shown[i].ravel()[sel], depth.ravel()[sel]))
            else:
                mask = np.zeros(depth.size, dtype=bool)
                mask[sel] = True
                mask = mask.reshape(depth.shape)
                out.append(np.column_stack([backproject(depth, cam, mask), depth[mask]]))
    if progress:
        progress(0.9)
    ref_tree, res_tree = trees if trees is not None else (cKDTree(reference.points), cKDTree(rescan.points))
    gap_ref, gap_res = gaps if gaps is not None else (None, None)
    tolerance = surface_gap_tolerance(reference.points, rescan.points, ref_tree, res_tree, config,
                                      gaps=gaps)
    ref_changed = changed_scan_points(reference, res_tree, shown_depth(reference, ref_tree, ref_det, config),
                                      tolerance, config, gap=gap_ref)
    res_changed = changed_scan_points(rescan, ref_tree, shown_depth(rescan, res_tree, res_det, config),
                                      tolerance, config, gap=gap_res)
    if coverage is None:
        coverage = reference_coverage(reference, d_s, cameras)
    if progress:
        progress(1.0)
    return InitialDetections(reference.points[ref_changed], rescan.points[res_changed], ref_changed, res_changed,
                             threshold, n_valid, changed_px, coverage, tolerance)


def reference_coverage(reference: Scan, depths: list[np.ndarray], cameras: list[Camera]) -> float:
    """Share of the reference's points (a seeded 20k-point sample) that some view sees in its
    ``depths`` (:func:`seen_mask`, within 3 spacings + 1 cm): ``InitialDetections.coverage``."""
    sample = reference.points[np.random.default_rng(0).permutation(len(reference.points))[:20000]]
    return float(seen_mask(sample, depths, cameras, 3 * reference.spacing + 0.01).mean())


GAP_SAMPLE = 20000   # points per side on which the point-to-scan distances are measured
GAP_CAP = 0.25       # m: farther points are changed or unseen by the other scan, not its noise


def scan_gaps(points: np.ndarray, other_tree: cKDTree) -> np.ndarray:
    """(N,) distance (m) from each of ``points`` (N, 3) to the nearest point of the other scan
    (``other_tree``), ``inf`` where it is ``GAP_CAP`` or more. Steps 1 and 3 read the distances
    they need from it (each is the very value a query of that point alone returns)."""
    return other_tree.query(points, distance_upper_bound=GAP_CAP, workers=-1)[0]


def _gaps_of(idx: np.ndarray, points: np.ndarray, other_tree: cKDTree, gap: np.ndarray | None,
             limit: np.ndarray) -> np.ndarray:
    """(K,) distance (m) from points[idx] to the other scan, exact wherever it is below
    ``limit`` (K,) m or ``limit`` is below ``GAP_CAP`` (else ``inf`` stands for "over the limit"):
    from ``gap`` (:func:`scan_gaps`) where given, queried where it is not or cannot tell."""
    if gap is None:
        return other_tree.query(points[idx], workers=-1)[0]
    g = gap[idx]
    redo = np.flatnonzero(~np.isfinite(g) & (limit >= GAP_CAP))
    if len(redo):
        g[redo] = other_tree.query(points[idx[redo]], workers=-1)[0]
    return g


def surface_gap_tolerance(points_a: np.ndarray, points_b: np.ndarray, tree_a: cKDTree, tree_b: cKDTree,
                          config: DetectionConfig, gaps: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """The distance (m) within which an unchanged point of one scan lies from the other scan.

    With ``surface_tolerance`` a number, that number. With ``'auto'``: ``tolerance_factor`` x the
    median distance from a point of either scan to its nearest point in the other (a seeded
    sample of ``GAP_SAMPLE`` points per side, distances over ``GAP_CAP`` left out), clipped to
    [``tolerance_min``, ``tolerance_max``]. The median measures what an unchanged surface looks
    like between these two scans: the two samplings' spacing, the sensor noise and the residual
    misalignment together; changes are a minority and barely move it.
    points_a (N, 3), points_b (M, 3) m with their cKDTrees; ``gaps``: their :func:`scan_gaps`
    when already measured (the sample's distances are read from them).
    """
    if config.surface_tolerance != "auto":
        return float(config.surface_tolerance)
    rng = np.random.default_rng(0)
    sampled = []
    for k, (pts, other) in enumerate(((points_a, tree_b), (points_b, tree_a))):
        pick = rng.permutation(len(pts))[:GAP_SAMPLE]
        if gaps is not None:
            d = gaps[k][pick]
        else:
            d, _ = other.query(pts[pick], distance_upper_bound=GAP_CAP, workers=-1)
        sampled.append(d[np.isfinite(d)])
    sampled = np.concatenate(sampled)
    if sampled.size == 0:
        return float(config.tolerance_max)
    return float(np.clip(config.tolerance_factor * np.median(sampled), config.tolerance_min, config.tolerance_max))


def shown_depth(scan: Scan, own_tree: cKDTree, detections: list, config: DetectionConfig) -> np.ndarray:
    """(N,) float: per scan point, the smallest depth (m) at which a changed pixel of this side
    shows it (``inf``: none does).

    ``detections``: per view, either a pair (K,) int point indices and (K,) depths (m), from a
    render that records which point each pixel shows, or a (K, 4) array of back-projected
    changed pixels (x, y, z in m, and the pixel's depth in m). A back-projected pixel centre lies
    off the surface (1.6-2.5 cm on splatted real point clouds), so those are merged on a
    ``dedup_voxel`` grid and snapped to the nearest scan point (within 2 spacings + 1 cm).
    """
    n = len(scan.points)
    depth = np.full(n, np.inf)
    pairs = [d for d in detections if isinstance(d, tuple)]
    rows = [d for d in detections if not isinstance(d, tuple)]
    if pairs:
        idx = np.concatenate([p[0] for p in pairs])
        np.minimum.at(depth, idx, np.concatenate([p[1] for p in pairs]).astype(np.float64))
    if rows:
        det = dedup(np.concatenate(rows), config.dedup_voxel)
        snap, j = own_tree.query(det[:, :3], distance_upper_bound=2 * scan.spacing + 0.01, workers=-1)
        ok = np.isfinite(snap)
        np.minimum.at(depth, j[ok], det[ok, 3])
    return depth


def changed_scan_points(scan: Scan, other_tree: cKDTree, depth: np.ndarray,
                        tolerance: float, config: DetectionConfig, gap: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: the scan's points that step 1 finds changed.

    ``depth`` (N,): :func:`shown_depth` of this side. A point a changed pixel shows is changed
    when the other scan has no point within ``tolerance + tolerance_per_range2 x depth^2`` of it
    (the smallest depth of the views that flag it). Points within ``assign_radius`` (default 1.5
    spacings) of a changed point that are themselves that far from the other scan are changed
    too (a point no view shows directly). Clusters of fewer than ``min_cluster_points`` kept
    points are dropped first (:func:`drop_specks`). ``gap``: this side's :func:`scan_gaps` when
    already measured.
    """
    n = len(scan.points)
    shown = np.flatnonzero(np.isfinite(depth))
    allowed = np.full(n, np.inf)
    allowed[shown] = tolerance + config.tolerance_per_range2 * depth[shown] ** 2
    d = _gaps_of(shown, scan.points, other_tree, gap, allowed[shown])
    changed = np.zeros(n, dtype=bool)
    changed[shown[d > allowed[shown]]] = True
    changed = drop_specks(scan.points, changed, config.min_cluster_points)
    if not changed.any():
        return changed
    seeds = np.flatnonzero(changed)
    radius = config.assign_radius or 1.5 * scan.spacing
    d, k = cKDTree(scan.points[seeds]).query(scan.points, distance_upper_bound=radius, workers=-1)
    near = np.flatnonzero(np.isfinite(d) & ~changed)
    if len(near):
        limit = allowed[seeds[k[near]]]
        d = _gaps_of(near, scan.points, other_tree, gap, limit)
        changed[near[d > limit]] = True
    return changed


SPECK_VOXEL = 0.1   # m: the grid on which changed points are clustered to find specks


def drop_specks(points: np.ndarray, changed: np.ndarray, min_points: int) -> np.ndarray:
    """(N,) bool ``changed`` without the clusters of fewer than ``min_points`` changed points
    (26-connected components of the changed points on a ``SPECK_VOXEL`` grid). points (N, 3) m."""
    idx = np.flatnonzero(changed)
    if min_points <= 1 or not len(idx):
        return changed
    from .objects import voxel_components
    comp = voxel_components(points[idx], SPECK_VOXEL)
    sizes = np.bincount(comp)
    out = np.zeros_like(changed)
    out[idx[sizes[comp] >= min_points]] = True
    return out
