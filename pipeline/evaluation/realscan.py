"""The real-scan benchmark (``ocm bench --suite real`` / ``real-quick``): cases built from the
real scans in ``../shared/data`` at run time, into the bench cache (never committed).

Sources (rooms): the 21 ScanNet scans of 10 rooms in ``scannet_votenet_instances/`` (50k real
mesh vertices each, colour, instance id, NYU40 class), the two 3RScan sub-scans
(``3rscan_sgaligner_subscans/``, loaded by :func:`pipeline.evaluation.semireal.load_subscan`; their colour
is an instance colour) and the 7-Scenes kitchen (``7scenes_redkitchen_rgbd_tsdf_fusion/``).

Semi-real scenarios (the reference is the real scan; the "after" scene is the real scan edited
by instance labels; the rescan is a simulated capture of the "after" scene, see below):

- ``moved``: one piece of furniture moved 0.1-1.5 m onto free floor, any yaw.
- ``turned``: one piece turned in place (30-180 degrees about the vertical through its centroid).
- ``slid``: one piece slid along its own longest horizontal axis by 25-75 % of its length
  (at least 0.1 m), so that it overlaps its old place.
- ``removed``: one piece removed.
- ``added``: a piece of furniture of ANOTHER room placed on free floor (clear of everything
  by 5 cm), resting on the floor, any yaw.
- ``touching``: one piece stands 0.5-2 cm from a neighbour in the reference (the reference is
  edited: moved next to it) and 0.5-2 cm from another neighbour in the rescan.
- ``floor-coloured``: a candidate whose mean colour is within 0.12 (RGB in [0, 1]) of the
  floor's mean colour (one of the three closest) is moved.
- ``mixed``: one piece moved, another removed and one of another room added, in one pair.
- ``no-change``: nothing edited; only the rescan simulation differs.

Furniture ("candidates"): instances of NYU40 cabinet, chair, sofa, table, bookshelf, desk,
shelves, dresser, box, night stand or other furniture with at least 150 points, a bounding-box
diagonal of 0.3-2.2 m and the lowest point within 12 cm of the floor below it. What stands on a
piece (whole instances and unannotated points above it within its footprint) is carried with it
as part of the object; a piece under part of something larger is not a candidate. Where an
object stood, the floor is filled (:func:`pipeline.evaluation.semireal.floor_fill`, in the local floor
colour, at the local floor height) where the scan had no floor point. Every placed or moved
object is checked at build time (:func:`assert_no_interpenetration`): no other non-floor point
of the scene within 1 cm of its points (for the touching partner: the closest gap is 0.5-2 cm),
and its lowest point keeps its height above the local floor (within 3 cm; an added object's
lowest point is set on the floor).

The rescan simulation (:func:`simulate_rescan`) of the "after" scene:

1. a different resampling of the surface: each point displaced within its local tangent plane
   (normal by PCA of its 12 nearest neighbours) by up to half the point spacing, in a random
   direction, and a random subset of 80-100 % of the points kept;
2. isotropic Gaussian noise of 3-8 mm;
3. 2-5 holes: balls of 0.2-0.5 m radius removed (away from the changed objects);
4. part of the room unscanned: the points beyond a random vertical plane removed (10-25 % of
   the points; the plane stays 0.3 m clear of the changed objects, both where they stood and
   where they stand);
5. a rigid misalignment of the whole rescan: a rotation of 0.2-0.5 degrees about a random axis
   through the scan's centroid and a translation of 1-2 cm.

The ground truth is in the reference frame WITHOUT the misalignment (the truth transform of a
moved object is its object motion only; the misalignment is a nuisance a good method absorbs);
an object's rescan side is its simulated rescan points before the misalignment.

Real no-change pairs:

- ``kitchen-no-change``: the 7-Scenes kitchen fused (TSDF, :func:`pipeline.evaluation.semireal.fuse_frames`)
  from two PARTLY overlapping frame ranges (frames 0-60 % and 40-100 % of the sequence), so the
  coverage differs as in a real revisit; rendered from the real poses.
- ``revisit``: two real ScanNet scans of one room at different times (furniture really moved,
  no change labels). The rescan is aligned once at build time (:func:`align_revisit`: from each of
  the four 90-degree yaw turns, the plan-view cross-correlation of the wall points, then ICP on
  the NYU40 wall / floor / ceiling points; the best turn, then a fine ICP) and stored aligned.
  scene0001_00/01 is left out: it does not align that way. These pairs are scored on structure
  only (no IoU): the share of the structure points (``ground_truth/structure_reference.ply``
  and ``structure_rescan.ply``) within 2 cm of a reported object's points
  (:func:`pipeline.evaluation.metrics.structure_counts`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..io import point_spacing, transform_points, write_points_ply
from .semireal import KITCHEN, SUBSCANS, _gt_dict, _side, build_kitchen_case, floor_fill, load_subscan

SCANNET = "scannet_votenet_instances"
DENSE_RESCANS = "scannet_scene0000_rescans_mmdet3d"
STRUCTURE_NYU40 = (1, 2, 22)                 # wall, floor, ceiling
FLOOR_NYU40 = 2
MOVABLE_NYU40 = (3, 5, 6, 7, 10, 14, 15, 17, 29, 32, 39)
BUILD_VERSION = 1                             # bump to rebuild cached cases
# per scenario (revisit 2: walls' plan-view correlation first; floor-coloured 2: within 0.12 of the
# floor; touching 2: partners among the candidates found once)
SCENARIO_VERSIONS = {"revisit": 2, "floor-coloured": 2, "touching": 2}


def build_version(scenario: str) -> int:
    """The version stamped on a cached case of ``scenario`` (a change rebuilds it)."""
    return BUILD_VERSION * 100 + SCENARIO_VERSIONS.get(scenario, 1)

CLEAR_FREE = 0.05      # m: a freely placed object is this far from everything
CLEAR_NEAR = 0.02      # m: a turned / slid object (it stays among its neighbours)
MIN_GAP = 0.01         # m: the build-time interpenetration check
TOUCH_GAP = (0.005, 0.02)
FLOOR_COLOUR_DISTANCE = 0.12   # floor-coloured: mean RGB (in [0, 1]) within this of the floor's mean


class DataAbsent(Exception):
    """The shared data a case needs is not there."""


class BuildError(Exception):
    """The scan does not give this case (no suitable object, no free place...)."""


class InterpenetrationError(AssertionError):
    """A placed object comes closer than allowed to another object."""


# --------------------------------------------------------------------------- the rooms

@dataclass
class Room:
    """A labelled real scan: points (N, 3) m z-up, colors (N, 3) in [0, 1], instance (N,) int
    (0 = unannotated), nyu (N,) NYU40 class."""

    name: str
    points: np.ndarray
    colors: np.ndarray
    instance: np.ndarray
    nyu: np.ndarray


def load_scannet(root: Path, scan: str, dense: bool = False) -> Room:
    """A ScanNet scan of ``scannet_votenet_instances`` (``dense``: the full-resolution copy in
    ``scannet_scene0000_rescans_mmdet3d``)."""
    base, suffix = (root / DENSE_RESCANS, "_all") if dense else (root / SCANNET, "")
    f = base / f"{scan}_vert{suffix}.npy"
    if not f.is_file():
        raise DataAbsent(f"{f} is absent")
    v = np.load(f).reshape(-1, 6).astype(np.float64)
    return Room(scan, v[:, :3], np.clip(v[:, 3:] / 255.0, 0, 1),
                np.load(base / f"{scan}_ins_label{suffix}.npy").astype(np.int64),
                np.load(base / f"{scan}_sem_label{suffix}.npy").astype(np.int64))


def load_room(root: Path, name: str) -> Room:
    """``sceneXXXX_YY`` (ScanNet) or ``3rscan-1`` / ``3rscan-2`` (the 3RScan sub-scans)."""
    if name.startswith("3rscan-"):
        npy = root / SUBSCANS / f"scene_{name.split('-')[1]}_data.npy"
        if not npy.is_file():
            raise DataAbsent(f"{npy} is absent")
        pts, col, oid, nyu = load_subscan(npy)
        return Room(name, pts, col, oid + 1, nyu)
    return load_scannet(root, name)


class FloorModel:
    """The floor height under any xy: the median z of the floor points of each 0.4 m cell, the
    nearest cell's where a cell has none."""

    def __init__(self, floor_points: np.ndarray, cell: float = 0.4):
        if len(floor_points) < 20:
            raise BuildError("too few floor points")
        key = np.floor(floor_points[:, :2] / cell).astype(np.int64)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        self.z = np.array([np.median(floor_points[inv == k, 2]) for k in range(len(uniq))])
        self.tree = cKDTree((uniq + 0.5) * cell)
        self.xy_tree = cKDTree(floor_points[:, :2])

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(M,) floor height (m) under (M, 2) xy."""
        return self.z[self.tree.query(xy)[1]]


def _rot_z(yaw: float, centre: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = centre - m[:3, :3] @ centre
    return m


def _shift(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def clearance(placed: np.ndarray, obstacles: np.ndarray) -> float:
    """Smallest distance (m) from the (N, 3) placed points to the (M, 3) obstacle points (inf
    when there are none)."""
    if len(obstacles) == 0 or len(placed) == 0:
        return math.inf
    return float(cKDTree(obstacles).query(placed)[0].min())


def assert_no_interpenetration(placed: np.ndarray, obstacles: np.ndarray, partner: np.ndarray | None = None,
                               min_gap: float = MIN_GAP, touch_gap: tuple[float, float] = TOUCH_GAP) -> None:
    """Raise :class:`InterpenetrationError` when an object interpenetrates another.

    Parameters
    ----------
    placed : (N, 3) m, the placed (moved / added) object's points.
    obstacles : (M, 3) m, every other non-floor point of the scene (not the partner's).
    partner : (K, 3) m or None, the neighbour the object touches: the closest gap to it must lie
        within ``touch_gap`` (m).
    min_gap : m, the smallest allowed distance to ``obstacles``.
    """
    d = clearance(placed, obstacles)
    if d < min_gap:
        raise InterpenetrationError(f"a placed object comes {d * 100:.1f} cm from another point "
                                    f"(< {min_gap * 100:.1f} cm)")
    if partner is not None:
        g = clearance(placed, partner)
        if not touch_gap[0] <= g <= touch_gap[1]:
            raise InterpenetrationError(f"the touching gap is {g * 100:.2f} cm, not within "
                                        f"{touch_gap[0] * 100:.1f}-{touch_gap[1] * 100:.1f} cm")


class Scene:
    """A room being edited: points, colours, NYU40 class, instance id and ground-truth label
    (-1 static, k the k-th changed object) per point."""

    def __init__(self, room: Room):
        self.points, self.colors = room.points.copy(), room.colors.copy()
        self.nyu, self.instance = room.nyu.copy(), room.instance.copy()
        self.label = np.full(len(self.points), -1, dtype=np.int64)
        self.floor = FloorModel(room.points[room.nyu == FLOOR_NYU40])
        self.spacing = point_spacing(room.points)
        self.floor_colour = room.colors[room.nyu == FLOOR_NYU40].mean(axis=0)
        self._floor_pts = room.points[room.nyu == FLOOR_NYU40]
        self._floor_col = room.colors[room.nyu == FLOOR_NYU40]

    def floorish(self) -> np.ndarray:
        """(N,) bool: floor points (NYU40 floor, or within 3 cm of the floor height)."""
        return (self.nyu == FLOOR_NYU40) | (self.points[:, 2] < self.floor.height(self.points[:, :2]) + 0.03)

    def obstacles(self, exclude: np.ndarray) -> np.ndarray:
        """Non-floor points not in the (N,) bool ``exclude``."""
        return self.points[~self.floorish() & ~exclude]

    def mask(self, inst: int) -> np.ndarray:
        return self.instance == inst

    def fill_floor(self, footprint_xy: np.ndarray, avoid: np.ndarray | None = None) -> None:
        """Floor points where an object stood (only where the scan has no floor point yet, and
        not under ``avoid`` (P, 3) points: an object standing there now)."""
        cells = np.unique(np.floor(footprint_xy / 0.4).astype(np.int64), axis=0)
        z = float(np.median(self.floor.height((cells + 0.5) * 0.4)))
        fill = floor_fill(footprint_xy, z, self.spacing)
        fill[:, 2] = self.floor.height(fill[:, :2])
        fill = fill[self.floor.xy_tree.query(fill[:, :2])[0] > self.spacing]
        if avoid is not None and len(avoid) and len(fill):
            fill = fill[cKDTree(avoid[:, :2]).query(fill[:, :2])[0] > 0.05]
        if not len(fill):
            return
        near = cKDTree(self._floor_pts[:, :2]).query(fill[:, :2], k=min(20, len(self._floor_pts)))[1]
        col = self._floor_col[near].mean(axis=1) if near.ndim == 2 else self._floor_col[near]
        self._append(fill, col, FLOOR_NYU40, 0, -1)

    def _append(self, pts, col, nyu, inst, label) -> None:
        n = len(pts)
        self.points = np.concatenate([self.points, pts])
        self.colors = np.concatenate([self.colors, col])
        self.nyu = np.concatenate([self.nyu, np.broadcast_to(nyu, (n,))])
        self.instance = np.concatenate([self.instance, np.broadcast_to(inst, (n,))])
        self.label = np.concatenate([self.label, np.full(n, label)])

    def remove(self, m: np.ndarray) -> None:
        keep = ~m
        self.points, self.colors = self.points[keep], self.colors[keep]
        self.nyu, self.instance, self.label = self.nyu[keep], self.instance[keep], self.label[keep]


def candidates(room: Room, floor: FloorModel) -> list[int]:
    """Instance ids of the room's movable furniture (see the module docstring), largest first.

    What stands on a piece (the non-structure points above its lowest 10 cm within 3 cm of its
    footprint, of instances lying there for at least 70 %, and unannotated points) is carried
    with it: those points take its instance id in ``room.instance`` (modified in place). A piece
    under part of something larger (10-70 % of another instance above it) is not a candidate.
    """
    out = []
    other = ~np.isin(room.nyu, STRUCTURE_NYU40)
    orig = room.instance.copy()
    for i in np.unique(orig):
        m = room.instance == i
        if i == 0 or m.sum() < 150 or not np.isin(room.nyu[orig == i][0], MOVABLE_NYU40):
            continue
        q = room.points[m]
        diag = float(np.linalg.norm(q.max(0) - q.min(0)))
        fz = float(np.median(floor.height(q[:, :2])))
        if not 0.3 <= diag <= 2.2 or q[:, 2].min() - fz > 0.12 or q[:, 2].max() - fz > 2.0:
            continue
        near = other & ~m & (room.points[:, 2] > q[:, 2].min() + 0.1) & (room.points[:, 2] < q[:, 2].max() + 0.6)
        idx = np.flatnonzero(near)
        if len(idx):
            idx = idx[cKDTree(q[:, :2]).query(room.points[idx][:, :2])[0] < 0.03]
        carried, ok = [], True
        for j in np.unique(room.instance[idx]):
            inside = idx[room.instance[idx] == j]
            share = len(inside) / max(1, int((room.instance == j).sum()))
            if j == 0 or share >= 0.7:
                carried.append(inside if j == 0 else np.flatnonzero(room.instance == j))
            elif share > 0.1 and len(inside) > 10:
                ok = False
        if not ok:
            continue
        if carried:
            room.instance[np.concatenate(carried)] = i
        out.append(int(i))
    sizes = {i: int((room.instance == i).sum()) for i in out}
    return sorted((i for i in out if sizes[i] >= 150), key=lambda i: -sizes[i])


# --------------------------------------------------------------------------- placing objects

def _on_floor(scene: Scene, pts: np.ndarray) -> bool:
    """90 % of the footprint points within 0.3 m (xy) of a scanned floor point: inside the room."""
    return bool((scene.floor.xy_tree.query(pts[:, :2])[0] < 0.3).mean() >= 0.9)


def _settle(scene: Scene, pts: np.ndarray, base_gap: float) -> np.ndarray:
    """The 4x4 vertical shift putting ``pts``' lowest point ``base_gap`` above the local floor."""
    fz = float(np.median(scene.floor.height(pts[:, :2])))
    return _shift([0, 0, fz + base_gap - pts[:, 2].min()])


def _base_gap(scene: Scene, pts: np.ndarray) -> float:
    return float(pts[:, 2].min() - np.median(scene.floor.height(pts[:, :2])))


def _try_pose(scene, pts, motion, obstacles: cKDTree, clear, partner: cKDTree | None = None):
    """The full 4x4 (the motion, then settled on the floor) when the moved ``pts`` stand on the
    floor, ``clear`` (m) of the ``obstacles`` (a tree of the other non-floor points) and, with a
    ``partner`` (its tree, not among the obstacles), touching it; else None."""
    moved = transform_points(motion, pts)
    if not _on_floor(scene, moved):
        return None
    gap = min(max(_base_gap(scene, pts), 0.0), 0.12)
    full = _settle(scene, moved, gap) @ motion
    full[2, 3] = motion[2, 3] + float(np.clip(full[2, 3] - motion[2, 3], -0.03, 0.03))   # at most 3 cm up/down
    moved = transform_points(full, pts)
    if abs(_base_gap(scene, moved) - _base_gap(scene, pts)) > 0.03:
        return None
    if obstacles.n and obstacles.query(moved, distance_upper_bound=clear)[0].min() < clear:
        return None
    if partner is not None:
        g = float(partner.query(moved)[0].min())
        if not TOUCH_GAP[0] <= g <= TOUCH_GAP[1]:
            return None
    return full


def place_moved(scene: Scene, m: np.ndarray, mode: str, rng: np.random.Generator, tries: int = 600) -> np.ndarray:
    """A 4x4 motion of the object (points ``m``) for ``mode`` moved / turned / slid (module
    docstring); :class:`BuildError` when none is found."""
    pts = scene.points[m]
    c = pts.mean(axis=0)
    obstacles = cKDTree(scene.obstacles(m))
    for _ in range(tries):
        if mode == "moved":
            length, ang = rng.uniform(0.1, 1.5), rng.uniform(0, 2 * math.pi)
            yaw = rng.uniform(-math.pi, math.pi)
            motion = _shift([length * math.cos(ang), length * math.sin(ang), 0]) @ _rot_z(yaw, c)
            clear = CLEAR_FREE
        elif mode == "turned":
            motion = _rot_z(rng.choice([-1, 1]) * math.radians(rng.uniform(30, 180)), c)
            clear = CLEAR_NEAR
        elif mode == "slid":
            xy = pts[:, :2] - c[:2]
            axis = np.linalg.eigh(xy.T @ xy)[1][:, -1]
            length = float(np.ptp(xy @ axis))
            d = max(0.1, rng.uniform(0.25, 0.75) * length) * rng.choice([-1, 1])
            motion = _shift([axis[0] * d, axis[1] * d, 0])
            clear = CLEAR_NEAR
        else:
            raise ValueError(mode)
        full = _try_pose(scene, pts, motion, obstacles, clear)
        if full is not None and np.linalg.norm(transform_points(full, c[None])[0, :2] - c[:2]) + \
                (0.5 if mode == "turned" else 0) >= 0.1:
            return full
    raise BuildError(f"no free place for a {mode} object")


def place_touching(scene: Scene, m: np.ndarray, partner: np.ndarray, rng: np.random.Generator,
                   tries: int = 200) -> np.ndarray | None:
    """A 4x4 motion putting the object (points ``m``) 0.5-2 cm from the ``partner`` points (a
    bisection along a random horizontal direction from the partner), clear of the rest; None."""
    pts = scene.points[m]
    c = pts.mean(axis=0)
    pc = scene.points[partner].mean(axis=0)
    ptree = cKDTree(scene.points[partner])
    obstacles = cKDTree(scene.obstacles(m | partner))
    reach = np.ptp(pts[:, :2], axis=0).max() + np.ptp(scene.points[partner][:, :2], axis=0).max() + 0.2
    for _ in range(tries):
        yaw, ang = rng.uniform(-math.pi, math.pi), rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(ang), math.sin(ang), 0.0])
        turned = transform_points(_rot_z(yaw, c), pts)
        base = turned - [c[0], c[1], 0] + [pc[0], pc[1], 0]
        want = rng.uniform(0.008, 0.016)
        lo, hi = 0.0, reach
        if ptree.query(base + u * hi)[0].min() < want:
            continue
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if ptree.query(base + u * mid)[0].min() < want:
                lo = mid
            else:
                hi = mid
        motion = _shift(u * hi + [pc[0] - c[0], pc[1] - c[1], 0]) @ _rot_z(yaw, c)
        full = _try_pose(scene, pts, motion, obstacles, MIN_GAP * 1.5, ptree)
        if full is not None:
            return full
    return None


# --------------------------------------------------------------------------- the rescan

@dataclass(frozen=True)
class RescanParams:
    """Ranges of the rescan simulation (see the module docstring); each case draws its values."""

    keep: tuple[float, float] = (0.8, 1.0)
    noise_m: tuple[float, float] = (0.003, 0.008)
    holes: tuple[int, int] = (2, 5)
    hole_radius_m: tuple[float, float] = (0.2, 0.5)
    unscanned: tuple[float, float] = (0.10, 0.25)
    misalign_deg: tuple[float, float] = (0.2, 0.5)
    misalign_m: tuple[float, float] = (0.01, 0.02)


def local_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """(N, 3) unit normals of (N, 3) points (m): the least principal axis of each point's k
    nearest neighbours."""
    k = min(k, len(points))
    idx = cKDTree(points).query(points, k)[1]
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]


def misalignment(rng: np.random.Generator, centre: np.ndarray, params: RescanParams = RescanParams()) -> np.ndarray:
    """A 4x4 rigid nuisance: a rotation of ``misalign_deg`` about a random axis through
    ``centre`` (m) and a translation of ``misalign_m`` in a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = math.radians(rng.uniform(*params.misalign_deg))
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx
    t = rng.normal(size=3)
    t *= rng.uniform(*params.misalign_m) / np.linalg.norm(t)
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = centre - r @ centre + t
    return m


def simulate_rescan(points: np.ndarray, colors: np.ndarray, protect: np.ndarray, rng: np.random.Generator,
                    params: RescanParams = RescanParams()) -> tuple[np.ndarray, dict]:
    """A simulated capture of a scene: (kept index, info).

    Parameters
    ----------
    points : (N, 3) m, the scene; colors : (N, 3) in [0, 1] (unchanged by the simulation).
    protect : (P, 3) m, points holes and the unscanned part stay away from (the changed objects).

    Returns
    -------
    index : (M,) indices of the kept points; ``info["points"]`` (M, 3) m their resampled, noisy
        positions (before the misalignment), ``info["misalignment"]`` the 4x4 to apply to the
        rescan file, and the values drawn.
    """
    n = len(points)
    spacing = point_spacing(points)
    normals = local_normals(points)
    t = rng.normal(size=(n, 3))
    t -= np.einsum("ij,ij->i", t, normals)[:, None] * normals
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    pts = points + t * rng.uniform(0, 0.5 * spacing, n)[:, None]
    keep_share = rng.uniform(*params.keep)
    keep = rng.random(n) < keep_share
    sigma = rng.uniform(*params.noise_m)
    pts = pts + rng.normal(scale=sigma, size=(n, 3))
    ptree = cKDTree(protect) if len(protect) else None
    holes = []
    for _ in range(int(rng.integers(params.holes[0], params.holes[1] + 1))):
        for _ in range(50):
            r = rng.uniform(*params.hole_radius_m)
            c = points[rng.integers(n)]
            if ptree is None or ptree.query(c)[0] > r + 0.1:
                keep &= np.linalg.norm(points - c, axis=1) > r
                holes.append([*c.round(3).tolist(), round(r, 3)])
                break
    cut = None
    want = rng.uniform(*params.unscanned)
    for _ in range(100):
        ang = rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(ang), math.sin(ang)])
        s = points[:, :2] @ u
        q = float(np.quantile(s, 1 - want))
        if ptree is None or (protect[:, :2] @ u).max() < q - 0.3:
            keep &= s <= q
            cut = {"direction_deg": round(math.degrees(ang), 1), "share": round(want, 3)}
            break
        want = max(params.unscanned[0], want * 0.97)
    idx = np.flatnonzero(keep)
    mis = misalignment(rng, points.mean(axis=0), params)
    return idx, {"points": pts[idx], "misalignment": mis, "spacing_m": round(spacing, 4),
                 "kept_share": round(keep_share, 3), "noise_m": round(sigma, 4), "holes": holes, "unscanned": cut}


# --------------------------------------------------------------------------- the cases

SCENARIOS = ("moved", "turned", "slid", "removed", "added", "touching", "floor-coloured", "mixed", "no-change",
             "kitchen-no-change", "revisit")

# scenario -> rooms (one pair each); every ScanNet room and the 3RScan sub-scans appear
_PLAN = {
    "moved": ["scene0000_00", "scene0001_00", "scene0002_01", "scene0003_00", "scene0005_00", "scene0006_00",
              "scene0009_00", "scene0008_00"],
    "turned": ["scene0001_01", "scene0003_01", "scene0006_02", "scene0008_00", "scene0009_01", "scene0005_01",
               "scene0004_00"],
    "slid": ["scene0000_01", "scene0002_00", "scene0008_00", "scene0005_01", "scene0009_02", "scene0001_00"],
    "removed": ["scene0000_02", "scene0003_02", "scene0006_02", "scene0008_00", "scene0001_00", "scene0004_00",
                "3rscan-2"],
    "added": ["scene0001_01", "scene0002_01", "scene0003_00", "scene0005_00", "scene0007_00", "scene0006_01"],
    "touching": ["scene0001_00", "scene0001_01", "scene0002_01", "scene0004_00", "scene0005_00", "scene0008_00",
                 "scene0002_00", "scene0005_01"],
    "floor-coloured": ["scene0002_01", "scene0001_00", "scene0004_00", "scene0005_01", "scene0008_00", "scene0005_00"],
    "mixed": ["scene0000_02", "scene0002_00", "scene0001_01", "scene0006_00", "scene0008_00", "scene0009_00"],
    "no-change": ["scene0001_01", "scene0004_00", "scene0005_00", "scene0007_00", "scene0009_01", "scene0006_01",
                  "3rscan-1"],
    "kitchen-no-change": ["7scenes-kitchen"],
    # scene0001_00/01 is left out: it does not align (best fitness 0.31-0.45 at 5 cm, walls 0.25 m off)
    "revisit": ["scene0000_00+scene0000_01", "scene0000_01+scene0000_02", "scene0002_00+scene0002_01",
                "scene0003_00+scene0003_01", "scene0003_01+scene0003_02",
                "scene0005_00+scene0005_01", "scene0006_00+scene0006_01", "scene0006_01+scene0006_02",
                "scene0009_00+scene0009_01", "scene0009_01+scene0009_02", "dense:scene0000_01+scene0000_02"],
}
# real-quick: about one pair per scenario over several rooms (a subset of real: same cache)
_QUICK = {"moved": [0, 6], "turned": [0], "slid": [1], "removed": [0], "added": [2], "touching": [1],
          "floor-coloured": [1], "mixed": [3], "no-change": [2], "kitchen-no-change": [0], "revisit": [3]}


def suite_plan() -> list[tuple[str, str, int]]:
    """(scenario, room, seed) of every pair of ``real``; seeds 7000 + the pair's index."""
    out = []
    for scen in SCENARIOS:
        for room in _PLAN[scen]:
            out.append((scen, room, 7000 + len(out)))
    return out


def quick_plan() -> list[tuple[str, str, int]]:
    full = suite_plan()
    keep = {(s, _PLAN[s][i]) for s, idx in _QUICK.items() for i in idx}
    return [p for p in full if (p[0], p[1]) in keep]


def room_of(name: str) -> str:
    """The room of a case's scan name: ``scene0001_00`` and ``scene0001_00+scene0001_01`` ->
    ``scene0001``; ``3rscan-2`` -> ``3rscan``; others unchanged."""
    name = name.split(":")[-1].split("+")[0]
    if name.startswith("scene"):
        return name.split("_")[0]
    return "3rscan" if name.startswith("3rscan") else name


def _donor(root: Path, room: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The points and colours of a candidate piece of furniture of another ScanNet room."""
    rid = room.split("_")[0]
    scans = sorted(p.name[:12] for p in (root / SCANNET).glob("scene*_vert.npy") if not p.name.startswith(rid))
    if not scans:
        raise DataAbsent(f"no other ScanNet room under {root / SCANNET}")
    for k in rng.permutation(len(scans)):
        other = load_scannet(root, scans[k])
        try:
            cands = candidates(other, FloorModel(other.points[other.nyu == FLOOR_NYU40]))
        except BuildError:
            continue
        small = [i for i in cands if np.linalg.norm(np.ptp(other.points[other.instance == i], axis=0)) < 1.6]
        if small:
            i = small[int(rng.integers(len(small)))]
            m = other.instance == i
            return other.points[m], other.colors[m]
    raise BuildError("no donor object")


def _add(scene: Scene, pts: np.ndarray, col: np.ndarray, label: int, rng: np.random.Generator) -> np.ndarray:
    """Place the donor points on free floor (any yaw, lowest point on the floor); the placed points."""
    pts = pts - pts.mean(axis=0)
    lo_xy, hi_xy = scene._floor_pts[:, :2].min(0), scene._floor_pts[:, :2].max(0)
    for _ in range(1500):
        xy = rng.uniform(lo_xy, hi_xy)
        placed = transform_points(_rot_z(rng.uniform(-math.pi, math.pi), np.zeros(3)), pts) + [xy[0], xy[1], 0]
        if not _on_floor(scene, placed):
            continue
        placed = transform_points(_settle(scene, placed, 0.0), placed)
        if clearance(placed, scene.obstacles(np.zeros(len(scene.points), bool))) >= CLEAR_FREE:
            assert_no_interpenetration(placed, scene.obstacles(np.zeros(len(scene.points), bool)))
            if abs(_base_gap(scene, placed)) > 0.01:
                raise InterpenetrationError("an added object does not rest on the floor")
            scene._append(placed, col, 39, -1, label)
            return placed
    raise BuildError("no free place for an added object")


def _move(scene: Scene, inst: int, motion: np.ndarray, label: int, partner: np.ndarray | None = None):
    """Move instance ``inst`` by ``motion`` (4x4), fill the floor where it stood, check it."""
    m = scene.mask(inst)
    old = scene.points[m]
    gap0 = _base_gap(scene, old)
    new = transform_points(motion, old)
    others = scene.obstacles(m | (partner if partner is not None else np.zeros(len(m), bool)))
    assert_no_interpenetration(new, others, None if partner is None else scene.points[partner])
    if abs(_base_gap(scene, new) - gap0) > 0.03:
        raise InterpenetrationError("a moved object does not rest on the floor")
    scene.points[m] = new
    scene.label[m] = label
    scene.fill_floor(old[:, :2], avoid=new)
    return old, new


def _remove(scene: Scene, inst: int) -> np.ndarray:
    m = scene.mask(inst)
    old = scene.points[m]
    scene.remove(m)
    scene.fill_floor(old[:, :2])
    return old


def build_semireal(root: Path, scenario: str, room_name: str, seed: int, folder: Path) -> dict:
    """Build one semi-real pair into ``folder`` (reference.ply, rescan.ply, ground_truth/);
    returns what was drawn. :class:`BuildError` when the room does not give the case."""
    rng = np.random.default_rng(seed)
    room = load_room(root, room_name)
    ref = Scene(room)
    cands = candidates(room, ref.floor)
    ref.instance = room.instance.copy()          # what stands on a piece is carried with it
    if scenario not in ("no-change", "added") and not cands:
        raise BuildError(f"{room_name}: no movable furniture")
    objs: list[dict] = []          # {"change", "inst" or None, "ref": pts/None, "ref_col", "motion"}
    info: dict = {"room": room_name, "scenario": scenario}
    if scenario == "touching":
        # the reference is edited: the object next to a neighbour (0.5-2 cm gap)
        done = False
        for inst in cands[:6]:
            m = ref.mask(inst)
            partners = [p for p in cands if p != inst
                        and np.linalg.norm(ref.points[ref.mask(p)].mean(0) - ref.points[m].mean(0)) < 4.0]
            for p in partners[:4]:
                t_ref = place_touching(ref, m, ref.mask(p), rng)
                if t_ref is None:
                    continue
                _move(ref, inst, t_ref, -1, ref.mask(p))
                ref.label[:] = -1
                for q in [x for x in partners if x != p][:4] + [p]:
                    after = _scene_copy(ref)
                    t_res = place_touching(after, after.mask(inst), after.mask(q), rng)
                    if t_res is None:
                        continue
                    c = ref.points[ref.mask(inst)].mean(0)
                    if np.linalg.norm(transform_points(t_res, c[None])[0] - c) < 0.1:
                        continue
                    _move(after, inst, t_res, 0, after.mask(q))
                    objs.append({"change": "moved", "ref": ref.points[ref.mask(inst)],
                                 "ref_col": ref.colors[ref.mask(inst)], "motion": t_res})
                    info.update(partner_reference=int(p), partner_rescan=int(q))
                    done = True
                    break
                if done:
                    break
                ref = Scene(room)          # this partner gave no rescan pose: start again
                ref.instance = room.instance.copy()
            if done:
                break
        if not done:
            raise BuildError(f"{room_name}: no touching placement")
    else:
        after = _scene_copy(ref)
        plan = {"moved": ["moved"], "turned": ["turned"], "slid": ["slid"], "removed": ["removed"],
                "added": ["added"], "floor-coloured": ["floor-coloured"], "mixed": ["moved", "removed", "added"],
                "no-change": []}[scenario]
        used: list[int] = []
        for change in plan:
            label = len(objs)
            if change == "added":
                pts, col = _donor(root, room_name, rng)
                _add(after, pts, col, label, rng)
                objs.append({"change": "added", "ref": None, "motion": None})
                continue
            pool = [i for i in cands if i not in used]
            if change == "floor-coloured":
                dist = [np.linalg.norm(room.colors[room.instance == i].mean(0) - ref.floor_colour) for i in pool]
                pool = [pool[k] for k in np.argsort(dist)[:3] if dist[k] <= FLOOR_COLOUR_DISTANCE]
                if not pool:
                    raise BuildError(f"{room_name}: no furniture of the floor's colour")
                info["colour_distance"] = round(float(np.min(dist)), 3)
            if change == "removed":
                inst = pool[int(rng.integers(min(3, len(pool))))]
                old = _remove(after, inst)
                objs.append({"change": "removed", "ref": old, "ref_col": room.colors[room.instance == inst],
                             "motion": None})
                used.append(inst)
                continue
            mode = "moved" if change in ("moved", "floor-coloured") else change
            for inst in pool[:8]:
                try:
                    motion = place_moved(after, after.mask(inst), mode, rng)
                except BuildError:
                    continue
                objs.append({"change": "moved", "ref": room.points[room.instance == inst],
                             "ref_col": room.colors[room.instance == inst], "motion": motion})
                _move(after, inst, motion, label)
                used.append(inst)
                break
            else:
                raise BuildError(f"{room_name}: no place for a {mode} object")
    # the rescan: a simulated capture of the "after" scene
    protect = [after.points[after.label >= 0]] + [o["ref"] for o in objs if o["ref"] is not None]
    protect = np.concatenate(protect) if protect else np.zeros((0, 3))
    idx, sim = simulate_rescan(after.points, after.colors, protect, rng)
    res_pts, res_col, res_lab = sim.pop("points"), after.colors[idx], after.label[idx]
    mis = sim.pop("misalignment")
    folder.mkdir(parents=True, exist_ok=True)
    write_points_ply(folder / "reference.ply", ref.points, ref.colors)
    write_points_ply(folder / "rescan.ply", transform_points(mis, res_pts), res_col)
    gt = folder / "ground_truth"
    (gt / "objects").mkdir(parents=True, exist_ok=True)
    entries = []
    for k, o in enumerate(objs):
        e = {"id": k, "change": o["change"], "score": 1.0,
             "transform": None if o["motion"] is None else np.asarray(o["motion"]).tolist(),
             "reference": None, "rescan": None}
        if o["ref"] is not None:
            write_points_ply(gt / "objects" / f"{k}_reference.ply", o["ref"], o["ref_col"])
            e["reference"] = _side(f"objects/{k}_reference.ply", o["ref"])
        if o["change"] != "removed":
            mine = res_lab == k
            if mine.sum() < 20:
                raise BuildError("a changed object lost its points in the rescan")
            write_points_ply(gt / "objects" / f"{k}_rescan.ply", res_pts[mine], res_col[mine])
            e["rescan"] = _side(f"objects/{k}_rescan.ply", res_pts[mine])
        entries.append(e)
    (gt / "result.json").write_text(json.dumps(_gt_dict(entries), indent=1))
    info.update(sim)
    info["misalignment"] = np.round(mis, 6).tolist()
    info["objects"] = [o["change"] for o in objs]
    return info


def _scene_copy(s: Scene) -> Scene:
    c = Scene.__new__(Scene)
    c.__dict__.update({k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in s.__dict__.items()})
    return c


def _icp(src: np.ndarray, dst: np.ndarray, init: np.ndarray, dist: float):
    import open3d as o3d
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    b.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.15, max_nn=30))
    r = o3d.pipelines.registration.registration_icp(
        a, b, dist, init, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
    return np.asarray(r.transformation), float(r.fitness), float(r.inlier_rmse)


def xy_shift(a_xy: np.ndarray, b_xy: np.ndarray, cell: float = 0.05) -> np.ndarray:
    """(2,) translation (m) that best lays the (M, 2) points ``b_xy`` onto the (N, 2) ``a_xy``:
    the peak of the cross-correlation (FFT) of their occupancy images on a ``cell`` (m) grid."""
    o = np.minimum(a_xy.min(0), b_xy.min(0))
    n = (np.ceil((np.maximum(a_xy.max(0), b_xy.max(0)) - o) / cell).astype(int) + 1) * 2

    def image(xy):
        im = np.zeros(n)
        k = np.floor((xy - o) / cell).astype(int)
        im[k[:, 0], k[:, 1]] = 1.0
        return im
    corr = np.fft.irfft2(np.fft.rfft2(image(a_xy)) * np.conj(np.fft.rfft2(image(b_xy))), s=n)
    s = np.array(np.unravel_index(np.argmax(corr), corr.shape))
    s = np.where(s > n // 2, s - n, s)
    return s * cell


def align_revisit(ref_structure: np.ndarray, res_structure: np.ndarray, ref_walls: np.ndarray | None = None,
                  res_walls: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """The 4x4 taking a real revisit's rescan onto its reference (both z up, metres).

    For each of the four 90-degree yaw turns of the rescan: the xy translation from the
    cross-correlation of the wall points' plan views (:func:`xy_shift`; ``*_walls`` (K, 3),
    default the structure points), the height from the floors' lowest percentile, then ICP
    (point-to-plane) of the rescan's structure points (M, 3) onto the reference's (N, 3), coarse
    to fine (30, 10, 5 cm); the turn with the best fitness at 5 cm wins; a fine ICP at 2.5 cm."""
    ref_walls = ref_structure if ref_walls is None or len(ref_walls) < 100 else ref_walls
    res_walls = res_structure if res_walls is None or len(res_walls) < 100 else res_walls
    c = np.r_[res_structure[:, :2].mean(0), 0.0]
    dz = np.percentile(ref_structure[:, 2], 2) - np.percentile(res_structure[:, 2], 2)
    fits = []
    for k in range(4):
        turn = _rot_z(k * math.pi / 2, c)
        t = xy_shift(ref_walls[:, :2], transform_points(turn, res_walls)[:, :2])
        m = _shift([t[0], t[1], dz]) @ turn
        for dist in (0.3, 0.1, 0.05):
            m, fit, rmse = _icp(res_structure, ref_structure, m, dist)
        fits.append((fit, k, m))
    fits.sort(key=lambda f: -f[0])
    m, fit, rmse = _icp(res_structure, ref_structure, fits[0][2], 0.025)
    return m, {"yaw_turns": fits[0][1], "fitness_5cm": round(fits[0][0], 3),
               "runner_up_fitness_5cm": round(fits[1][0], 3), "fitness_2_5cm": round(fit, 3), "rmse_m": round(rmse, 4)}


def build_revisit(root: Path, pair: str, folder: Path) -> dict:
    """A real revisit pair: ``sceneA+sceneB`` (``dense:`` the full-resolution copies); the
    rescan stored aligned, the structure points in ground_truth/ (module docstring)."""
    dense = pair.startswith("dense:")
    a, b = pair.split(":")[-1].split("+")
    ra, rb = load_scannet(root, a, dense), load_scannet(root, b, dense)
    sa, sb = np.isin(ra.nyu, STRUCTURE_NYU40), np.isin(rb.nyu, STRUCTURE_NYU40)
    m, info = align_revisit(ra.points[sa], rb.points[sb], ra.points[ra.nyu == 1], rb.points[rb.nyu == 1])
    # a clear winner among the four turns (fitness at 5 cm: about 0.45-0.9 on these scans, the
    # runner-up at most 0.75 x the winner)
    if info["fitness_5cm"] < 0.4 or info["runner_up_fitness_5cm"] > 0.8 * info["fitness_5cm"]:
        raise BuildError(f"{pair}: the revisit does not align (fitness {info['fitness_5cm']}, "
                         f"runner-up {info['runner_up_fitness_5cm']})")
    res = transform_points(m, rb.points)
    folder.mkdir(parents=True, exist_ok=True)
    write_points_ply(folder / "reference.ply", ra.points, ra.colors)
    write_points_ply(folder / "rescan.ply", res, rb.colors)
    gt = folder / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    write_points_ply(gt / "structure_reference.ply", ra.points[sa])
    write_points_ply(gt / "structure_rescan.ply", res[sb])
    (gt / "result.json").write_text(json.dumps({**_gt_dict([]), "scored_on": "structure"}, indent=1))
    info["alignment"] = np.round(m, 6).tolist()
    return info


def needs(root: Path, scenario: str, room: str) -> Path:
    """The data folder a case reads (to tell when it is absent)."""
    if scenario == "kitchen-no-change":
        return root / KITCHEN
    if room.startswith("dense:"):
        return root / DENSE_RESCANS
    if room.startswith("3rscan-"):
        return root / SUBSCANS
    return root / SCANNET


def build_case(root: Path, scenario: str, room: str, seed: int, folder: Path) -> dict:
    """Build any case of the suite into ``folder``; returns its build info."""
    if not needs(root, scenario, room).is_dir():
        raise DataAbsent(f"{needs(root, scenario, room)} is absent")
    if scenario == "kitchen-no-change":
        if build_kitchen_case(root / KITCHEN, folder, ranges=((0.0, 0.6), (0.4, 1.0))) is None:
            raise BuildError("the kitchen frames did not fuse")
        return {"room": "7scenes-kitchen", "frames": "0-60 % and 40-100 %"}
    if scenario == "revisit":
        return build_revisit(root, room, folder)
    return build_semireal(root, scenario, room, seed, folder)
