"""Semi-real benchmark cases from ``../shared/data`` (real scans, edited): run when present.

- ``3rscan-scene{1,2}``: each of the two 3RScan sub-scans (SGAligner's example data, a real
  Tango reconstruction with instance labels) is the reference; the rescan is the same points
  with two real objects edited by their ``objectId``: the largest suitable one is *removed*,
  the next *moved* (a translation of 0.4-1.0 m, plus a yaw, onto free floor). Where an object
  stood, the floor is filled (a grid at the scan's spacing on the floor height, in the floor's
  mean colour), so the old place shows floor, as a real rescan would. Suitable: not wall /
  floor / ceiling (NYU40 1, 2, 22), at least 300 points, a bounding-box diagonal of 0.4-1.8 m,
  its lowest point within 0.35 m of the floor. No poses: views are generated. Points more
  than 10 cm below the floor (reconstruction artefacts) are dropped from both scans.
- ``7scenes-kitchen-nochange``: the 7-Scenes "redkitchen" RGB-D frames split into two disjoint
  subsets (frames 0, 8, 16, ... and 4, 12, 20, ...), each fused with Open3D's
  ``UniformTSDFVolume`` into a mesh: two real scans of one unchanged kitchen (sensor noise,
  different viewpoints, fusion artefacts). Rendered from every 16th frame's real pose. Any
  object found is a false positive.

Each case folder (reference.ply, rescan.ply, [poses.json], ground_truth/) is built once
under the cache and reused; :func:`pipeline.evaluation.bench.semi_real_cases` runs them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

SUBSCANS = "3rscan_sgaligner_subscans"
KITCHEN = "7scenes_redkitchen_rgbd_tsdf_fusion"
NON_OBJECT_NYU40 = (0, 1, 2, 22)


def default_data_root() -> Path:
    import os
    return Path(os.environ.get("OCM_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))


def _gt_dict(objects: list[dict]) -> dict:
    return {"schema_version": 1, "method": "ground_truth", "frame": "reference", "objects": objects,
            "transforms": [{"matrix": o["transform"], "inliers": 0} for o in objects if o["transform"]],
            "timings_s": {}, "config": {}, "inputs": {}}


def _side(path_rel: str, pts: np.ndarray) -> dict:
    return {"points": path_rel, "num_points": int(len(pts)), "centroid": pts.mean(0).tolist(),
            "bbox_min": pts.min(0).tolist(), "bbox_max": pts.max(0).tolist()}


def floor_fill(footprint_xy: np.ndarray, floor_z: float, spacing: float, cell: float = 0.05) -> np.ndarray:
    """(M, 3) grid points (``spacing`` m apart) on z = ``floor_z`` (m) covering the ``cell`` (m)
    cells that the (N, 2) xy footprint (m) occupies: the floor where an object stood. Shared by
    these cases and the real-scan suite (:mod:`pipeline.evaluation.realscan`)."""
    cells = np.unique(np.floor(footprint_xy / cell).astype(np.int64), axis=0)
    n = max(1, int(round(cell / spacing)))
    offs = (np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2) + 0.5) * (cell / n)
    xy = (cells[:, None, :] * cell + offs[None]).reshape(-1, 2)
    return np.c_[xy, np.full(len(xy), floor_z)]


def load_subscan(npy: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 3RScan sub-scan: points (N, 3) m, colours (N, 3) in [0, 1] (instance colours),
    objectId (N,) and NYU40 class (N,). Points more than 10 cm below the floor (NYU40 2; its
    median height) are dropped: reconstruction artefacts (scene 1 has some 1.5 m down), and
    generated views stand 1.5 m above the lowest point."""
    a = np.load(npy)
    pts = np.stack([a["x"], a["y"], a["z"]], 1).astype(np.float64)
    col = np.stack([a["red"], a["green"], a["blue"]], 1) / 255.0
    oid, nyu = a["objectId"].astype(np.int64), a["NYU40"].astype(np.int64)
    floor = nyu == 2
    if floor.sum() >= 50:
        ok = pts[:, 2] >= float(np.median(pts[floor, 2])) - 0.1
        pts, col, oid, nyu = pts[ok], col[ok], oid[ok], nyu[ok]
    return pts, col, oid, nyu


def build_3rscan_case(npy: Path, folder: Path, seed: int = 0) -> Path | None:
    """The edited sub-scan pair (see module docstring); None when no suitable objects."""
    from ..io import point_spacing
    from .synth import _write_points_ply
    pts, col, oid, nyu = load_subscan(npy)
    floor = nyu == 2
    if floor.sum() < 50:
        return None
    floor_z = float(np.median(pts[floor, 2]))
    floor_col = col[floor].mean(0)
    spacing = point_spacing(pts)
    cands = []
    for i in np.unique(oid):
        m = oid == i
        if nyu[m][0] in NON_OBJECT_NYU40 or m.sum() < 300:
            continue
        q = pts[m]
        diag = float(np.linalg.norm(q.max(0) - q.min(0)))
        if 0.4 <= diag <= 1.8 and q[:, 2].min() - floor_z < 0.35:
            cands.append((int(m.sum()), int(i)))
    cands.sort(reverse=True)
    if len(cands) < 2:
        return None
    removed_id, moved_id = cands[0][1], cands[1][1]
    rng = np.random.default_rng(seed)
    mm = oid == moved_id
    obj = pts[mm]
    others_xy = cKDTree(pts[~mm & ~floor & (oid != removed_id) & (pts[:, 2] < floor_z + 1.8)][:, :2])
    floor_xy = cKDTree(pts[floor][:, :2])
    c = obj.mean(0)
    T = None
    lo_xy, hi_xy = pts[floor][:, :2].min(0) + 0.05, pts[floor][:, :2].max(0) - 0.05
    for _ in range(3000):
        length, ang, yaw = rng.uniform(0.4, 1.0), rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(-40, 40))
        R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        cand = np.eye(4)
        cand[:3, :3] = R
        cand[:3, 3] = c - R @ c + [length * math.cos(ang), length * math.sin(ang), 0]
        moved = obj @ R.T + cand[:3, 3]
        inside = (moved[:, :2] >= lo_xy).all() and (moved[:, :2] <= hi_xy).all()
        if inside and others_xy.query(moved[:, :2])[0].min() > 0.05 and floor_xy.query(moved[:, :2])[0].max() < 0.5:
            T = cand
            break
    if T is None:
        return None
    rem = oid == removed_id
    keep = ~mm & ~rem
    fill = np.concatenate([floor_fill(pts[rem][:, :2], floor_z, spacing), floor_fill(obj[:, :2], floor_z, spacing)])
    # fill only where the floor has no point yet (it was under the object, never seen)
    fill = fill[floor_xy.query(fill[:, :2])[0] > spacing]
    moved = obj @ T[:3, :3].T + T[:3, 3]
    res_pts = np.concatenate([pts[keep], fill, moved])
    res_col = np.concatenate([col[keep], np.tile(floor_col, (len(fill), 1)), col[mm]])
    gt_dir = folder / "ground_truth"
    (gt_dir / "objects").mkdir(parents=True, exist_ok=True)
    _write_points_ply(folder / "reference.ply", pts, col)
    _write_points_ply(folder / "rescan.ply", res_pts, res_col)
    _write_points_ply(gt_dir / "objects" / "0_reference.ply", obj, col[mm])
    _write_points_ply(gt_dir / "objects" / "0_rescan.ply", moved, col[mm])
    _write_points_ply(gt_dir / "objects" / "1_reference.ply", pts[rem], col[rem])
    objects = [{"id": 0, "change": "moved", "score": 1.0, "transform": T.tolist(), "object_id": moved_id,
                "reference": _side("objects/0_reference.ply", obj), "rescan": _side("objects/0_rescan.ply", moved)},
               {"id": 1, "change": "removed", "score": 1.0, "transform": None, "object_id": removed_id,
                "reference": _side("objects/1_reference.ply", pts[rem]), "rescan": None}]
    (gt_dir / "result.json").write_text(json.dumps(_gt_dict(objects), indent=1))
    return folder


def _kitchen_frames(root: Path) -> list[int]:
    return sorted(int(p.name.split("-")[1].split(".")[0]) for p in (root / "frames").glob("frame-*.pose.txt"))


def fuse_frames(root: Path, frames: list[int], voxel: float = 0.02, trunc: float = 0.08):
    """A coloured triangle mesh fused from the given 7-Scenes frames (UniformTSDFVolume)."""
    import open3d as o3d
    intr = np.loadtxt(root / "camera-intrinsics.txt")
    cam = o3d.camera.PinholeCameraIntrinsic(640, 480, intr[0, 0], intr[1, 1], intr[0, 2], intr[1, 2])
    poses = {f: np.loadtxt(root / "frames" / f"frame-{f:06d}.pose.txt") for f in frames}
    centres = np.array([p[:3, 3] for p in poses.values()])
    length = 6.0
    origin = centres.mean(0) - length / 2
    vol = o3d.pipelines.integration.UniformTSDFVolume(length, int(length / voxel), trunc,
                                                      o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
                                                      origin.reshape(3, 1))
    for f in frames:
        color = o3d.io.read_image(str(root / "frames" / f"frame-{f:06d}.color.jpg"))
        depth = o3d.io.read_image(str(root / "frames" / f"frame-{f:06d}.depth.png"))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(color, depth, depth_scale=1000.0, depth_trunc=3.5,
                                                                  convert_rgb_to_intensity=False)
        vol.integrate(rgbd, cam, np.linalg.inv(poses[f]))
    mesh = vol.extract_triangle_mesh()
    return mesh


def build_kitchen_case(root: Path, folder: Path, ranges=None, step: int = 4) -> Path | None:
    """The kitchen no-change pair. ``ranges`` None: two disjoint interleaved frame subsets (every
    4th frame from 0 and from 2); ``((a0, a1), (b0, b1))``: every ``step``-th frame of two ranges
    given as shares of the sequence (e.g. 0-0.6 and 0.4-1.0: partly overlapping coverage, as in a
    real revisit)."""
    import open3d as o3d
    frames = _kitchen_frames(root)
    if len(frames) < 16:
        return None
    if ranges is None:
        a = [f for k, f in enumerate(frames) if k % 4 == 0]
        b = [f for k, f in enumerate(frames) if k % 4 == 2]
    else:
        n = len(frames)
        a, b = ([f for k, f in enumerate(frames) if lo * n <= k < hi * n and k % step == 0] for lo, hi in ranges)
    folder.mkdir(parents=True, exist_ok=True)
    for name, sub in (("reference.ply", a), ("rescan.ply", b)):
        mesh = fuse_frames(root, sub)
        if len(mesh.triangles) == 0:
            return None
        o3d.io.write_triangle_mesh(str(folder / name), mesh, write_ascii=False)
    intr = np.loadtxt(root / "camera-intrinsics.txt")
    poses = {"intrinsics": {"width": 640, "height": 480, "fx": float(intr[0, 0]), "fy": float(intr[1, 1]),
                            "cx": float(intr[0, 2]), "cy": float(intr[1, 2])}, "convention": "opencv",
             "frames": [{"camera_to_world": np.loadtxt(root / "frames" / f"frame-{f:06d}.pose.txt").tolist()}
                        for k, f in enumerate(frames) if k % 8 == 0]}
    (folder / "poses.json").write_text(json.dumps(poses))
    (folder / "ground_truth").mkdir(exist_ok=True)
    (folder / "ground_truth" / "result.json").write_text(json.dumps(_gt_dict([])))
    return folder
