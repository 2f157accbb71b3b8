"""Step 3: supervoxel labelling by geometric transformation consistency.

Nodes are the supervoxels of both scans (two disjoint graphs in one problem), edges
the supervoxel adjacencies (``pipeline/supervoxels.py``).

**Unaries (paper).** p(changed) = ``p_changed_detected`` (0.8) for a supervoxel that holds
initially changed points (more than ``min_changed_share`` of its points), else
``p_changed_other`` (0.5); costs are -log p.

**Consistency under T (our precise definition).** T maps reference to rescan
coordinates. A reference point p is *carried onto the rescan by T* when the rescan has a
point within ``consistency_tolerance`` (tau) of T p; a rescan point q when the reference
has one within tau of T^-1 q. Let s_T(v) be the share of supervoxel v's points carried by
T, and s_I(v) the share carried by the identity. v is *consistent under T* when
s_T(v) >= ``consistency_share`` and s_I(v) < ``consistency_share``: T explains where v
went and "nothing moved" does not. (Without the second condition a floor or wall would
be consistent under every motion parallel to it.)

**Pairwise (paper).** A Potts term of weight ``potts_weight`` on every edge whose two
supervoxels are both consistent under T; no term elsewhere.

**Solver (paper, default ``graphcut``).** For each T the binary labelling minimising
unaries + Potts is found exactly by one s-t min cut (PyMaxflow); the changed sets of all
transforms are fused by union. Changes with no transform (added, removed) survive through
their unaries. Ties (p = 0.5) resolve to "static" unless a consistent path joins the
supervoxel to a detected one, so change spreads exactly across consistent neighbours.

**Released code's variant (``cutpursuit``).** One graph whose edges are the union over
the top-k transforms of the consistent edges, KL fidelity (smoothing ``cp_kl_smoothing``)
plus a d1 total variation of weight ``cp_lambda``, solved by Landrieu's cut pursuit
(``pycut-pursuit``, optional extra ``cutpursuit``); changed where p(changed) > 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import maxflow
import numpy as np
from scipy.spatial import cKDTree

from .config import OptimizationConfig
from .detection import GAP_CAP
from .errors import InputError
from .io import transform_points


@dataclass(frozen=True)
class SideGraph:
    """One scan's supervoxel graph with its step-1 evidence.

    points (N, 3); labels (N,) supervoxel id per point (0..M-1); edges (E, 2);
    changed (N,) bool initially changed points; other_tree: cKDTree of the other scan's points;
    gap (N,) or None: each point's distance (m) to the other scan where step 1 measured it
    (:func:`pipeline.detection.scan_gaps`: ``inf`` from ``GAP_CAP`` on), read instead of queried.
    """

    points: np.ndarray
    labels: np.ndarray
    edges: np.ndarray
    changed: np.ndarray
    other_tree: cKDTree
    gap: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0


@dataclass(frozen=True)
class Labelling:
    """Result of step 3 for one side.

    changed (M,) bool fused labelling; seeds (M,) bool supervoxels holding detections;
    consistent (K, M) bool consistency under each of the K transforms;
    by_transform (K, M) bool changed set of each transform's cut.
    """

    changed: np.ndarray
    seeds: np.ndarray
    consistent: np.ndarray
    by_transform: np.ndarray


def carried_share(side: SideGraph, matrix: np.ndarray, tau: float, where: np.ndarray | None = None) -> np.ndarray:
    """(M,) share of each supervoxel's points that ``matrix`` carries within tau of the other scan.
    With ``where`` (M,) bool only those supervoxels' shares are computed (the others are 0)."""
    points, labels, gap = side.points, side.labels, side.gap
    if where is not None:
        keep = where[labels]
        points, labels = points[keep], labels[keep]
        gap = gap[keep] if gap is not None else None
    if matrix is None and gap is not None and tau <= GAP_CAP:
        hit = (gap < tau).astype(np.float64)   # what a query bounded by tau finds (strictly within)
    else:
        moved = transform_points(matrix, points) if matrix is not None else points
        d, _ = side.other_tree.query(moved, distance_upper_bound=tau, workers=-1)
        hit = np.isfinite(d).astype(np.float64)
    m = side.count
    return np.bincount(labels, weights=hit, minlength=m) / np.maximum(np.bincount(labels, minlength=m), 1)


def seed_supervoxels(side: SideGraph, min_share: float) -> np.ndarray:
    """(M,) bool: supervoxels with initially changed points (share > ``min_share``)."""
    m = side.count
    n_changed = np.bincount(side.labels, weights=side.changed.astype(np.float64), minlength=m)
    share = n_changed / np.maximum(np.bincount(side.labels, minlength=m), 1)
    return (n_changed > 0) & (share > min_share)


def potts_min_cut(p_changed: np.ndarray, edges: np.ndarray, weight: float) -> np.ndarray:
    """Exact binary labelling minimising sum -log p(label) + weight * [l_i != l_j] over edges.

    p_changed (M,) in (0, 1); edges (E, 2). Returns (M,) bool (True = changed). Ties resolve
    to static: "changed" is the sink side, and nodes no residual path joins to either terminal
    are reported on the source side by the Boykov-Kolmogorov solver.
    """
    m = len(p_changed)
    cost_changed = -np.log(p_changed)
    cost_static = -np.log1p(-p_changed)
    g = maxflow.Graph[float](m, len(edges))
    nodes = g.add_nodes(m)
    base = np.minimum(cost_changed, cost_static)
    # a node in the sink segment (changed) pays its source capacity, and vice versa
    g.add_grid_tedges(nodes, cost_changed - base, cost_static - base)
    if len(edges):
        w = np.full(len(edges), float(weight))
        g.add_edges(nodes[edges[:, 0]], nodes[edges[:, 1]], w, w)
    g.maxflow()
    return g.get_grid_segments(nodes).astype(bool)


def label_side(side: SideGraph, transforms: list[np.ndarray], config: OptimizationConfig,
               inverse: bool) -> Labelling:
    """Per-transform cuts on one side. ``inverse``: apply T^-1 (rescan side)."""
    seeds = seed_supervoxels(side, config.min_changed_share)
    p = np.where(seeds, config.p_changed_detected, config.p_changed_other)
    s_id = carried_share(side, None, config.consistency_tolerance)
    # only a supervoxel the other scan does not already hold in place can be consistent with a
    # motion: its share under each transform is all that is measured
    open_ = s_id < config.consistency_share
    k, m = len(transforms), side.count
    consistent = np.zeros((k, m), dtype=bool)
    by_t = np.zeros((k, m), dtype=bool)
    for i, t in enumerate(transforms):
        mat = np.linalg.inv(t) if inverse else t
        s_t = carried_share(side, mat, config.consistency_tolerance, where=open_)
        consistent[i] = (s_t >= config.consistency_share) & open_
        if config.method == "graphcut":
            e = side.edges
            e = e[consistent[i, e[:, 0]] & consistent[i, e[:, 1]]] if len(e) else e
            by_t[i] = potts_min_cut(p, e, config.potts_weight)
    if config.method == "cutpursuit":
        changed = _cut_pursuit(p, side.edges, consistent, config)
    elif k:
        changed = by_t.any(axis=0)
    else:
        changed = potts_min_cut(p, np.zeros((0, 2), dtype=np.int64), config.potts_weight)
    return Labelling(changed, seeds, consistent, by_t)


def optimize(reference: SideGraph, rescan: SideGraph, transforms: list[np.ndarray],
             config: OptimizationConfig | None = None) -> tuple[Labelling, Labelling]:
    """Step 3 on both sides; transforms are 4x4 reference -> rescan."""
    config = config or OptimizationConfig()
    return (label_side(reference, transforms, config, inverse=False),
            label_side(rescan, transforms, config, inverse=True))


def _cut_pursuit(p: np.ndarray, edges: np.ndarray, consistent: np.ndarray,
                 config: OptimizationConfig) -> np.ndarray:
    try:
        from pycut_pursuit.cp_d1_lsx import cp_d1_lsx  # type: ignore
    except ImportError:
        raise InputError("optimization.method='cutpursuit' needs pycut-pursuit built against this numpy: "
                         "make install-cutpursuit", "missing_extra") from None
    m = len(p)
    if len(edges) and len(consistent):
        ok = (consistent[:, edges[:, 0]] & consistent[:, edges[:, 1]]).any(axis=0)
        e = edges[ok]
    else:
        e = np.zeros((0, 2), dtype=np.int64)
    # forward-star graph, both directions not needed (undirected edges listed once)
    order = np.argsort(e[:, 0], kind="stable") if len(e) else np.zeros(0, dtype=np.int64)
    e = e[order]
    first_edge = np.zeros(m + 1, dtype=np.uint32)
    if len(e):
        np.add.at(first_edge, e[:, 0] + 1, 1)
    first_edge = np.cumsum(first_edge).astype(np.uint32)
    adj = e[:, 1].astype(np.uint32) if len(e) else np.zeros(0, dtype=np.uint32)
    y = np.asfortranarray(np.stack([1 - p, p]).astype(np.float64))
    out = cp_d1_lsx(config.cp_kl_smoothing, y, first_edge, adj,
                    edge_weights=np.full(len(adj), config.cp_lambda, dtype=np.float64), verbose=0)
    comp, rx = out[0], out[1]
    x = np.asarray(rx)[:, np.asarray(comp)]
    return x[1] > 0.5
