"""Tests of the VCCS supervoxels (``pipeline/supervoxels.py``) on synthetic scenes."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.config import SupervoxelConfig
from pipeline.errors import InputError
from pipeline.supervoxels import Supervoxels, compute_supervoxels, estimate_spacing

SEED = 0.1


def _box_surface(size, origin, spacing, seed):
    """Points (n, 3) sampled uniformly on the surface of an axis-aligned box."""
    o3d.utility.random.seed(seed)
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(origin)
    n = int(round(mesh.get_surface_area() / spacing ** 2))
    return np.asarray(mesh.sample_points_uniformly(n).points)


def _plane(x, y, z, spacing, rng):
    """Points uniformly at random on the rectangle [0, x] x [0, y] at height z."""
    n = int(round(x * y / spacing ** 2))
    return np.c_[rng.random(n) * x, rng.random(n) * y, np.full(n, z)]


def _purity(labels, group, mask=None):
    """Per supervoxel, the share of its (masked) points in its most common group."""
    if mask is not None:
        labels, group = labels[mask], group[mask]
    m = labels.max() + 1
    counts = np.zeros((m, group.max() + 1))
    np.add.at(counts, (labels, group), 1)
    tot = counts.sum(axis=1)
    used = tot > 0
    return counts[used].max(axis=1) / tot[used], tot[used]


def _contact(pts, group, radius):
    """Points within ``radius`` (m) of a point of another group: the contact voxels,
    where a crease or a touching face puts both groups in the same voxels (and in the
    neighbourhood the voxel normals are estimated from)."""
    out = np.zeros(len(pts), bool)
    for g in np.unique(group):
        d, _ = cKDTree(pts[group != g]).query(pts[group == g], distance_upper_bound=radius)
        out[group == g] = np.isfinite(d)
    return out


def _check_structure(sv: Supervoxels, n: int):
    assert sv.labels.shape == (n,) and sv.labels.dtype == np.int64
    assert sv.labels.min() == 0
    assert np.array_equal(np.unique(sv.labels), np.arange(sv.count))
    assert sv.centroids.shape == (sv.count, 3) and sv.centroids.dtype == np.float64
    assert sv.edges.dtype == np.int64 and sv.edges.ndim == 2 and sv.edges.shape[1] == 2
    if len(sv.edges):
        assert (sv.edges[:, 0] < sv.edges[:, 1]).all()
        assert sv.edges.max() < sv.count
        assert len(np.unique(sv.edges, axis=0)) == len(sv.edges)
        assert np.array_equal(sv.edges[np.lexsort((sv.edges[:, 1], sv.edges[:, 0]))], sv.edges)


@pytest.fixture(scope="module")
def two_boxes():
    a = _box_surface((0.4, 0.4, 0.4), (0.0, 0.0, 0.0), 0.01, 1)
    b = _box_surface((0.3, 0.25, 0.25), (0.4, 0.1, 0.05), 0.01, 2)
    pts = np.concatenate([a, b])
    group = np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    colors = np.where(group[:, None] == 0, [0.8, 0.25, 0.2], [0.2, 0.3, 0.8])
    return pts, colors, group


@pytest.fixture(scope="module")
def plane():
    pts = _plane(2.0, 2.0, 0.0, 0.01, np.random.default_rng(3))
    return pts, compute_supervoxels(pts, config=SupervoxelConfig(seed_resolution=SEED))


def test_two_touching_boxes_are_not_straddled(two_boxes):
    pts, colors, group = two_boxes
    sv = compute_supervoxels(pts, colors, config=SupervoxelConfig(seed_resolution=SEED))
    _check_structure(sv, len(pts))
    contact = _contact(pts, group, 2.0 * sv.voxel_size)
    purity, _ = _purity(sv.labels, group, ~contact)
    assert purity.min() >= 0.95, np.sort(purity)[:5]
    assert sv.count > 50


def test_plane_supervoxel_size_and_count(plane):
    pts, sv = plane
    _check_structure(sv, len(pts))
    f = SupervoxelConfig().auto_voxel_factor
    assert 0.008 * f <= sv.voxel_size <= 0.012 * f  # 'auto' follows the 1 cm spacing
    area = np.bincount(sv.labels) * (4.0 / len(pts))            # m^2 per supervoxel
    big = area >= 0.1 * SEED ** 2                                 # leave out border slivers
    diameter = np.sqrt(4.0 * area[big] / np.pi)
    assert 0.5 * SEED <= np.median(diameter) <= 2.0 * SEED, np.median(diameter)
    expected = 4.0 / SEED ** 2
    assert expected / 2 <= sv.count <= expected * 2, sv.count
    # compact: the points of a supervoxel stay near its centroid
    spread = np.linalg.norm(pts - sv.centroids[sv.labels], axis=1)
    assert np.percentile(spread, 99) < 1.2 * SEED


def test_box_on_floor_boundaries_follow_surface_break():
    rng = np.random.default_rng(4)
    floor = _plane(1.2, 1.2, 0.0, 0.01, rng)
    box = _box_surface((0.4, 0.4, 0.4), (0.4, 0.4, 0.0), 0.01, 5)
    box = box[box[:, 2] > 1e-9]                                   # no bottom face
    pts = np.concatenate([floor, box])
    group = np.r_[np.zeros(len(floor), int), np.ones(len(box), int)]
    # no colours: only normals and positions separate the floor from the box sides
    sv = compute_supervoxels(pts, config=SupervoxelConfig(seed_resolution=SEED))
    _check_structure(sv, len(pts))
    contact = _contact(pts, group, 2.0 * sv.voxel_size)
    purity, _ = _purity(sv.labels, group, ~contact)
    assert purity.min() >= 0.95, np.sort(purity)[:5]
    # the same without the normal term mixes them: the test can fail
    sv0 = compute_supervoxels(pts, config=SupervoxelConfig(seed_resolution=SEED, normal_importance=0.0))
    purity0, _ = _purity(sv0.labels, group, ~contact)
    assert purity0.min() < 0.95


def test_adjacency_is_exactly_voxel_contact(plane):
    pts, _ = plane
    # at a voxel of 1.5 x the spacing the randomly sampled plane is one connected voxel
    # set (at 1.0 x a few isolated voxels have no neighbour at all)
    sv = compute_supervoxels(pts, config=SupervoxelConfig(voxel_resolution=0.015, seed_resolution=SEED))
    _check_structure(sv, len(pts))
    # brute force: label pairs of 26-neighbouring occupied voxels
    cell = np.floor(pts / sv.voxel_size).astype(np.int64)
    ucell, inv = np.unique(cell, axis=0, return_inverse=True)
    inv = inv.ravel()
    vlab = np.full(len(ucell), -1)
    vlab[inv] = sv.labels
    assert np.array_equal(vlab[inv], sv.labels)                  # a voxel holds one label
    pairs = cKDTree(ucell.astype(float)).query_pairs(1.0, p=np.inf, output_type="ndarray")
    a, b = vlab[pairs[:, 0]], vlab[pairs[:, 1]]
    diff = a != b
    expected = np.unique(np.sort(np.c_[a[diff], b[diff]], axis=1), axis=0)
    assert np.array_equal(expected, sv.edges)
    # adjacent supervoxels touch: centroids are close
    d = np.linalg.norm(sv.centroids[sv.edges[:, 0]] - sv.centroids[sv.edges[:, 1]], axis=1)
    assert d.max() < 2.0 * SEED, d.max()
    # one connected surface gives one connected graph
    g = coo_matrix((np.ones(len(sv.edges)), (sv.edges[:, 0], sv.edges[:, 1])), shape=(sv.count,) * 2)
    assert connected_components(g, directed=False)[0] == 1


def test_flow_constraint_parallel_planes():
    rng = np.random.default_rng(6)
    low = _plane(1.0, 1.0, 0.0, 0.01, rng)
    high = _plane(1.0, 1.0, 0.05, 0.01, rng)
    pts = np.concatenate([low, high])
    group = np.r_[np.zeros(len(low), int), np.ones(len(high), int)]
    sv = compute_supervoxels(pts, config=SupervoxelConfig(voxel_resolution=0.015, seed_resolution=SEED))
    _check_structure(sv, len(pts))
    purity, _ = _purity(sv.labels, group)
    assert purity.min() == 1.0
    # no edge across the gap
    side = np.zeros(sv.count, int)
    side[sv.labels] = group
    assert (side[sv.edges[:, 0]] == side[sv.edges[:, 1]]).all()
    # both planes get ordinary supervoxels (the lower plane has no seed of its own on the
    # main seed grid, whose cell centres lie on the upper plane)
    area = np.bincount(sv.labels) * (1.0 / len(low))
    assert area.max() < 4 * SEED ** 2
    for g in (0, 1):
        assert 0.5 / SEED ** 2 <= len(np.unique(sv.labels[group == g])) <= 2 / SEED ** 2


def test_every_point_labelled_and_deterministic(two_boxes):
    pts, colors, _ = two_boxes
    cfg = SupervoxelConfig(seed_resolution=SEED)
    sv1 = compute_supervoxels(pts, colors, config=cfg, spacing=0.01)
    sv2 = compute_supervoxels(pts.copy(), colors.copy(), config=cfg, spacing=0.01)
    _check_structure(sv1, len(pts))
    assert sv1.voxel_size == pytest.approx(0.01 * cfg.auto_voxel_factor)
    for f in ("labels", "centroids", "edges"):
        assert np.array_equal(getattr(sv1, f), getattr(sv2, f))
    # centroids are the mean of each supervoxel's points
    cnt = np.bincount(sv1.labels)
    for c in range(3):
        np.testing.assert_allclose(np.bincount(sv1.labels, pts[:, c]) / cnt, sv1.centroids[:, c])


def test_given_normals_and_options():
    rng = np.random.default_rng(7)
    pts = _plane(0.6, 0.6, 0.0, 0.01, rng)
    normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    normals[::2] *= -1                                            # orientation is irrelevant
    sv = compute_supervoxels(pts, normals=normals, config=SupervoxelConfig(seed_resolution=SEED))
    _check_structure(sv, len(pts))
    assert 0.5 * 36 <= sv.count <= 2 * 36
    # auto voxel floor of 8 mm, and explicit resolution
    assert compute_supervoxels(pts, spacing=0.001).voxel_size == 0.008
    assert compute_supervoxels(pts, config=SupervoxelConfig(voxel_resolution=0.02)).voxel_size == 0.02
    # a single point, and no points
    one = compute_supervoxels(np.zeros((1, 3)))
    assert one.count == 1 and one.labels.tolist() == [0] and one.edges.shape == (0, 2)
    none = compute_supervoxels(np.zeros((0, 3)))
    assert none.count == 0 and none.labels.shape == (0,)
    with pytest.raises(InputError):
        compute_supervoxels(np.zeros((5, 2)))
    with pytest.raises(InputError):
        compute_supervoxels(pts, colors=np.full((len(pts), 3), 2.0))


def test_estimate_spacing():
    rng = np.random.default_rng(8)
    pts = _plane(1.0, 1.0, 0.0, 0.02, rng)
    assert 0.016 <= estimate_spacing(pts) <= 0.024
    g = np.mgrid[0:1:0.01, 0:1:0.01].reshape(2, -1).T
    assert 0.009 <= estimate_spacing(np.c_[g, np.zeros(len(g))]) <= 0.011
