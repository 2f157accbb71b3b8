"""The whole method, stage by stage: ``detect_changes``.

    load -> views -> step 1 (render + detect) -> supervoxels -> descriptors
         -> step 2 (registration) -> step 3 (optimization) -> step 4 (objects)

Each stage lives in its own module; this one only strings them together, times them and
reports progress. ``progress(stage, fraction)`` is called with the overall fraction in
[0, 1]; raising :class:`~pipeline.errors.Cancelled` inside it stops the run.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .config import PipelineConfig
from .detection import detect_initial_changes, render_depths
from .errors import InputError
from .features import get_descriptor
from .io import load_scan, load_transform, thin_points, transform_points
from .objects import extract_objects
from .optimization import SideGraph, optimize
from .registration import dominant_transforms
from .result import ChangeResult
from .scan import Scan
from .supervoxels import compute_supervoxels
from .views import Camera, generate_views, load_poses

ProgressFn = Callable[[str, float], None]

# share of the run each stage takes (for the overall fraction)
STAGES = {"load": 0.05, "views": 0.02, "render": 0.25, "detect": 0.08, "supervoxels": 0.15,
          "descriptors": 0.15, "registration": 0.08, "optimization": 0.1, "objects": 0.12}


class _Progress:
    def __init__(self, fn: ProgressFn | None):
        self.fn, self.done, self.timings = fn, 0.0, {}
        self._stage, self._t0 = None, time.perf_counter()
        self._start = self._t0

    def stage(self, name: str) -> None:
        now = time.perf_counter()
        if self._stage is not None:
            self.timings[self._stage] = self.timings.get(self._stage, 0.0) + now - self._t0
            self.done += STAGES[self._stage]
        self._stage, self._t0 = name, now
        self.report(0.0)

    def report(self, fraction: float) -> None:
        if self.fn is not None and self._stage is not None:
            self.fn(self._stage, min(1.0, self.done + STAGES[self._stage] * fraction))

    def finish(self) -> dict:
        now = time.perf_counter()
        if self._stage is not None:
            self.timings[self._stage] = self.timings.get(self._stage, 0.0) + now - self._t0
        self.timings["total"] = now - self._start
        if self.fn is not None:
            self.fn("done", 1.0)
        return self.timings


def transform_scan(scan: Scan, m: np.ndarray) -> Scan:
    """The scan moved by the 4x4 rigid transform ``m``."""
    rot = m[:3, :3]
    return replace(scan, points=transform_points(m, scan.points),
                   normals=None if scan.normals is None else scan.normals @ rot.T,
                   vertices=None if scan.vertices is None else transform_points(m, scan.vertices))


def oriented_normals(points: np.ndarray, radius: float, eyes: np.ndarray) -> np.ndarray:
    """(N, 3) normals by local PCA (Open3D), each flipped to face its nearest camera centre."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    n = np.asarray(pcd.normals).copy()
    _, j = cKDTree(eyes).query(points)
    flip = np.einsum("ij,ij->i", n, eyes[j] - points) < 0
    n[flip] *= -1
    return n


def _as_config(config) -> PipelineConfig:
    if config is None:
        return PipelineConfig()
    if isinstance(config, PipelineConfig):
        return config
    if isinstance(config, dict):
        return PipelineConfig.model_validate(config)
    if isinstance(config, (str, Path)):
        return PipelineConfig.from_file(config)
    raise TypeError(f"config must be a PipelineConfig, dict or path, not {type(config).__name__}")


def detect_changes(reference: str | Path | Scan, rescan: str | Path | Scan,
                   poses: str | Path | list[Camera] | None = None,
                   config: PipelineConfig | dict | str | Path | None = None,
                   progress: ProgressFn | None = None,
                   rescan_to_reference: str | Path | np.ndarray | None = None,
                   keep_stages: bool = False) -> ChangeResult:
    """Detect moved, added and removed objects between two scans of one scene.

    Parameters
    ----------
    reference, rescan : scan files (or loaded :class:`Scan`), metres, roughly aligned.
    poses : poses JSON / 3RScan folder / list of cameras; None generates viewpoints.
    config : :class:`PipelineConfig`, a dict of it (unknown keys refused) or a JSON file.
    progress : ``progress(stage, overall_fraction)``.
    rescan_to_reference : 4x4 applied to the rescan first (file or array).
    keep_stages : keep intermediate results for ``ChangeResult.write(debug=True)``.
    """
    cfg = _as_config(config)
    prog = _Progress(progress)

    prog.stage("load")
    ref = reference if isinstance(reference, Scan) else load_scan(reference, cfg.input, "reference")
    prog.report(0.5)
    res = rescan if isinstance(rescan, Scan) else load_scan(rescan, cfg.input, "rescan")
    if rescan_to_reference is not None:
        m = rescan_to_reference if isinstance(rescan_to_reference, np.ndarray) else load_transform(rescan_to_reference)
        res = transform_scan(res, m)

    prog.stage("views")
    if poses is None:
        cameras = generate_views(ref.points, cfg.views)
        pose_source = "generated"
    else:
        cameras = poses if isinstance(poses, list) else load_poses(poses)
        cameras = [c.scaled(cfg.views.render_scale) for c in cameras]
        pose_source = "given"

    prog.stage("render")
    det = cfg.detection
    d_s = render_depths(ref, cameras, det.splat_radius_factor * ref.spacing, lambda f: prog.report(0.5 * f))
    if not any(np.isfinite(d).any() for d in d_s):
        raise InputError(f"poses: none of the {len(cameras)} views sees the reference scan", "poses_see_nothing")
    d_r = render_depths(res, cameras, det.splat_radius_factor * res.spacing, lambda f: prog.report(0.5 + 0.5 * f))

    prog.stage("detect")
    initial = detect_initial_changes(ref, res, cameras, det, prog.report, depths=(d_s, d_r))
    if initial.valid_pixels == 0:
        raise InputError("poses: no view sees both scans (the scans do not overlap in any view)",
                         "poses_see_nothing")

    prog.stage("supervoxels")
    sv_ref = compute_supervoxels(ref.points, ref.colors, ref.normals, cfg.supervoxels, ref.spacing)
    prog.report(0.5)
    sv_res = compute_supervoxels(res.points, res.colors, res.normals, cfg.supervoxels, res.spacing)

    prog.stage("descriptors")
    descriptor = get_descriptor(cfg.descriptor)
    eyes = np.array([c.center for c in cameras])
    thinned = [thin_points(scan.points, scan.colors, cfg.descriptor.voxel_size) for scan in (ref, res)]
    if hasattr(descriptor, "with_frame"):  # descriptors with room-normalised inputs share one frame
        descriptor = descriptor.with_frame(thinned[0][0], thinned[1][0])
    all_det = np.concatenate([initial.reference_points, initial.rescan_points])
    sides = []
    for k, (pts, cols) in enumerate(thinned):
        normals = oriented_normals(pts, cfg.descriptor.normal_radius, eyes)
        desc = descriptor.describe(pts, cols, normals)
        if cfg.registration.match_region == "detections":
            keep = np.zeros(len(pts), dtype=bool)
            if len(all_det):
                d, _ = cKDTree(all_det).query(pts, distance_upper_bound=cfg.registration.region_radius)
                keep = np.isfinite(d)
            pts, desc = pts[keep], desc[keep]
        sides.append((pts, desc))
        prog.report(0.5 * (k + 1))

    prog.stage("registration")
    transforms, match_stats = dominant_transforms(sides[0][0], sides[0][1], sides[1][0], sides[1][1],
                                                  cfg.registration)

    prog.stage("optimization")
    g_ref = SideGraph(ref.points, sv_ref.labels, sv_ref.edges, initial.reference_changed, cKDTree(res.points))
    g_res = SideGraph(res.points, sv_res.labels, sv_res.edges, initial.rescan_changed, cKDTree(ref.points))
    mats = [t.matrix for t in transforms]
    lab_ref, lab_res = optimize(g_ref, g_res, mats, cfg.optimization)
    ref_changed = lab_ref.changed[sv_ref.labels]
    res_changed = lab_res.changed[sv_res.labels]

    prog.stage("objects")
    objects = extract_objects(ref.points, ref.colors, ref_changed, res.points, res.colors, res_changed,
                              mats, cfg.objects)
    timings = prog.finish()

    stages = {}
    if keep_stages:
        stages = {
            "initial_reference": (initial.reference_points, None),
            "initial_rescan": (initial.rescan_points, None),
            "supervoxels_reference": (ref.points, {"supervoxel": sv_ref.labels,
                                                   "changed": ref_changed.astype(np.int32)}),
            "supervoxels_rescan": (res.points, {"supervoxel": sv_res.labels,
                                                "changed": res_changed.astype(np.int32)}),
        }
    inputs = {"reference": {"kind": ref.kind, "points": ref.num_points},
              "rescan": {"kind": res.kind, "points": res.num_points},
              "views": len(cameras), "poses": pose_source, "coverage": round(initial.coverage, 4),
              "threshold_m": round(initial.threshold, 4),
              "initial_points": {"reference": int(len(initial.reference_points)),
                                 "rescan": int(len(initial.rescan_points))},
              "supervoxels": {"reference": sv_ref.count, "rescan": sv_res.count},
              **match_stats}
    return ChangeResult(objects=objects, transforms=transforms, timings_s=timings,
                        config=cfg.model_dump(mode="json"), inputs=inputs,
                        reference_points=ref.points, rescan_points=res.points,
                        reference_colors=ref.colors, rescan_colors=res.colors, stages=stages)
