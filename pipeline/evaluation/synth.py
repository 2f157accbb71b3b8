"""Synthetic scan pairs with ground truth, for tests and benchmarks.

A room (floor at z=0 spanning [0, W] x [0, D], four walls, no ceiling; z up, metres) is
furnished with box-built objects (tables, chairs, shelves, boxes, cabinets). The
*reference* scan shows the room as furnished; the *rescan* shows it after some objects
were moved (translation in x-y plus a yaw about the object's own vertical axis), one
was removed and one was added. Both scans get independent vertex noise and holes; the
whole rescan may then be misaligned by a small rigid transform.

Everything is deterministic per seed::

    pair = make_pair(0)                       # SynthConfig() defaults
    paths = write_pair(pair, "out/scene0")    # reference.ply, rescan.ply, poses.json, ground_truth/

Files written by :func:`write_pair`:

- ``reference.ply``, ``rescan.ply``: binary PLY triangle meshes with vertex colours, or,
  with ``point_cloud=True``, binary PLY point clouds (float32 x y z, uchar red green blue).
- ``poses.json``: ``{"intrinsics": {...}, "convention": "opencv", "frames":
  [{"camera_to_world": 4x4 row-major}, ...]}``, in the reference frame.
- ``ground_truth/result.json``: the changed objects in the result schema (reference frame),
  with ``"misalignment"``: the 4x4 ``M`` with ``x_rescan_file = M @ x_reference_frame``
  (so ``inv(M)`` aligns the rescan onto the reference).
- ``ground_truth/objects/<id>_reference.ply`` / ``<id>_rescan.ply``: points sampled on the
  clean object surface (about 1 cm apart) where it stood / stands, reference frame.

Geometry note: every box face is built as a regular grid whose cells are at most
``MAX_CELL`` (4 cm) on a side, so vertex noise and holes act on a dense surface with
well-shaped triangles (subdividing a 12-triangle ``create_box`` would give slivers and
very uneven density). Bottom faces of parts standing on the floor are left out.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "SynthConfig",
    "SynthScan",
    "SceneObject",
    "GTObject",
    "SynthPair",
    "make_pair",
    "write_pair",
    "INTRINSICS",
    "FLOOR_LABEL",
    "WALL_LABELS",
]

MAX_CELL = 0.04          # m, largest side of a grid cell on any face
GAP = 0.1                # m, least gap between footprints, and between a footprint and a wall
GT_SPACING = 0.01        # m, spacing of the ground-truth object points
HOLE_RADIUS = (0.10, 0.25)
INTRINSICS = {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
FLOOR_LABEL = -1
WALL_LABELS = (-2, -3, -4, -5)   # walls at y=0, x=W, y=D, x=0
CATEGORIES = ("table", "chair", "shelf", "box", "cabinet")
_CATEGORY_WEIGHTS = np.array([0.25, 0.25, 0.15, 0.2, 0.15])

Side = Literal["reference", "rescan"]
Change = Literal["static", "moved", "added", "removed", "changed"]


class SynthConfig(BaseModel):
    """Parameters of a synthetic scan pair (metres, degrees)."""

    model_config = ConfigDict(extra="forbid")

    room_size: tuple[float, float] = Field((5.0, 4.0), description="Room extent (W, D) in x and y.")
    wall_height: float = Field(2.6, gt=0)
    num_objects: int = Field(7, ge=0, description="Furniture placed in the reference.")
    num_moved: int = Field(2, ge=0)
    num_added: int = Field(1, ge=0)
    num_removed: int = Field(1, ge=0)
    move_range: tuple[float, float] = Field((0.3, 1.0), description="Translation length (m) of a moved object.")
    yaw_range_deg: tuple[float, float] = Field((-45.0, 45.0), description="Yaw of a moved object about its centre.")
    noise_std: float = Field(0.003, ge=0, description="Std (m) of the Gaussian noise on scan vertices/points.")
    holes: int = Field(3, ge=0, description="Holes punched in each scan's floor/walls.")
    misalignment_m: float = Field(0.0, ge=0, description="Translation length (m) of the rescan misalignment.")
    misalignment_deg: float = Field(0.0, ge=0, description="Rotation angle of the rescan misalignment.")
    point_cloud: bool = Field(False, description="Write point clouds instead of meshes.")
    sample_spacing: float = Field(0.015, gt=0, description="Surface sampling spacing (m) for point clouds.")
    num_views: int = Field(80, ge=1, description="Poses in poses.json.")
    motion: Literal["free", "in_place", "slide"] = Field(
        "free", description="How moved objects move: 'free' (a translation in move_range in a random "
        "direction plus a yaw in yaw_range_deg), 'in_place' (a yaw in yaw_range_deg about the object's "
        "centre, no translation), 'slide' (a translation in move_range along the object's longer "
        "footprint axis, no yaw: the object slides along itself).")
    touching: bool = Field(False, description="Moved objects end up side by side, touching each other, "
                           "in the rescan (each next to the previous one).")
    num_deformed: int = Field(0, ge=0, le=1, description="A curtain hanging in front of a wall that is "
                              "drawn aside (folded) in the rescan: a non-rigid change ('changed').")
    rescan_coverage: float = Field(1.0, gt=0.2, le=1.0, description="Share of the room (in x) the rescan "
                                   "covers; geometry beyond is missing from it. Changes happen in the "
                                   "covered part only: what is unseen must not be reported as removed.")

    @model_validator(mode="after")
    def _check(self) -> "SynthConfig":
        if self.num_moved + self.num_removed > self.num_objects:
            raise ValueError("num_moved + num_removed must not exceed num_objects")
        if not (0 < self.move_range[0] <= self.move_range[1]):
            raise ValueError("move_range must be (lo, hi) with 0 < lo <= hi")
        if self.yaw_range_deg[0] > self.yaw_range_deg[1]:
            raise ValueError("yaw_range_deg must be (lo, hi) with lo <= hi")
        if min(self.room_size) < 1.0:
            raise ValueError("room_size must be at least 1 m each way")
        if self.motion == "in_place" and max(abs(self.yaw_range_deg[0]), abs(self.yaw_range_deg[1])) == 0:
            raise ValueError("motion='in_place' needs a non-zero yaw_range_deg")
        return self


# --------------------------------------------------------------------------- geometry


def _quad(origin, eu, ev, lu: float, lv: float, cell: float = MAX_CELL):
    """A rectangle origin + s*eu + t*ev, s in [0, lu], t in [0, lv], as a grid.

    Triangles wind counter-clockwise about eu x ev (the outward normal).
    """
    nu = max(1, int(math.ceil(lu / cell - 1e-9)))
    nv = max(1, int(math.ceil(lv / cell - 1e-9)))
    s = np.linspace(0.0, lu, nu + 1)
    t = np.linspace(0.0, lv, nv + 1)
    S, T = np.meshgrid(s, t, indexing="ij")
    V = (np.asarray(origin, float)[None, :] + S.reshape(-1, 1) * np.asarray(eu, float)[None, :]
         + T.reshape(-1, 1) * np.asarray(ev, float)[None, :])
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    i, j = i.ravel(), j.ravel()
    a = i * (nv + 1) + j
    b = (i + 1) * (nv + 1) + j
    c = (i + 1) * (nv + 1) + j + 1
    d = i * (nv + 1) + j + 1
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F.astype(np.int64)


def _merge(parts):
    """Concatenate (V, F) pairs."""
    Vs, Fs, off = [], [], 0
    for V, F in parts:
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    if not Vs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(Vs), np.concatenate(Fs)


def _weld(V, F, tol: float = 1e-6):
    """Merge coincident vertices (so noise does not open the box's edges)."""
    key = np.round(V / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(first)              # keep vertices in first-seen order (deterministic)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return V[first[order]], rank[inv[F]]


def _box(lo, hi, skip_bottom: bool = False):
    """Axis-aligned box [lo, hi] as six outward-facing grids, welded."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    ex = np.eye(3)
    size = hi - lo
    faces = []
    for a in range(3):
        u, v = (a + 1) % 3, (a + 2) % 3          # e_u x e_v = +e_a
        for sign in (+1, -1):
            if a == 2 and sign < 0 and skip_bottom:
                continue
            origin = lo.copy()
            if sign > 0:
                origin[a] = hi[a]
                faces.append(_quad(origin, ex[u], ex[v], size[u], size[v]))
            else:                                # swap to flip the normal to -e_a
                faces.append(_quad(origin, ex[v], ex[u], size[v], size[u]))
    return _weld(*_merge(faces))


def _yaw_pose(yaw: float, x: float, y: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    P = np.eye(4)
    P[:2, :2] = [[c, -s], [s, c]]
    P[0, 3], P[1, 3] = x, y
    return P


def _apply(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ P[:3, :3].T + P[:3, 3]


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return np.round(np.array(rgb) * 255.0) / 255.0   # exact in 8-bit PLY colour


def _triangle_areas(V, F):
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def _sample_surface(V, F, spacing: float, rng: np.random.Generator):
    """Area-uniform random points on a triangle mesh, about one per spacing^2.

    Returns (points, triangle index of each point).
    """
    areas = _triangle_areas(V, F)
    total = float(areas.sum())
    n = max(1, int(round(total / spacing ** 2)))
    tri = rng.choice(len(F), size=n, p=areas / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    A, B, C = V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]]
    P = (1 - r1)[:, None] * A + (r1 * (1 - r2))[:, None] * B + (r1 * r2)[:, None] * C
    return P, tri


# --------------------------------------------------------------------------- furniture


def _furniture_parts(category: str, rng: np.random.Generator):
    """Boxes (lo, hi) of one object in its local frame (footprint centred near 0, floor z=0)."""
    U = rng.uniform
    parts = []
    if category == "table":
        L, Dp, H, t, s, inset = U(0.6, 1.2), U(0.5, 0.9), U(0.65, 0.8), 0.04, 0.05, 0.04
        parts.append(([-L / 2, -Dp / 2, H - t], [L / 2, Dp / 2, H]))
        for sx in (-1, 1):
            for sy in (-1, 1):
                x0 = sx * (L / 2 - inset) - (s if sx > 0 else 0)
                y0 = sy * (Dp / 2 - inset) - (s if sy > 0 else 0)
                parts.append(([x0, y0, 0.0], [x0 + s, y0 + s, H - t]))
    elif category == "chair":
        w, d, h, t, s = U(0.4, 0.5), U(0.4, 0.5), U(0.42, 0.48), 0.04, 0.04
        bh = U(0.35, 0.5)
        parts.append(([-w / 2, -d / 2, h - t], [w / 2, d / 2, h]))
        parts.append(([-w / 2, d / 2 - t, h], [w / 2, d / 2, h + bh]))
        for sx in (-1, 1):
            for sy in (-1, 1):
                x0 = -w / 2 if sx < 0 else w / 2 - s
                y0 = -d / 2 if sy < 0 else d / 2 - s
                parts.append(([x0, y0, 0.0], [x0 + s, y0 + s, h - t]))
    elif category == "shelf":
        W, Dp, H, t = U(0.6, 1.1), U(0.3, 0.4), U(0.9, 1.2), 0.03
        parts.append(([-W / 2, -Dp / 2, 0.0], [-W / 2 + t, Dp / 2, H]))
        parts.append(([W / 2 - t, -Dp / 2, 0.0], [W / 2, Dp / 2, H]))
        for z0 in (0.05, 0.5 * (H - t) + 0.025, H - t):
            parts.append(([-W / 2 + t, -Dp / 2, z0], [W / 2 - t, Dp / 2, z0 + t]))
    elif category == "box":
        a, b, c = U(0.3, 0.6), U(0.3, 0.6), U(0.3, 0.6)
        parts.append(([-a / 2, -b / 2, 0.0], [a / 2, b / 2, c]))
    elif category == "cabinet":
        W, Dp, H = U(0.5, 1.0), U(0.4, 0.6), U(0.6, 1.2)
        parts.append(([-W / 2, -Dp / 2, 0.0], [W / 2, Dp / 2, H]))
        hx = W / 4
        parts.append(([hx - 0.01, -Dp / 2 - 0.025, H * 0.55], [hx + 0.01, -Dp / 2, H * 0.55 + 0.12]))
    else:  # pragma: no cover
        raise ValueError(category)
    return [(np.asarray(lo, float), np.asarray(hi, float)) for lo, hi in parts]


def _curtain_mesh(width: float, z0: float, z1: float, amplitude: float, period: float, phase: float):
    """A hanging sheet x in [-width/2, width/2], z in [z0, z1], waving in y (local frame)."""
    V, F = _quad([-width / 2, 0.0, z0], [1, 0, 0], [0, 0, 1], width, z1 - z0, cell=0.02)
    V = V.copy()
    V[:, 1] = amplitude * np.sin(2 * np.pi * (V[:, 0] + width / 2) / period + phase)
    return V, F


def _curtain(index: int, rng, W: float, D: float) -> "SceneObject":
    """A curtain along the wall y = D: gently waving in the reference, drawn to one side
    (compressed to 45% of its width, deep folds) in the rescan."""
    width, z0, z1 = rng.uniform(1.0, 1.4), 0.25, 2.1
    ref = _curtain_mesh(width, z0, z1, 0.02, 0.3, rng.uniform(0, 2 * np.pi))
    drawn = _curtain_mesh(0.45 * width, z0, z1, 0.1, 0.18, 0.0)
    drawn = (drawn[0] - [0.275 * width, 0.0, 0.0], drawn[1])   # gathered at the curtain's left end
    o = SceneObject(index, "curtain", _hsv(rng.random(), 0.5, 0.7), [])
    o.side_meshes = {"reference": ref, "rescan": drawn}
    o._local = _merge([ref, drawn])
    x = rng.uniform(GAP + width / 2, W - GAP - width / 2)
    o.reference_pose = _yaw_pose(0.0, x, D - 0.22)
    o.rescan_pose = o.reference_pose.copy()
    o.change = "changed"
    return o


@dataclass
class SceneObject:
    """One piece of furniture and where it stands in each scan (None: absent)."""

    index: int
    category: str
    color: np.ndarray
    parts: list
    reference_pose: np.ndarray | None = None
    rescan_pose: np.ndarray | None = None
    change: Change = "static"
    _local: tuple | None = field(default=None, repr=False)
    side_meshes: dict | None = field(default=None, repr=False)   # side -> local (V, F), non-rigid objects

    def side_local_mesh(self, side: Side):
        """(V, F) in the object's own frame as it is in ``side`` (differs only for non-rigid objects)."""
        if self.side_meshes is not None:
            return self.side_meshes[side]
        return self.local_mesh()

    def local_mesh(self):
        """(V, F) in the object's own frame, bottom faces on the floor left out."""
        if self._local is None:
            self._local = _merge([_box(lo, hi, skip_bottom=lo[2] <= 1e-9) for lo, hi in self.parts])
        return self._local

    def footprint_local(self):
        V, _ = self.local_mesh()
        return V[:, :2].min(0), V[:, :2].max(0)

    def pose(self, side: Side) -> np.ndarray | None:
        return self.reference_pose if side == "reference" else self.rescan_pose

    def mesh_arrays(self, side: Side):
        """Clean (V, F) where the object is in ``side`` (reference frame), or None."""
        P = self.pose(side)
        if P is None:
            return None
        V, F = self.side_local_mesh(side)
        return _apply(P, V), F

    def mesh(self, side: Side):
        """Clean open3d TriangleMesh where the object is in ``side`` (reference frame), or None."""
        arr = self.mesh_arrays(side)
        return None if arr is None else _to_o3d_mesh(arr[0], arr[1], np.tile(self.color, (len(arr[0]), 1)))

    def footprint(self, side: Side) -> np.ndarray | None:
        """(4, 2) corners of the footprint rectangle in ``side``, or None."""
        P = self.pose(side)
        if P is None:
            return None
        return _rect_corners(_rect(P, *self.footprint_local()))


# --------------------------------------------------------------------------- placement


def _rect(P, lo, hi):
    """Oriented footprint rectangle (centre, 2x2 axes as columns, half sizes)."""
    c_local = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    centre = _apply(P, c_local[None])[0, :2]
    return centre, P[:2, :2].copy(), (np.asarray(hi) - np.asarray(lo)) / 2


def _rect_corners(r):
    c, A, h = r
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    return c[None] + (signs * h[None]) @ A.T


def _separated(r1, r2, gap: float) -> bool:
    """True when the two rectangles are at least ``gap`` apart (separating axis test on the
    rectangles each grown by gap/2; a separating axis of the grown ones proves distance >= gap)."""
    c1, A1, h1 = r1
    c2, A2, h2 = r2
    h1 = h1 + gap / 2
    h2 = h2 + gap / 2
    d = c2 - c1
    for n in (A1[:, 0], A1[:, 1], A2[:, 0], A2[:, 1]):
        ra = abs(n @ A1[:, 0]) * h1[0] + abs(n @ A1[:, 1]) * h1[1]
        rb = abs(n @ A2[:, 0]) * h2[0] + abs(n @ A2[:, 1]) * h2[1]
        if abs(n @ d) > ra + rb:
            return True
    return False


def _inside(r, W: float, D: float, gap: float) -> bool:
    C = _rect_corners(r)
    return bool((C[:, 0] >= gap).all() and (C[:, 0] <= W - gap).all()
                and (C[:, 1] >= gap).all() and (C[:, 1] <= D - gap).all())


def _fits(r, W, D, others) -> bool:
    return _inside(r, W, D, GAP) and all(_separated(r, o, GAP) for o in others)


def _random_yaw(rng) -> float:
    # Mostly room-aligned, as furniture tends to be, with some jitter.
    return float(rng.integers(4) * (math.pi / 2) + rng.uniform(-0.35, 0.35))


def _place_free(obj: SceneObject, rng, W, D, others, tries: int = 400) -> np.ndarray | None:
    lo, hi = obj.footprint_local()
    for _ in range(tries):
        P = _yaw_pose(_random_yaw(rng), rng.uniform(0, W), rng.uniform(0, D))
        if _fits(_rect(P, lo, hi), W, D, others):
            return P
    return None


def _touching_poses(prev: SceneObject, o: SceneObject, rng) -> list[np.ndarray]:
    """Rescan poses that put ``o`` side by side with ``prev`` (same orientation, footprints
    touching along one of prev's four sides), in random order."""
    c, A, h = _rect(prev.rescan_pose, *prev.footprint_local())
    lo, hi = o.footprint_local()
    h2 = (np.asarray(hi) - np.asarray(lo)) / 2
    c_local = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2])
    yaw = math.atan2(A[1, 0], A[0, 0])
    out = []
    for k in rng.permutation(4):
        a, sign = int(k) // 2, (1 if int(k) % 2 == 0 else -1)
        centre = c + A[:, a] * sign * (h[a] + h2[a] + 0.005)
        P = _yaw_pose(yaw, 0.0, 0.0)
        P[:2, 3] = centre - P[:2, :2] @ c_local
        out.append(P)
    return out


def _layout(cfg: SynthConfig, rng: np.random.Generator) -> list[SceneObject]:
    """Objects with their poses in both scans; raises RuntimeError when no layout is found."""
    W, D = cfg.room_size
    W_seen = W * cfg.rescan_coverage          # changes happen where the rescan sees
    n_total = cfg.num_objects + cfg.num_added
    hue0 = rng.random()
    hue_perm = rng.permutation(max(n_total, 1))
    for attempt in range(30):
        objs: list[SceneObject] = []
        ok = True
        for k in range(n_total):
            cat = str(rng.choice(CATEGORIES, p=_CATEGORY_WEIGHTS))
            color = _hsv((hue0 + hue_perm[k] / max(n_total, 1)) % 1.0, 0.75, 0.85 if k % 2 == 0 else 0.65)
            objs.append(SceneObject(k, cat, color, _furniture_parts(cat, rng)))
        ref = objs[: cfg.num_objects]
        rects = []
        extra = []
        if cfg.num_deformed:
            curtain = _curtain(n_total, rng, W_seen, D)
            extra.append(curtain)
            rects.append(_rect(curtain.reference_pose, *curtain.footprint_local()))
        for o in ref:
            P = _place_free(o, rng, W, D, rects)
            if P is None:
                ok = False
                break
            o.reference_pose = P
            rects.append(_rect(P, *o.footprint_local()))
        if not ok:
            continue
        order = rng.permutation(cfg.num_objects)
        if cfg.rescan_coverage < 1.0:
            order = [i for i in order if _inside(_rect(ref[i].reference_pose, *ref[i].footprint_local()),
                                                 W_seen, D, GAP)]
            if len(order) < cfg.num_moved + cfg.num_removed:
                continue
        moved_idx = [int(i) for i in order[: cfg.num_moved]]
        removed_idx = [int(i) for i in order[cfg.num_moved: cfg.num_moved + cfg.num_removed]]
        for o in ref:
            o.rescan_pose = o.reference_pose.copy()
        for i in removed_idx:
            ref[i].change = "removed"
            ref[i].rescan_pose = None
        for i in moved_idx:
            ref[i].change = "moved"

        def occupied(exclude, strict: bool):
            out = []
            for o in objs + extra:
                if o.index == exclude or (isinstance(exclude, set) and o.index in exclude):
                    continue
                for side in (("reference", "rescan") if strict else ("rescan",)):
                    P = o.pose(side)
                    if P is not None and not (side == "rescan" and o.change == "moved" and o.index in pending):
                        out.append(_rect(P, *o.footprint_local()))
            return out

        pending = set(moved_idx)
        placed: list[SceneObject] = []
        for i in moved_idx:
            o = ref[i]
            lo, hi = o.footprint_local()
            c_local = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
            centre = _apply(o.reference_pose, c_local[None])[0]
            new = None
            if cfg.touching and placed:
                # next to one of the moved objects already placed (tried last placed first)
                for q in placed[::-1]:
                    for strict in (True, False):
                        others = occupied({i, q.index}, strict)
                        for P in _touching_poses(q, o, rng):
                            # q is left out of the gap test, but the two must not overlap
                            if (_fits(_rect(P, lo, hi), W_seen, D, others)
                                    and all(_separated(_rect(P, lo, hi), _rect(r.rescan_pose, *r.footprint_local()), 0.0)
                                            for r in placed)):
                                new = P
                                break
                        if new is not None:
                            break
                    if new is not None:
                        break
                if new is None:
                    ok = False
                    break
            for strict in (True, False):
                if new is not None:
                    break
                others = occupied(i, strict)
                for _ in range(400):
                    length = rng.uniform(*cfg.move_range)
                    ang = rng.uniform(0, 2 * math.pi)
                    yaw = math.radians(rng.uniform(*cfg.yaw_range_deg))
                    if cfg.motion == "in_place":
                        length = 0.0
                    elif cfg.motion == "slide":
                        yaw = 0.0
                        size = np.asarray(hi) - np.asarray(lo)
                        axis = o.reference_pose[:2, int(np.argmax(size[:2]))]
                        ang = math.atan2(axis[1], axis[0]) + (math.pi if rng.random() < 0.5 else 0.0)
                    # rotate about the footprint centre, then translate
                    T = np.eye(4)
                    T[:3, :3] = _rotation([0, 0, 1], yaw)
                    T[:3, 3] = centre - T[:3, :3] @ centre + [length * math.cos(ang), length * math.sin(ang), 0.0]
                    P = T @ o.reference_pose
                    if _fits(_rect(P, lo, hi), W_seen, D, others):
                        new = P
                        break
            if new is None:
                ok = False
                break
            o.rescan_pose = new
            pending.discard(i)
            placed.append(o)
        if not ok:
            continue
        for o in objs[cfg.num_objects:]:
            o.change = "added"
            P = None
            for strict in (True, False):
                P = _place_free(o, rng, W_seen, D, occupied(o.index, strict))
                if P is not None:
                    break
            if P is None:
                ok = False
                break
            o.rescan_pose = P
        if ok:
            return objs + extra
    raise RuntimeError("could not lay out the synthetic room; use fewer objects or a larger room")


# --------------------------------------------------------------------------- scans


@dataclass
class SynthScan:
    """One synthetic scan.

    points: (N, 3) float64 mesh vertices or point-cloud points (in the file's frame: the
    rescan carries the misalignment); colors: (N, 3) float64 in [0, 1]; labels: (N,) int32,
    the scene object index for furniture, FLOOR_LABEL / WALL_LABELS for the room;
    triangles: (F, 3) int32, or None for a point cloud.
    """

    points: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    triangles: np.ndarray | None

    @property
    def kind(self) -> str:
        return "points" if self.triangles is None else "mesh"

    def to_open3d(self):
        """open3d TriangleMesh (mesh) or PointCloud (points), with colours."""
        import open3d as o3d

        if self.triangles is None:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
            pc.colors = o3d.utility.Vector3dVector(self.colors)
            return pc
        return _to_o3d_mesh(self.points, self.triangles, self.colors)


def _to_o3d_mesh(V, F, C):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(V, float)),
                                  o3d.utility.Vector3iVector(np.asarray(F, np.int32)))
    m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(C, float))
    return m


def _room_parts(W: float, D: float, H: float, rng):
    """[(label, color, V, F)] for floor and the four walls, all facing into the room."""
    floor_col = _hsv(rng.uniform(0.05, 0.12), 0.35, 0.55)
    hues = (rng.random() + np.arange(4) / 4.0) % 1.0
    out = [(FLOOR_LABEL, floor_col, *_quad([0, 0, 0], [1, 0, 0], [0, 1, 0], W, D))]
    walls = [  # origin, eu, ev, lu, lv  with eu x ev pointing into the room
        ([0, 0, 0], [1, 0, 0], [0, 0, 1], W, H),        # y = 0, normal +y
        ([W, 0, 0], [0, 1, 0], [0, 0, 1], D, H),        # x = W, normal -x
        ([W, D, 0], [-1, 0, 0], [0, 0, 1], W, H),       # y = D, normal -y
        ([0, D, 0], [0, -1, 0], [0, 0, 1], D, H),       # x = 0, normal +x
    ]
    for lab, hue, (o, eu, ev, lu, lv) in zip(WALL_LABELS, hues, walls):
        out.append((lab, _hsv(float(hue), 0.18, 0.88), *_quad(o, eu, ev, lu, lv)))
    return out


def _clean_scene(room, objs, side: Side):
    """Concatenated clean (V, F, colors, labels, is_background per face) of one scan."""
    Vs, Fs, Cs, Ls, bg, off = [], [], [], [], [], 0
    items = [(lab, col, V, F, True) for lab, col, V, F in room]
    for o in objs:
        arr = o.mesh_arrays(side)
        if arr is not None:
            items.append((o.index, o.color, arr[0], arr[1], False))
    for lab, col, V, F, is_bg in items:
        Vs.append(V)
        Fs.append(F + off)
        Cs.append(np.tile(col, (len(V), 1)))
        Ls.append(np.full(len(V), lab, np.int32))
        bg.append(np.full(len(F), is_bg))
        off += len(V)
    return (np.concatenate(Vs), np.concatenate(Fs), np.concatenate(Cs), np.concatenate(Ls),
            np.concatenate(bg))


def _hole_faces(V, F, bg, n_holes: int, rng) -> np.ndarray:
    """Boolean mask of the faces to keep after punching holes into the background."""
    keep = np.ones(len(F), bool)
    if n_holes <= 0 or not bg.any():
        return keep
    bgi = np.flatnonzero(bg)
    cent = V[F].mean(1)
    areas = _triangle_areas(V, F[bgi])
    for _ in range(n_holes):
        centre = cent[bgi[rng.choice(len(bgi), p=areas / areas.sum())]]
        r = rng.uniform(*HOLE_RADIUS)
        inside = np.linalg.norm(cent[bgi] - centre, axis=1) < r
        keep[bgi[inside]] = False
    return keep


def _make_scan(room, objs, side: Side, cfg: SynthConfig, rng, M: np.ndarray) -> SynthScan:
    V, F, C, L, bg = _clean_scene(room, objs, side)
    keep = _hole_faces(V, F, bg, cfg.holes, rng)
    if side == "rescan" and cfg.rescan_coverage < 1.0:     # a partial rescan: the far part is missing
        keep &= V[F].mean(1)[:, 0] <= cfg.room_size[0] * cfg.rescan_coverage
    if cfg.point_cloud:
        F = F[keep]
        P, tri = _sample_surface(V, F, cfg.sample_spacing, rng)
        src = F[tri, 0]
        P = P + rng.normal(0.0, cfg.noise_std, P.shape) if cfg.noise_std > 0 else P
        return SynthScan(_apply(M, P), C[src], L[src], None)
    V = V + rng.normal(0.0, cfg.noise_std, V.shape) if cfg.noise_std > 0 else V
    F = F[keep]
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return SynthScan(_apply(M, V[used]), C[used], L[used], remap[F].astype(np.int32))


# --------------------------------------------------------------------------- poses


def _poses(W: float, D: float, n: int, rng) -> list[np.ndarray]:
    """Camera-to-world (OpenCV: x right, y down, z forward) poses, reference frame.

    Half the views lie on an inner loop around the room centre looking outwards (walls and
    what stands along them), half on an outer loop looking inwards (the middle of the room);
    yaw sweeps 360 degrees on each, height stays in 1.2-1.7 m, pitch (down) in 20-40 degrees.
    """
    c = np.array([W / 2, D / 2])
    ph_h, ph_p, ph0 = rng.uniform(0, 2 * math.pi, 3)
    n_in = (n + 1) // 2
    out = []
    for k in range(n):
        inner = k < n_in
        m = n_in if inner else max(n - n_in, 1)
        j = k if inner else k - n_in
        phi = ph0 + 2 * math.pi * j / m
        if inner:
            rx, ry, yaw = 0.18 * W, 0.18 * D, phi
        else:
            rx, ry, yaw = max(W / 2 - 0.6, 0.3 * W), max(D / 2 - 0.6, 0.3 * D), phi + math.pi + 0.3
        pos = np.array([c[0] + rx * math.cos(phi), c[1] + ry * math.sin(phi),
                        1.45 + 0.22 * math.sin(3 * phi + ph_h)])
        pitch = math.radians(30.0 + 9.0 * math.sin(2 * phi + ph_p))
        f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        d = np.cross(f, r)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, pos
        out.append(T)
    return out


# --------------------------------------------------------------------------- pair


@dataclass
class GTObject:
    """A changed object of the ground truth (points in the reference frame)."""

    id: int
    change: Literal["moved", "added", "removed", "changed"]
    category: str
    scene_index: int
    transform: np.ndarray | None
    reference_points: np.ndarray | None
    rescan_points: np.ndarray | None
    color: np.ndarray


@dataclass
class SynthPair:
    """A synthetic reference/rescan pair with its poses and ground truth.

    ``reference`` / ``rescan`` are :class:`SynthScan` (``.to_open3d()`` gives a TriangleMesh
    or PointCloud); the rescan is stored misaligned by ``misalignment`` (identity unless the
    config asks otherwise). ``poses`` are 4x4 camera-to-world (OpenCV), reference frame.
    ``objects`` are the changed objects (ground truth); ``scene_objects`` all furniture.
    """

    seed: int
    config: SynthConfig
    reference: SynthScan
    rescan: SynthScan
    poses: list[np.ndarray]
    intrinsics: dict
    objects: list[GTObject]
    scene_objects: list[SceneObject]
    misalignment: np.ndarray
    room_parts: list = field(repr=False, default_factory=list)

    @property
    def room_size(self) -> tuple[float, float, float]:
        W, D = self.config.room_size
        return (W, D, self.config.wall_height)

    def clean_meshes(self, side: Side) -> dict:
        """{label: open3d TriangleMesh} of the clean scene of ``side`` in the reference frame
        (no noise, holes or misalignment): room parts (negative labels) and furniture."""
        out = {lab: _to_o3d_mesh(V, F, np.tile(col, (len(V), 1))) for lab, col, V, F in self.room_parts}
        for o in self.scene_objects:
            m = o.mesh(side)
            if m is not None:
                out[o.index] = m
        return out

    def poses_dict(self) -> dict:
        return {"intrinsics": dict(self.intrinsics), "convention": "opencv",
                "frames": [{"camera_to_world": T.tolist()} for T in self.poses]}

    def ground_truth_dict(self) -> dict:
        def side_info(obj: GTObject, side: str):
            pts = obj.reference_points if side == "reference" else obj.rescan_points
            if pts is None:
                return None
            return {"points": f"objects/{obj.id}_{side}.ply", "num_points": int(len(pts)),
                    "centroid": pts.mean(0).tolist(), "bbox_min": pts.min(0).tolist(),
                    "bbox_max": pts.max(0).tolist()}

        objects = [{"id": o.id, "change": o.change, "score": 1.0,
                    "transform": None if o.transform is None else o.transform.tolist(),
                    "reference": side_info(o, "reference"), "rescan": side_info(o, "rescan"),
                    "category": o.category} for o in self.objects]
        return {
            "schema_version": 1,
            "method": "ground_truth",
            "frame": "reference",
            "objects": objects,
            "transforms": [{"matrix": o.transform.tolist(), "inliers": 0}
                           for o in self.objects if o.change == "moved"],
            "timings_s": {},
            "config": {**self.config.model_dump(mode="json"), "seed": self.seed},
            "inputs": {},
            "misalignment": self.misalignment.tolist(),
        }


def _misalignment(cfg: SynthConfig, rng) -> np.ndarray:
    """M with x_rescan_file = M @ x_reference_frame: rotation by misalignment_deg about a
    random axis through the room centre (floor level), then a translation of misalignment_m
    in a random direction."""
    axis = rng.normal(size=3)
    tdir = rng.normal(size=3)
    M = np.eye(4)
    if cfg.misalignment_deg > 0:
        W, D = cfg.room_size
        c = np.array([W / 2, D / 2, 0.0])
        R = _rotation(axis, math.radians(cfg.misalignment_deg))
        M[:3, :3] = R
        M[:3, 3] = c - R @ c
    if cfg.misalignment_m > 0:
        M[:3, 3] += cfg.misalignment_m * tdir / np.linalg.norm(tdir)
    return M


GENERATOR_VERSION = 2   # bump whenever make_pair's output for a given seed and config changes:
# the benchmark cache keys a pair by it (a pair an older generator cached is made again)


def make_pair(seed: int, config: SynthConfig | None = None) -> SynthPair:
    """Build a synthetic pair; the same seed and config give the same pair.

    Independent random streams are used for the layout, each scan's noise/holes, the
    misalignment, the poses and the ground-truth sampling, so e.g. turning on the
    misalignment leaves the layout and the noise unchanged.
    """
    cfg = config if config is not None else SynthConfig()
    streams = np.random.SeedSequence([int(seed), 0x5EED]).spawn(7)
    r_layout, r_room, r_ref, r_res, r_mis, r_pose, r_gt = (np.random.default_rng(s) for s in streams)
    W, D = cfg.room_size
    objs = _layout(cfg, r_layout)
    room = _room_parts(W, D, cfg.wall_height, r_room)
    M = _misalignment(cfg, r_mis)
    reference = _make_scan(room, objs, "reference", cfg, r_ref, np.eye(4))
    rescan = _make_scan(room, objs, "rescan", cfg, r_res, M)

    gts: list[GTObject] = []
    order = ([o for o in objs if o.change == "moved"] + [o for o in objs if o.change == "removed"]
             + [o for o in objs if o.change == "added"] + [o for o in objs if o.change == "changed"])
    for gid, o in enumerate(order):
        pts = {}
        for side in ("reference", "rescan"):
            P = o.pose(side)
            V, F = o.side_local_mesh(side)
            pts[side] = None if P is None else _apply(P, _sample_surface(V, F, GT_SPACING, r_gt)[0])
        T = None
        if o.change == "moved":
            T = o.rescan_pose @ np.linalg.inv(o.reference_pose)
            T[3] = [0, 0, 0, 1]
        gts.append(GTObject(gid, o.change, o.category, o.index, T, pts["reference"], pts["rescan"], o.color))

    return SynthPair(seed=int(seed), config=cfg, reference=reference, rescan=rescan,
                     poses=_poses(W, D, cfg.num_views, r_pose), intrinsics=dict(INTRINSICS),
                     objects=gts, scene_objects=objs, misalignment=M, room_parts=room)


# --------------------------------------------------------------------------- writing


_NUM_LIST = re.compile(r"\[[-+0-9.eE,\s]*\]")


def _dumps(obj) -> str:
    """Indented JSON with lists of numbers kept on one line (matrices one row a line)."""
    text = json.dumps(obj, indent=1)
    return _NUM_LIST.sub(lambda m: "[" + " ".join(m.group(0)[1:-1].split()) + "]", text)


def _write_points_ply(path: Path, points: np.ndarray, colors: np.ndarray | None) -> None:
    from plyfile import PlyData, PlyElement

    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.empty(len(points), dtype=fields)
    arr["x"], arr["y"], arr["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        c8 = np.clip(np.round(np.asarray(colors) * 255.0), 0, 255).astype(np.uint8)
        arr["red"], arr["green"], arr["blue"] = c8[:, 0], c8[:, 1], c8[:, 2]
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(path))


def _write_scan(path: Path, scan: SynthScan) -> None:
    if scan.triangles is None:
        _write_points_ply(path, scan.points, scan.colors)
        return
    import open3d as o3d

    ok = o3d.io.write_triangle_mesh(str(path), scan.to_open3d(), write_ascii=False, compressed=False,
                                    write_vertex_normals=False, write_vertex_colors=True,
                                    write_triangle_uvs=False, print_progress=False)
    if not ok:
        raise OSError(f"could not write {path}")


def write_pair(pair: SynthPair, out_dir) -> dict:
    """Write the pair under ``out_dir``; returns the paths written:
    ``{"reference", "rescan", "poses", "ground_truth": Path, "object_points": [Path, ...]}``."""
    out = Path(out_dir)
    gt_dir = out / "ground_truth"
    obj_dir = gt_dir / "objects"
    obj_dir.mkdir(parents=True, exist_ok=True)
    paths = {"reference": out / "reference.ply", "rescan": out / "rescan.ply",
             "poses": out / "poses.json", "ground_truth": gt_dir / "result.json", "object_points": []}
    _write_scan(paths["reference"], pair.reference)
    _write_scan(paths["rescan"], pair.rescan)
    paths["poses"].write_text(_dumps(pair.poses_dict()))
    for o in pair.objects:
        for side, pts in (("reference", o.reference_points), ("rescan", o.rescan_points)):
            if pts is not None:
                p = obj_dir / f"{o.id}_{side}.ply"
                _write_points_ply(p, pts, np.tile(o.color, (len(pts), 1)))
                paths["object_points"].append(p)
    paths["ground_truth"].write_text(_dumps(pair.ground_truth_dict()))
    return paths
