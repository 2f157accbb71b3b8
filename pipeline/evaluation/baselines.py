"""The paper's baselines, as methods of the same pipeline (``detect_changes(method=...)``).

- ``palazzolo`` (Palazzolo & Stachniss): step 1 only; the initially changed points become
  objects through :func:`pipeline.objects.extract_objects` with no transform (in
  ``pipeline/pipeline.py``, nothing to add here).
- ``taneja`` (Taneja et al.): step 1, then a binary labelling of a voxel grid of each scan
  by one s-t min cut (PyMaxflow). Unaries: p(changed) = ``p_detected`` for a voxel holding
  initially changed points, ``p_other`` elsewhere. Pairwise, between 6-neighbouring occupied
  voxels i, j (Taneja et al.'s colour term): gamma / (sum over images of ||rgb_i - rgb_j||^2 + 1). We have
  scans, not images: the sum runs over the two scans, each contributing the squared difference
  of the two voxels' mean colours (in [0, 1]) when it has points in both (no colour: 0).
  ``p_other`` must be below 0.5: with 0.5 every voxel connected to a detection would tie and
  the cheapest cut labels the whole connected scene changed.
- ``ransac-inliers``: the scan points within ``radius`` of the (thinned) points supporting the
  iterative RANSAC's transforms are changed; objects by ``extract_objects`` with those transforms.
- ``gt-transforms``: ours with the ground-truth transforms (``pipeline/pipeline.py``).
- ``c2c``: the practitioner's peer, as CloudCompare's cloud-to-cloud distance: the points of
  each scan whose nearest point in the other scan is farther than ``distance`` (5 cm) are
  changed; each side's changed points are split by Euclidean clustering (connected components
  of the graph linking points closer than ``tolerance``, at least twice the scan's spacing)
  and clusters of fewer than ``min_points`` points are dropped; each reference-side cluster is
  ``removed``, each rescan-side cluster ``added``. No moves, no transforms, no rendering.
"""

from __future__ import annotations

from dataclasses import dataclass

import maxflow
import numpy as np
from scipy.spatial import cKDTree

from ..scan import Scan


@dataclass(frozen=True)
class C2CConfig:
    distance: float = 0.05       # m, the cloud-to-cloud distance above which a point is changed
    tolerance: float = 0.07      # m, Euclidean clustering's link distance (at least 2 x the spacing)
    min_points: int = 30         # smaller clusters are noise


def c2c_changed(points: np.ndarray, other: np.ndarray, distance: float) -> np.ndarray:
    """(N,) bool: the (N, 3) points (m) whose nearest point of the (M, 3) ``other`` cloud is
    farther than ``distance`` (m); all of them when ``other`` is empty."""
    if len(other) == 0:
        return np.ones(len(points), dtype=bool)
    d, _ = cKDTree(other).query(points, distance_upper_bound=distance)
    return ~np.isfinite(d)


def euclidean_clusters(points: np.ndarray, tolerance: float, min_points: int) -> np.ndarray:
    """(N,) cluster id of each (N, 3) point (m), -1 for clusters of fewer than ``min_points``:
    connected components of the graph linking points closer than ``tolerance`` (m); ids 0, 1, ...
    by decreasing size."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(tolerance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    sizes = np.bincount(comp)
    order = np.argsort(-sizes, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out = rank[comp]
    out[sizes[comp] < min_points] = -1
    return out


def c2c_objects(reference: Scan, rescan: Scan, config: C2CConfig | None = None) -> list:
    """The c2c baseline's objects (:class:`pipeline.objects.ChangedObject`, ids 0, 1, ...): one
    ``removed`` object per reference-side cluster, one ``added`` per rescan-side cluster, score
    1 (see the module docstring)."""
    from ..objects import ChangedObject, ObjectSide
    config = config or C2CConfig()
    out = []
    for side, scan, other in (("reference", reference, rescan), ("rescan", rescan, reference)):
        changed = np.flatnonzero(c2c_changed(scan.points, other.points, config.distance))
        tol = max(config.tolerance, 2.0 * scan.spacing)
        labels = euclidean_clusters(scan.points[changed], tol, config.min_points)
        for k in range(int(labels.max(initial=-1)) + 1):
            idx = changed[labels == k]
            s = ObjectSide(scan.points[idx], None if scan.colors is None else scan.colors[idx], idx)
            out.append(ChangedObject(len(out), "removed" if side == "reference" else "added", 1.0, None,
                                     s if side == "reference" else None, s if side == "rescan" else None))
    return out


@dataclass(frozen=True)
class TanejaConfig:
    voxel: float = 0.05          # m, about 2.5 x the 2 cm working spacing
    p_detected: float = 0.8      # the paper's unary for detected evidence
    p_other: float = 0.3
    gamma: float = 1.0


def _voxel_index(points: np.ndarray, voxel: float, origin: np.ndarray):
    key = np.floor((points - origin) / voxel).astype(np.int64)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)


def _mean_per(inv: np.ndarray, n: int, values: np.ndarray) -> np.ndarray:
    cnt = np.maximum(np.bincount(inv, minlength=n), 1)
    return np.stack([np.bincount(inv, weights=values[:, k], minlength=n) for k in range(values.shape[1])], 1) / cnt[:, None]


def _neighbour_edges(keys: np.ndarray) -> np.ndarray:
    """(E, 2) pairs of 6-neighbouring voxel keys (indices into ``keys``, sorted unique rows)."""
    span = keys.max(axis=0) + 2
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    order = np.argsort(flat)
    sflat = flat[order]
    out = []
    for off in (span[1] * span[2], span[2], 1):
        pos = np.searchsorted(sflat, flat + off)
        pos = np.minimum(pos, len(sflat) - 1)
        hit = sflat[pos] == flat + off
        out.append(np.stack([np.flatnonzero(hit), order[pos[hit]]], 1))
    return np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)


def taneja_side(scan: Scan, other: Scan, changed: np.ndarray, config: TanejaConfig | None = None) -> np.ndarray:
    """(N,) bool changed points of ``scan`` after the voxel graph cut."""
    config = config or TanejaConfig()
    if len(scan.points) == 0 or not changed.any():
        return np.zeros(len(scan.points), dtype=bool)
    origin = np.minimum(scan.points.min(axis=0), other.points.min(axis=0)) - config.voxel
    keys, inv = _voxel_index(scan.points, config.voxel, origin)
    n = len(keys)
    seeds = np.bincount(inv, weights=changed.astype(np.float64), minlength=n) > 0
    p = np.where(seeds, config.p_detected, config.p_other)
    edges = _neighbour_edges(keys)
    colour_sq = np.zeros(len(edges))
    if scan.colors is not None and len(edges):
        col = _mean_per(inv, n, scan.colors)
        colour_sq += ((col[edges[:, 0]] - col[edges[:, 1]]) ** 2).sum(axis=1)
    if other.colors is not None and len(edges):
        okey = np.floor((other.points - origin) / config.voxel).astype(np.int64)
        # the other scan's mean colour in the same voxels, where it has points
        allk = np.concatenate([keys, okey])
        _, ainv = np.unique(allk, axis=0, return_inverse=True)
        ainv = ainv.reshape(-1)
        m = int(ainv.max()) + 1
        ocol = _mean_per(ainv[n:], m, other.colors)
        ohas = np.bincount(ainv[n:], minlength=m) > 0
        si = ainv[:n]                      # this scan's voxels in the joint index
        both = ohas[si[edges[:, 0]]] & ohas[si[edges[:, 1]]]
        d = ((ocol[si[edges[:, 0]]] - ocol[si[edges[:, 1]]]) ** 2).sum(axis=1)
        colour_sq += np.where(both, d, 0.0)
    w = config.gamma / (colour_sq + 1.0)
    cost_changed, cost_static = -np.log(p), -np.log1p(-p)
    base = np.minimum(cost_changed, cost_static)
    g = maxflow.Graph[float](n, len(edges))
    nodes = g.add_nodes(n)
    g.add_grid_tedges(nodes, cost_changed - base, cost_static - base)
    if len(edges):
        g.add_edges(nodes[edges[:, 0]], nodes[edges[:, 1]], w, w)
    g.maxflow()
    voxel_changed = g.get_grid_segments(nodes).astype(bool)
    return voxel_changed[inv]


def taneja_labels(reference: Scan, rescan: Scan, initial, config: TanejaConfig | None = None):
    """(reference_changed, rescan_changed) point masks of the Taneja baseline."""
    config = config or TanejaConfig()
    return (taneja_side(reference, rescan, initial.reference_changed, config),
            taneja_side(rescan, reference, initial.rescan_changed, config))


def ransac_inlier_labels(reference: Scan, rescan: Scan, sides, transforms, radius: float):
    """(reference_changed, rescan_changed): scan points within ``radius`` of an inlier of a
    dominant transform (``sides``: the (points, descriptors) matched in step 2)."""
    out = []
    for k, scan in enumerate((reference, rescan)):
        pts = [sides[k][0][t.inlier_index[:, k]] for t in transforms
               if t.inlier_index is not None and len(t.inlier_index)]
        if not pts:
            out.append(np.zeros(len(scan.points), dtype=bool))
            continue
        d, _ = cKDTree(np.concatenate(pts)).query(scan.points, distance_upper_bound=radius)
        out.append(np.isfinite(d))
    return tuple(out)
