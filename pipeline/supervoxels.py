"""VCCS supervoxels (Papon et al., CVPR 2013, "Voxel Cloud Connectivity Segmentation").

Written with numpy and scipy only (no PCL, no compiled helpers); every step is
vectorised over voxels or over voxel-adjacency edges. The algorithm:

1. **Voxelise** the cloud at the voxel resolution ``r_v`` on a grid anchored at the
   world origin (so two aligned scans of one scene share the grid). Per voxel: centroid,
   mean colour, normal. Voxel adjacency is the 26-neighbourhood of the grid.
2. **Seed** on a grid of spacing ``R_seed`` (``seed_resolution``), also anchored at the
   origin: in every occupied seed cell the voxel nearest the cell centre is a seed. As in
   VCCS/PCL, a seed is dropped when fewer than ``0.05 * pi * (R_seed/2)^2 / r_v^2`` voxels
   (5 % of a planar slice through its search sphere) lie within ``R_seed / 2`` of it.
3. **Flow-constrained clustering.** Supervoxels grow outward one voxel hop at a time
   through the voxel adjacency only (they never jump across a gap). A voxel ``v`` is
   owned by the supervoxel ``k`` with the smallest

   ``D = sqrt(w_c * Dc^2 / m^2 + w_s * Ds^2 / (3 R_seed^2) + w_n * Dn^2)``

   where ``Dc`` is the Euclidean RGB distance with channels in [0, 1] (so
   ``Dc`` is in [0, sqrt(3)]), ``Ds`` the distance (m) from ``v`` to the centre of ``k``,
   ``Dn = 1 - |n_v . n_k|``, and ``w_c, w_s, w_n`` the colour, spatial and normal
   importances. The colour normaliser is ``m = 1`` (:data:`COLOUR_NORMALISER`): one full
   channel of difference costs the whole colour importance, as in PCL, which divides the
   8-bit RGB distance by 255. A supervoxel only considers voxels within ``R_seed`` of its
   centre (its search volume) and at most ``ceil(1.8 R_seed / r_v)`` hops from its seed
   (PCL's depth). Each hop evaluates, for the voxels whose owner changed in the previous
   hop, all their edges at once and keeps the best candidate per voxel; a voxel already
   owned changes hands only to a strictly smaller ``D``. After each round the
   supervoxels are recentred (mean voxel position, colour and sign-aligned normal), the
   owned voxel nearest each new centre becomes the new seed, and the growth is run again:
   ``refinement_iterations`` rounds in all.
4. **Unreached voxels.** A surface can get no seed of its own (a second surface within
   one seed cell, e.g. a plane 5 cm under another: the seed cell's centre is nearer the
   other). Seeding (same rule) and clustering are therefore run again on the voxels no
   supervoxel reached, leaving the owned voxels untouched (up to 3 passes). What is still
   unreached (isolated voxels, fragments under the seed density) becomes small
   supervoxels, one per connected component, so that every point is labelled.
5. **Adjacency**: two supervoxels are adjacent when any of their voxels are
   26-neighbours. Labels are mapped back to the points and made contiguous.

Voxel normals, when none are given, are the smallest-eigenvalue direction of the
covariance of the voxel centroids in the voxel's 2-ring (itself, its 26-neighbours and
theirs, with multiplicity: the row of ``I + A + A^2``), which is PCL's VCCS neighbourhood.

Speed (2-core development machine, numpy 2.4, single-threaded): a 219k-point room (floor,
ceiling, four walls and three boxes, uniformly random samples at 2 cm spacing, colours, no
normals, seed 0.1 m, voxel 2 cm, 138k voxels, 8.6k supervoxels) takes 1.6 s of CPU time
(2.1 s wall on an idle machine; normals 0.4 s of it); 875k points at 1 cm
(voxel 1 cm): 6.7 s of CPU time. The cost grows about linearly with the number of voxels.

Notes
-----
- As in VCCS, a supervoxel is not guaranteed to be connected: a voxel can be taken over
  by a nearer centre after others were reached through it (0.3 % of the voxels of the
  room above lie in such detached pieces).
- With uniformly random samples and a voxel of 1.0 x their spacing, about 37 % of the
  cells of a flat surface are empty and a few voxels (0.1 %) have no occupied
  26-neighbour; they become tiny supervoxels without edges. A voxel of 1.25-1.5 x the
  spacing removes them.

Deviations from VCCS / PCL
--------------------------
- Colour is RGB in [0, 1], not CIELab; the distance combines the squared terms as in the
  paper (PCL adds the unsquared terms).
- Growth is synchronous: in one hop all supervoxels propose at once and each voxel takes
  the best proposal (PCL expands the supervoxels one after the other within a hop).
- A hard spatial search limit ``Ds <= R_seed`` is applied on top of PCL's hop limit.
- Unreached voxels get further seeding passes and are finally kept as small
  supervoxels (PCL leaves them unlabelled).
- Seeds are the voxel nearest each seed cell's centre *within* the cell (PCL searches
  all voxels, which can pick one in a neighbouring cell).
- The voxel and seed grids are anchored at the world origin (PCL: at the cloud's
  bounding box).
- 'auto' without a given spacing estimates it from the local density
  (:func:`estimate_spacing`), not as the median nearest-neighbour distance, which is
  about half the spacing on uniformly random samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .config import SupervoxelConfig
from .errors import InputError

__all__ = ["Supervoxels", "compute_supervoxels", "estimate_spacing", "COLOUR_NORMALISER"]

#: Colour normaliser ``m`` of the VCCS distance, for RGB channels in [0, 1].
COLOUR_NORMALISER = 1.0

#: Lower bound (m) of the 'auto' voxel resolution (the released code's fixed value).
_MIN_AUTO_VOXEL = 0.008

_SPACING_SAMPLE = 20_000
_SPACING_K = 6
_EXTRA_PASSES = 3  # seeding passes over voxels the main clustering did not reach


@dataclass(frozen=True)
class Supervoxels:
    """A supervoxel segmentation of a point cloud.

    Attributes
    ----------
    labels : (N,) int64 ndarray
        Supervoxel id of every input point; ids are ``0 .. M-1``, all used.
    centroids : (M, 3) float64 ndarray
        Mean position (m) of each supervoxel's points.
    edges : (E, 2) int64 ndarray
        Undirected adjacency: rows ``(i, j)`` with ``i < j``, unique, sorted
        lexicographically. Two supervoxels are adjacent when any of their voxels are
        26-neighbours on the voxel grid.
    voxel_size : float
        Voxel resolution (m) actually used.
    """

    labels: np.ndarray
    centroids: np.ndarray
    edges: np.ndarray
    voxel_size: float

    @property
    def count(self) -> int:
        """Number of supervoxels ``M``."""
        return int(self.centroids.shape[0])


def estimate_spacing(points: np.ndarray, sample: int = _SPACING_SAMPLE, seed: int = 0) -> float:
    """Mean point spacing (m) of a surface sampling: ``sqrt(surface area per point)``.

    Estimated from the local density: for a random subsample of the points, the distance
    ``r_k`` to the k-th (k = 6) nearest other point gives an area per point of
    ``pi r_k^2 / k``; the result is the median over the subsample of ``r_k sqrt(pi / k)``.
    This is about 1.0 x the spacing both for a regular grid and for uniformly random
    samples (for which the median nearest-neighbour distance is only about 0.47 x the
    spacing, which as a voxel size would leave the voxel graph in pieces).

    Parameters
    ----------
    points : (N, 3) float64 ndarray
        Positions (m).
    sample : int
        At most this many points are queried (all of them are searched).
    seed : int
        Seed of the subsample (the result is deterministic for a seed).

    Returns
    -------
    float
        The spacing (m); 0.0 with fewer than two distinct points.
    """
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    if n < 2:
        return 0.0
    k = min(_SPACING_K, n - 1)
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(n, size=sample, replace=False)) if n > sample else np.arange(n)
    d, _ = cKDTree(points).query(points[idx], k=k + 1)
    d = d[:, k]
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d) * np.sqrt(np.pi / k)) if d.size else 0.0


def compute_supervoxels(points: np.ndarray, colors: np.ndarray | None = None,
                        normals: np.ndarray | None = None,
                        config: SupervoxelConfig | None = None,
                        spacing: float | None = None) -> Supervoxels:
    """VCCS supervoxels of a point cloud.

    A pure function: the output depends only on the arguments (no randomness beyond the
    fixed-seed subsample of :func:`estimate_spacing`).

    Parameters
    ----------
    points : (N, 3) float ndarray
        Positions (m), finite.
    colors : (N, 3) ndarray or None
        RGB in [0, 1] (a ``uint8`` array is read as 0-255). None: the colour term is
        left out.
    normals : (N, 3) ndarray or None
        Point normals (orientation does not matter); a voxel's normal is the normalised
        sum of its points' normals, flipped to agree. None: estimated on the voxel
        centroids by PCA over each voxel's 2-ring of 26-neighbours.
    config : SupervoxelConfig or None
        Resolutions and importances; None = the defaults.
    spacing : float or None
        Point spacing (m), used only by ``voxel_resolution='auto'``
        (= max(0.008, auto_voxel_factor x spacing)); None = :func:`estimate_spacing` of ``points``.

    Returns
    -------
    Supervoxels
        Labels per point, centroids, adjacency edges and the voxel size used.

    Raises
    ------
    InputError
        When arrays have the wrong shape, hold non-finite values, or colours are out of
        [0, 1].
    """
    cfg = config if config is not None else SupervoxelConfig()
    pts, rgb, nrm = _check_inputs(points, colors, normals)
    n = pts.shape[0]

    if cfg.voxel_resolution == "auto":
        sp = estimate_spacing(pts) if spacing is None else float(spacing)
        if not np.isfinite(sp) or sp < 0:
            raise InputError(f"spacing must be a finite non-negative length, got {spacing!r}")
        vs = max(_MIN_AUTO_VOXEL, cfg.auto_voxel_factor * sp)
    else:
        vs = float(cfg.voxel_resolution)
        if not vs > 0:
            raise InputError(f"voxel_resolution must be positive, got {vs!r}")
    if n == 0:
        return Supervoxels(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2), np.int64), vs)

    seed_res = float(cfg.seed_resolution)

    # 1. voxels and their adjacency
    ijk_pts = np.floor(pts / vs).astype(np.int64)
    vox_key, p2v, dims = _voxel_keys(ijk_pts)
    nv = vox_key.shape[0]
    cnt = np.bincount(p2v, minlength=nv).astype(np.float64)
    vxyz = _mean_by(p2v, pts, cnt)
    vrgb = _mean_by(p2v, rgb, cnt) if rgb is not None else None
    if nrm is not None:
        vnrm = _voxel_normals_from_points(p2v, nrm, nv)
    src, dst = _grid_adjacency(vox_key, dims)           # directed, both ways
    if nrm is None:
        vnrm = _adjacency_normals(vxyz, src, dst)
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    indptr = np.concatenate(([0], np.cumsum(np.bincount(src, minlength=nv)))).astype(np.int64)

    # 2.-3. seeds, flow-constrained clustering
    weights = (float(cfg.color_importance) / COLOUR_NORMALISER ** 2 if vrgb is not None else 0.0,
               float(cfg.spatial_importance) / (3.0 * seed_res ** 2),
               float(cfg.normal_importance))
    max_hops = int(np.ceil(1.8 * seed_res / vs))
    grow = dict(vxyz=vxyz, vrgb=vrgb, vnrm=vnrm, indptr=indptr, nbr=dst, weights=weights,
                search_radius=seed_res, max_hops=max_hops, iterations=cfg.refinement_iterations)
    owner = _cluster(_select_seeds(vxyz, seed_res, vs), locked=None, **grow)

    # 3b. surfaces that got no seed (a second surface within one seed cell, e.g. two
    # parallel planes a few cm apart): seed and grow again on the unreached voxels only
    for _ in range(_EXTRA_PASSES):
        free = np.flatnonzero(owner < 0)
        if free.size == 0:
            break
        seeds = free[_select_seeds(vxyz[free], seed_res, vs)]
        if seeds.size == 0:
            break
        extra = _cluster(seeds, locked=owner >= 0, **grow)
        got = extra >= 0
        if not got.any():
            break
        owner[got] = owner.max() + 1 + extra[got]

    # 4. unreached voxels: one supervoxel per connected component
    free = owner < 0
    if free.any():
        k0 = owner.max() + 1 if (~free).any() else 0
        fidx = np.flatnonzero(free)
        pos = np.full(nv, -1, np.int64)
        pos[fidx] = np.arange(fidx.size)
        m = free[src] & free[dst]
        g = coo_matrix((np.ones(int(m.sum()), np.int8), (pos[src[m]], pos[dst[m]])),
                       shape=(fidx.size, fidx.size)).tocsr()
        _, comp = connected_components(g, directed=False)
        owner[fidx] = k0 + comp

    # 5. contiguous labels, point labels, centroids, adjacency
    _, vlab = np.unique(owner, return_inverse=True)
    vlab = vlab.astype(np.int64).ravel()
    m_count = int(vlab.max()) + 1
    labels = vlab[p2v]
    pcnt = np.bincount(labels, minlength=m_count).astype(np.float64)
    centroids = _mean_by(labels, pts, pcnt)
    a, b = vlab[src], vlab[dst]
    keep = a < b
    pair = np.unique(a[keep] * m_count + b[keep])
    edges = np.stack([pair // m_count, pair % m_count], axis=1).astype(np.int64)
    return Supervoxels(labels=labels, centroids=centroids, edges=edges.reshape(-1, 2), voxel_size=vs)


# ----------------------------------------------------------------------------- helpers

def _check_inputs(points, colors, normals):
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise InputError("points hold non-finite values")
    n = pts.shape[0]
    rgb = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (n, 3):
            raise InputError(f"colors must have shape ({n}, 3), got {c.shape}")
        rgb = c.astype(np.float64) / 255.0 if c.dtype == np.uint8 else c.astype(np.float64)
        if not np.isfinite(rgb).all() or (n and (rgb.min() < -1e-6 or rgb.max() > 1 + 1e-6)):
            raise InputError("colors must be finite and in [0, 1]")
    nrm = None
    if normals is not None:
        nm = np.asarray(normals, dtype=np.float64)
        if nm.shape != (n, 3):
            raise InputError(f"normals must have shape ({n}, 3), got {nm.shape}")
        if not np.isfinite(nm).all():
            raise InputError("normals hold non-finite values")
        nrm = nm
    return pts, rgb, nrm


def _voxel_keys(ijk_pts: np.ndarray):
    """Unique voxels of integer cell indices.

    The indices are shifted so that the smallest is 1 and packed into one int64 on a grid
    padded by one cell on each side (so that the offsets -1..1 of the 26-neighbourhood
    never wrap). Returns the sorted packed keys (V,), the point -> voxel index (N,) and
    the padded grid dimensions (3,).
    """
    lo = ijk_pts.min(axis=0)
    shifted = ijk_pts - lo + 1                        # >= 1, so offsets of -1 stay >= 0
    dims = shifted.max(axis=0) + 2
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0 ** 62:
        raise InputError("the cloud is too large for its voxel resolution")
    key = (shifted[:, 0] * dims[1] + shifted[:, 1]) * dims[2] + shifted[:, 2]
    vox_key, p2v = np.unique(key, return_inverse=True)
    return vox_key, p2v.ravel().astype(np.int64), dims


def _grid_adjacency(vox_key: np.ndarray, dims: np.ndarray):
    """Directed 26-neighbour edges (both directions) between occupied voxels."""
    srcs, dsts = [], []
    nv = vox_key.shape[0]
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                off = (dx * dims[1] + dy) * dims[2] + dz
                if off <= 0:                         # half of the offsets; mirror below
                    continue
                q = vox_key + off
                pos = np.searchsorted(vox_key, q)
                pos[pos >= nv] = nv - 1
                hit = np.flatnonzero(vox_key[pos] == q)
                srcs.append(hit)
                dsts.append(pos[hit])
    s = np.concatenate(srcs) if srcs else np.zeros(0, np.int64)
    d = np.concatenate(dsts) if dsts else np.zeros(0, np.int64)
    return np.concatenate([s, d]).astype(np.int64), np.concatenate([d, s]).astype(np.int64)


def _mean_by(index: np.ndarray, values: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Per-group mean of ``values`` (n, 3) for group ``index`` (n,), groups with ``count``."""
    out = np.empty((count.shape[0], values.shape[1]))
    for c in range(values.shape[1]):
        out[:, c] = np.bincount(index, weights=values[:, c], minlength=count.shape[0])
    return out / np.maximum(count, 1.0)[:, None]


def _normalise(v: np.ndarray) -> np.ndarray:
    nrm = np.linalg.norm(v, axis=1, keepdims=True)
    out = np.divide(v, nrm, out=np.zeros_like(v), where=nrm > 1e-12)
    out[nrm[:, 0] <= 1e-12] = (0.0, 0.0, 1.0)
    return out


def _voxel_normals_from_points(p2v: np.ndarray, normals: np.ndarray, nv: int) -> np.ndarray:
    """Per-voxel normal: sum of point normals flipped to agree with the voxel's first one."""
    n = _normalise(normals)
    first = np.full(nv, n.shape[0], np.int64)
    np.minimum.at(first, p2v, np.arange(n.shape[0]))
    ref = n[first][p2v]
    sign = np.where(np.einsum("ij,ij->i", n, ref) < 0, -1.0, 1.0)
    return _normalise(_mean_by(p2v, n * sign[:, None], np.ones(nv)))


def _adjacency_normals(xyz: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Voxel normals (V, 3) by PCA of the voxel centroids in each voxel's 2-ring.

    As in PCL's VCCS, the neighbourhood of a voxel is the multiset of itself, its
    26-neighbours and their 26-neighbours, i.e. the row of ``I + A + A^2`` for the
    voxel adjacency matrix ``A``. The normal is the eigenvector of the smallest
    eigenvalue of the neighbourhood covariance; a voxel without neighbours gets (0, 0, 1).
    """
    nv = xyz.shape[0]
    if src.size == 0:
        return np.tile([0.0, 0.0, 1.0], (nv, 1))
    p = xyz - xyz.mean(axis=0)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    feats = np.stack([np.ones(nv), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], axis=1)
    a = coo_matrix((np.ones(src.size), (src, dst)), shape=(nv, nv)).tocsr()
    af = a @ feats
    s = feats + af + a @ af
    cnt = s[:, 0]
    mu = s[:, 1:4] / cnt[:, None]
    cov = np.empty((nv, 3, 3))
    for (i, j), c in zip(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), range(4, 10)):
        cov[:, i, j] = cov[:, j, i] = s[:, c] / cnt - mu[:, i] * mu[:, j]
    _, vec = np.linalg.eigh(cov)
    out = vec[:, :, 0]
    out[np.bincount(src, minlength=nv) == 0] = (0.0, 0.0, 1.0)
    return _normalise(out)


def _select_seeds(vxyz: np.ndarray, seed_res: float, vs: float) -> np.ndarray:
    """Seed voxels (sorted indices): per occupied seed cell, the voxel nearest its centre,
    kept when more than ``0.05 * pi * (seed_res/2)^2 / vs^2`` voxels lie within
    ``seed_res / 2`` of it (PCL's rule)."""
    cell = np.floor(vxyz / seed_res).astype(np.int64)
    centre = (cell + 0.5) * seed_res
    d2 = np.einsum("ij,ij->i", vxyz - centre, vxyz - centre)
    lo = cell.min(axis=0)
    c = cell - lo
    dims = c.max(axis=0) + 1
    ckey = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    order = np.lexsort((np.arange(vxyz.shape[0]), d2, ckey))
    ks = ckey[order]
    first = np.ones(ks.shape[0], bool)
    first[1:] = ks[1:] != ks[:-1]
    seeds = order[first]
    radius = 0.5 * seed_res
    min_voxels = 0.05 * np.pi * radius ** 2 / vs ** 2
    num = cKDTree(vxyz).query_ball_point(vxyz[seeds], radius, return_length=True)
    return np.sort(seeds[num > min_voxels])


def _distance2(v, lab, c_xyz, c_rgb, c_nrm, vxyz, vrgb, vnrm, weights):
    """Squared VCCS distance of voxels ``v`` to supervoxel centres ``lab`` and the
    squared spatial distance (m^2)."""
    wc, ws, wn = weights
    take = np.take   # rows gathered by np.take: 3-7 times faster than x[v] for (N, 3) arrays here
    dxyz = take(vxyz, v, axis=0) - take(c_xyz, lab, axis=0)
    ds2 = np.einsum("ij,ij->i", dxyz, dxyz)
    dn = 1.0 - np.abs(np.einsum("ij,ij->i", take(vnrm, v, axis=0), take(c_nrm, lab, axis=0)))
    d2 = ws * ds2 + wn * dn * dn
    if vrgb is not None and wc > 0:
        dc = take(vrgb, v, axis=0) - take(c_rgb, lab, axis=0)
        d2 += wc * np.einsum("ij,ij->i", dc, dc)
    return d2, ds2


def _cluster(seeds, vxyz, vrgb, vnrm, indptr, nbr, weights, search_radius, max_hops,
             iterations, locked) -> np.ndarray:
    """``iterations`` rounds of growth from ``seeds`` (K,) voxel indices, recentring and
    reseeding between rounds. Voxels where ``locked`` (V,) bool is set are never taken.

    Returns the owner (V,) int64 of every voxel after the last round (-1 = none).
    """
    c_xyz, c_nrm = vxyz[seeds], vnrm[seeds]
    c_rgb = vrgb[seeds] if vrgb is not None else None
    owner = np.full(vxyz.shape[0], -1, np.int64)
    for it in range(iterations):
        owner = _grow(seeds, c_xyz, c_rgb, c_nrm, vxyz, vrgb, vnrm, indptr, nbr, weights,
                      search_radius, max_hops, locked)
        if it == iterations - 1 or not (owner >= 0).any():
            break
        seeds, c_xyz, c_rgb, c_nrm = _recentre(owner, vxyz, vrgb, vnrm, c_nrm)
    return owner


def _grow(seeds, c_xyz, c_rgb, c_nrm, vxyz, vrgb, vnrm, indptr, nbr, weights,
          search_radius, max_hops, locked=None) -> np.ndarray:
    """One round of synchronous, flow-constrained growth from ``seeds`` (K,) voxel indices
    towards the centres ``c_*`` (K, 3), through the CSR adjacency ``indptr``/``nbr``.

    Returns the owner (V,) int64 of every voxel (supervoxel index 0..K-1, -1 = none).
    """
    nv = vxyz.shape[0]
    owner = np.full(nv, -1, np.int64)
    best = np.full(nv, np.inf)
    if locked is not None:
        best[locked] = -np.inf
    lab = np.arange(seeds.shape[0], dtype=np.int64)
    d2, _ = _distance2(seeds, lab, c_xyz, c_rgb, c_nrm, vxyz, vrgb, vnrm, weights)
    # a voxel that is the seed of two supervoxels (after recentring) goes to the nearer one
    o = np.lexsort((lab, d2, seeds))
    s_sorted = seeds[o]
    uniq = np.ones(o.shape[0], bool)
    uniq[1:] = s_sorted[1:] != s_sorted[:-1]
    o = o[uniq]
    owner[seeds[o]] = lab[o]
    best[seeds[o]] = d2[o]
    frontier = seeds[o]
    r2 = search_radius ** 2
    for _ in range(max_hops):
        if frontier.size == 0:
            break
        deg = indptr[frontier + 1] - indptr[frontier]
        total = int(deg.sum())
        if total == 0:
            break
        starts = np.repeat(indptr[frontier] - (np.cumsum(deg) - deg), deg)
        v = nbr[np.arange(total, dtype=np.int64) + starts]
        k = np.repeat(owner[frontier], deg)
        ok = k != owner[v]                          # edges back into the own body: skip
        v, k = v[ok], k[ok]
        d2, ds2 = _distance2(v, k, c_xyz, c_rgb, c_nrm, vxyz, vrgb, vnrm, weights)
        ok = (d2 < best[v]) & (ds2 <= r2)
        v, k, d2 = v[ok], k[ok], d2[ok]
        if v.size == 0:
            break
        o = np.lexsort((k, d2, v))                  # per voxel: smallest D, then label
        vs_ = v[o]
        first = np.ones(o.shape[0], bool)
        first[1:] = vs_[1:] != vs_[:-1]
        o = o[first]
        frontier = v[o]
        owner[frontier] = k[o]
        best[frontier] = d2[o]
    return owner


def _recentre(owner, vxyz, vrgb, vnrm, prev_nrm):
    """New seeds and centres from the current ownership.

    Centres: mean voxel position and colour, and the normalised sum of the voxel normals
    flipped to agree with the previous centre normal. The new seed of a supervoxel is its
    owned voxel nearest its new centre. Supervoxels that own nothing are dropped.
    """
    m = owner >= 0
    vi = np.flatnonzero(m)
    ow = owner[m]
    keep, ow = np.unique(ow, return_inverse=True)
    ow = ow.ravel()
    k = keep.shape[0]
    cnt = np.bincount(ow, minlength=k).astype(np.float64)
    c_xyz = _mean_by(ow, vxyz[vi], cnt)
    c_rgb = _mean_by(ow, vrgb[vi], cnt) if vrgb is not None else None
    pn = prev_nrm[keep][ow]
    nv_ = vnrm[vi]
    sign = np.where(np.einsum("ij,ij->i", nv_, pn) < 0, -1.0, 1.0)
    c_nrm = _normalise(_mean_by(ow, nv_ * sign[:, None], cnt))
    d = vxyz[vi] - c_xyz[ow]
    d2 = np.einsum("ij,ij->i", d, d)
    o = np.lexsort((vi, d2, ow))
    oo = ow[o]
    first = np.ones(o.shape[0], bool)
    first[1:] = oo[1:] != oo[:-1]
    seeds = vi[o[first]]
    return seeds, c_xyz, c_rgb, c_nrm
