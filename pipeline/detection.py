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

Tolerance to misalignment: a back-projected point closer than ``surface_tolerance`` to
the other scan's surface is dropped. At grazing angles a centimetre of misalignment makes
a large depth difference, but the point still lies on the other scan's surface.

The detections of all views are merged on a ``dedup_voxel`` grid; scan points within
``assign_radius`` of a detection of their side are *initially changed*.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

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
    """

    reference_points: np.ndarray
    rescan_points: np.ndarray
    reference_changed: np.ndarray
    rescan_changed: np.ndarray
    threshold: float
    valid_pixels: int
    changed_pixels: int
    coverage: float


def render_depths(scan: Scan, cameras: list[Camera], splat_radius: float,
                  progress: Callable[[float], None] | None = None) -> list[np.ndarray]:
    """Depth maps (H_i, W_i) float32 of ``scan`` from every camera (``inf`` = no hit)."""
    renderer = DepthRenderer(scan, splat_radius)
    out = []
    for i, cam in enumerate(cameras):
        out.append(renderer.render(cam))
        if progress:
            progress((i + 1) / len(cameras))
    return out


def difference_threshold(diffs: np.ndarray, config: DetectionConfig) -> float:
    """GHT threshold (m) of pooled absolute depth differences, never below ``min_difference``."""
    if diffs.size == 0:
        return float("inf")
    counts, centres = histogram(diffs, config.histogram_bins, config.max_difference)
    counts = counts / counts.sum()
    t, _ = ght(counts, centres, config.ght_nu, config.ght_tau, config.ght_kappa, config.ght_omega)
    return float(max(t, config.min_difference))


def dedup(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the mean) per occupied voxel of size ``voxel`` (m)."""
    if len(points) == 0:
        return points.reshape(0, 3)
    key = np.floor(points / voxel).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.stack([np.bincount(inv, weights=points[:, i], minlength=len(counts)) for i in range(3)], axis=1)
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
                           depths: tuple[list[np.ndarray], list[np.ndarray]] | None = None) -> InitialDetections:
    """Step 1 on two aligned scans seen from ``cameras`` (see module docstring).

    ``depths`` may pass pre-rendered (reference, rescan) depth lists; else they are rendered.
    ``progress`` receives the fraction of this step done.
    """
    config = config or DetectionConfig()
    if depths is None:
        def sub(a, b):
            return (lambda f: progress(a + (b - a) * f)) if progress else None
        d_s = render_depths(reference, cameras, config.splat_radius_factor * reference.spacing, sub(0.0, 0.4))
        d_r = render_depths(rescan, cameras, config.splat_radius_factor * rescan.spacing, sub(0.4, 0.8))
    else:
        d_s, d_r = depths
    diffs = []
    for a, b in zip(d_s, d_r):
        valid = np.isfinite(a) & np.isfinite(b)
        diffs.append(np.abs(a[valid] - b[valid]))
    pooled = np.concatenate(diffs) if diffs else np.zeros(0)
    threshold = difference_threshold(pooled, config)

    ref_pts, res_pts, changed_px = [], [], 0
    for a, b, cam in zip(d_s, d_r, cameras):
        valid = np.isfinite(a) & np.isfinite(b)
        diff = np.where(valid, a, 0.0) - np.where(valid, b, 0.0)
        changed = valid & (np.abs(diff) > threshold)
        changed_px += int(changed.sum())
        ref_nearer = changed & (a < b)
        res_nearer = changed & (b < a)
        if ref_nearer.any():
            ref_pts.append(backproject(a, cam, ref_nearer))
        if res_nearer.any():
            res_pts.append(backproject(b, cam, res_nearer))
    if progress:
        progress(0.9)
    ref_pts = dedup(np.concatenate(ref_pts), config.dedup_voxel) if ref_pts else np.zeros((0, 3))
    res_pts = dedup(np.concatenate(res_pts), config.dedup_voxel) if res_pts else np.zeros((0, 3))
    ref_tree, res_tree = cKDTree(reference.points), cKDTree(rescan.points)
    if config.surface_tolerance > 0:
        if len(ref_pts):
            ref_pts = ref_pts[res_tree.query(ref_pts)[0] > config.surface_tolerance]
        if len(res_pts):
            res_pts = res_pts[ref_tree.query(res_pts)[0] > config.surface_tolerance]
    radius = config.assign_radius or 1.5 * max(reference.spacing, rescan.spacing)
    ref_changed = _near(reference.points, ref_pts, radius)
    res_changed = _near(rescan.points, res_pts, radius)
    sample = reference.points[np.random.default_rng(0).permutation(len(reference.points))[:20000]]
    coverage = float(seen_mask(sample, d_s, cameras, 3 * reference.spacing + 0.01).mean())
    if progress:
        progress(1.0)
    return InitialDetections(ref_pts, res_pts, ref_changed, res_changed, threshold,
                             int(pooled.size), changed_px, coverage)


def _near(points: np.ndarray, targets: np.ndarray, radius: float) -> np.ndarray:
    if len(targets) == 0:
        return np.zeros(len(points), dtype=bool)
    d, _ = cKDTree(targets).query(points, distance_upper_bound=radius)
    return np.isfinite(d)
