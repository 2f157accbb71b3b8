"""The whole method, stage by stage: ``detect_changes``.

    load -> alignment -> views -> step 1 (render + detect) -> supervoxels -> descriptors
         -> step 2 (registration) -> step 3 (optimization) -> step 4 (objects)

``method`` picks what runs after step 1: ``ours``, or one of the paper's baselines
(``pipeline/evaluation/baselines.py``). :func:`run_methods` runs several methods on one pair and
computes each shared stage once (the benchmark).

Each stage lives in its own module; this one only strings them together, times them and
reports progress. ``progress(stage, fraction)`` is called with the overall fraction in
[0, 1]; raising :class:`~pipeline.errors.Cancelled` inside it stops the run.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .alignment import (Alignment, UpEstimate, align_scans, reference_cloud, rotation_onto, unit_spacing,
                        up_from_poses)
from .config import PipelineConfig
from .detection import detect_initial_changes, reference_coverage, render_scan, scan_gaps
from .errors import InputError
from .features import get_descriptor
from .io import frame_views, load_scan, load_transform, thin_points, transform_points
from .objects import ChangedObject, ScanGeometry, estimate_normals, extract_objects, floor_height, scan_geometry
from .optimization import SideGraph, optimize
from .registration import RigidTransform, dominant_transforms
from .result import ChangeResult
from .scan import Scan
from .supervoxels import compute_supervoxels
from .views import Camera, generate_views, load_poses

ProgressFn = Callable[[str, float], None]

# share of the run each stage takes (for the overall fraction)
STAGES = {"load": 0.05, "alignment": 0.03, "views": 0.02, "render": 0.22, "detect": 0.08, "supervoxels": 0.15,
          "descriptors": 0.15, "registration": 0.08, "optimization": 0.1, "objects": 0.12,
          "taneja": 0.1, "ransac-inliers": 0.02, "c2c": 0.1}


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


UP_TURN_DEG = 1.0      # scans whose up is tilted more than this from +z are turned into a z-up frame...
UP_LEVEL_MAX_DEG = 15.0  # ...by at most this much when the up comes from the scan itself (the floor)


def working_frame(up: UpEstimate, max_tilt_deg: float = UP_TURN_DEG) -> np.ndarray:
    """4x4 rotation taking the estimated ``up`` onto +z, or the identity when up is within
    ``max_tilt_deg`` of +z already (a z-up scan is left exactly as it is). An up estimated from
    the scan's floor turns it by at most ``UP_LEVEL_MAX_DEG`` (levelling): on a partial scan the
    largest plane may be a wall (a 3RScan sub-scan's estimate lies 89 degrees off its true up);
    an up from camera poses (their upright axes) may turn it by any angle (+y-up captures)."""
    v = np.asarray(up.vector, dtype=float)
    m = np.eye(4)
    tilt = np.degrees(np.arccos(np.clip(v[2] / np.linalg.norm(v), -1, 1)))
    if tilt > max_tilt_deg and (up.method == "poses" or tilt <= UP_LEVEL_MAX_DEG):
        m[:3, :3] = rotation_onto(v, np.array([0.0, 0.0, 1.0]))
    return m


def object_in_frame(obj: ChangedObject, m: np.ndarray) -> ChangedObject:
    """The object with its points and transform carried by the rigid 4x4 ``m`` (T -> m T m^-1)."""
    def side(s):
        return None if s is None else replace(s, points=transform_points(m, s.points))
    t = None if obj.transform is None else m @ obj.transform @ np.linalg.inv(m)
    return replace(obj, transform=t, reference=side(obj.reference), rescan=side(obj.rescan))


def transform_scan(scan: Scan, m: np.ndarray) -> Scan:
    """The scan moved by the 4x4 rigid transform ``m``."""
    rot = m[:3, :3]
    return replace(scan, points=transform_points(m, scan.points),
                   normals=None if scan.normals is None else np.einsum("ij,nj->ni", rot, scan.normals),
                   vertices=None if scan.vertices is None else transform_points(m, scan.vertices))


class Described(NamedTuple):
    """One side's matching input: ``points`` (N, 3) m; ``descriptors`` (N, D), or (V, N, D) with
    ``views`` (V, 4, 4): descriptor rows of the points moved by each view's transform."""

    points: np.ndarray
    descriptors: np.ndarray
    views: np.ndarray | None = None


def yaw_turns(n: int, centre: np.ndarray) -> np.ndarray:
    """(n, 4, 4) rotations about the vertical through ``centre`` by 360 k / n degrees, k = 0..n-1."""
    out = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        a = 2.0 * np.pi * k / n
        c, s = np.cos(a), np.sin(a)
        out[k, :2, :2] = [[c, -s], [s, c]]
        out[k, :3, 3] = centre - out[k, :3, :3] @ centre
    return out


def oriented_normals(points: np.ndarray, radius: float, eyes: np.ndarray) -> np.ndarray:
    """(N, 3) normals by local PCA (Open3D), each flipped to face its nearest camera centre."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    n = np.asarray(pcd.normals).copy()
    _, j = cKDTree(eyes).query(points, workers=-1)
    flip = np.einsum("ij,ij->i", n, eyes[j] - points) < 0
    n[flip] *= -1
    return n


def _load_rescan(path, cfg: PipelineConfig, ref: Scan) -> Scan:
    """The rescan; one too large to be in metres beside a reference that is becomes ``units_mismatch``
    naming the likely factor (a room in millimetres spans thousands of units)."""
    import re
    try:
        return load_scan(path, cfg.input, "rescan")
    except InputError as exc:
        found = re.search(r"scene extent (\d+) m", str(exc))
        if exc.code != "scene_too_large" or not found or not cfg.alignment.check_units:
            raise
        ref_extent = max(float(np.ptp(ref.points, axis=0).max()), 1e-9)
        factor = min((10, 100, 1000), key=lambda f: abs(np.log(float(found.group(1)) / ref_extent / f)))
        raise InputError(f"alignment: the rescan spans {found.group(1)} units against the reference's "
                         f"{ref_extent:.3g} m: it looks like it is not in metres (likely factor {factor}), "
                         "convert it to metres", "units_mismatch") from None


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


METHODS = ("ours", "palazzolo", "taneja", "c2c", "ransac-inliers", "gt-transforms")
# what `ocm bench` runs on every pair unless told (gt-transforms and ransac-inliers on request)
DEFAULT_METHODS = ("ours", "palazzolo", "taneja", "c2c")


def load_gt_transforms(source) -> list[np.ndarray]:
    """Ground-truth transforms (reference -> rescan) from a result.json path (its moved objects'
    ``transform``, else its ``transforms`` list), a dict of that schema, or a list of 4x4."""
    import json
    if source is None:
        raise InputError("gt-transforms: the method needs the ground-truth transforms (--gt-transforms)",
                         "missing_gt_transforms")
    if isinstance(source, (str, Path)):
        p = Path(source)
        if p.is_dir():
            p = p / "result.json"
        if not p.is_file():
            raise InputError(f"gt-transforms: file not found: {p}", "missing_file")
        try:
            source = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"gt-transforms: {p.name} is not valid JSON ({exc})", "bad_transform") from None
    if isinstance(source, dict):
        mats = [o["transform"] for o in source.get("objects", []) if o.get("transform") is not None]
        if not mats:
            mats = [t["matrix"] for t in source.get("transforms", [])]
        source = mats
    out = [np.asarray(m, dtype=float) for m in source]
    for m in out:
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InputError("gt-transforms: every transform must be a finite 4x4 matrix", "bad_transform")
    return out


class _Run:
    """The stages of one pair, each computed once and shared by the methods that need it."""

    def __init__(self, reference, rescan, poses, cfg: PipelineConfig, prog: "_Progress", rescan_to_reference,
                 reference_cache=None):
        self.cfg, self.prog = cfg, prog
        self.refcache = reference_cache   # pipeline/reference.py: the reference's products, computed once
        self.stage_time: dict[str, float] = {}
        t0 = time.perf_counter()
        prog.stage("load")
        self.ref = self._reference_product("scan", lambda: reference if isinstance(reference, Scan)
                                           else load_scan(reference, cfg.input, "reference"))
        prog.report(0.5)
        res = rescan if isinstance(rescan, Scan) else _load_rescan(rescan, cfg, self.ref)
        given = np.eye(4)
        if rescan_to_reference is not None:
            given = (rescan_to_reference if isinstance(rescan_to_reference, np.ndarray)
                     else load_transform(rescan_to_reference))
            res = transform_scan(res, given)
        ta = time.perf_counter()
        self.stage_time["load"] = ta - t0
        prog.stage("alignment")   # from the given transform, if any; never moves the reference
        up_ref = self.refcache.get("up", cfg) if self.refcache is not None else None
        ref_cloud = self._reference_product("alignment", lambda: reference_cloud(self.ref.points, cfg.alignment))
        self.alignment: Alignment = align_scans(self.ref.points, res.points, cfg.alignment,
                                                unit_spacing(self.ref.spacing, self.ref.vertices, self.ref.triangles),
                                                unit_spacing(res.spacing, res.vertices, res.triangles),
                                                up_reference=up_ref, reference=ref_cloud)
        if self.refcache is not None and up_ref is None:
            self.refcache.put("up", cfg, self.alignment.up_reference)
        if self.alignment.method not in ("identity", "off"):
            res = transform_scan(res, self.alignment.matrix)
        self.rescan_to_reference = self.alignment.matrix @ given   # the whole transform applied
        self.given_transform = rescan_to_reference is not None
        self.res = res
        t1 = time.perf_counter()
        self.stage_time["alignment"] = t1 - ta
        prog.stage("views")
        cams = None
        if poses is None:   # an RGB-D folder's frames are the views (io.frame_views)
            poses = frame_views(self.ref, res, self.rescan_to_reference)
        if poses is not None:
            cams = poses if isinstance(poses, list) else load_poses(poses)
            cams = [c.scaled(cfg.views.render_scale) for c in cams]
        # up: the cameras' upright axis when poses are given, else the reference's floor
        up = up_from_poses([c.camera_to_world for c in cams]) if cams else None
        self.up: UpEstimate = up if up is not None else self.alignment.up_reference
        # the stages after this one take z as up (generated views, the floor, furniture motions):
        # scans captured with another axis up (+y: ARKit, many RGB-D sequences) or not levelled
        # (a real ScanNet room's floor is 7.6 deg off its z) are turned into a z-up working frame,
        # and every result is turned back into the reference's frame
        self.to_work = working_frame(self.up)
        if not np.array_equal(self.to_work, np.eye(4)):
            self.ref, self.res = transform_scan(self.ref, self.to_work), transform_scan(self.res, self.to_work)
            if cams:
                cams = [replace(c, camera_to_world=self.to_work @ c.camera_to_world) for c in cams]
        if cams is None:
            self.cameras = self._reference_product("views", lambda: generate_views(self.ref.points, cfg.views),
                                                   framed=True)
            self.pose_source = "generated"
        else:
            self.cameras = cams
            self.pose_source = getattr(poses, "source", "given")
        self.stage_time["views"] = time.perf_counter() - t1
        self._cache: dict = {}
        self._nested: list[float] = []
        self._trees: tuple[cKDTree, cKDTree] | None = None

    def _reference_product(self, name: str, compute, framed: bool = False, when: bool = True):
        """``compute()``, or the reference cache's copy of it (stored on a miss). ``framed``: the
        product lives in the working frame, so it is used only when this run's frame is the same."""
        if self.refcache is None or not when:
            return compute()
        hit = self.refcache.get(name, self.cfg)
        if hit is not None:
            if not framed:
                return hit
            frame, value = hit
            if np.array_equal(frame, self.to_work):
                return value
        value = compute()
        self.refcache.put(name, self.cfg, (self.to_work, value) if framed else value)
        return value

    def _once(self, name, fn, needs=()):
        """``fn()`` once per run, cached under ``name``. ``needs``: the stages ``fn`` uses, computed
        first, so that progress names the stages in the order they run."""
        if name not in self._cache:
            for need in needs:
                need()
            self.prog.stage(name.split(":")[0])
            self._nested.append(0.0)
            t0 = time.perf_counter()
            self._cache[name] = fn()
            elapsed = time.perf_counter() - t0
            # a stage's own time: without the stages it computed on the way (they have their own)
            self.stage_time[name] = elapsed - self._nested.pop()
            if self._nested:
                self._nested[-1] += elapsed
        return self._cache[name]

    def trees(self) -> tuple[cKDTree, cKDTree]:
        """The (reference, rescan) cKDTrees of the working points, built once per run (the
        reference's once per scene) and shared by steps 1, 3 and 4."""
        if self._trees is None:
            self._trees = (self._reference_product("tree", lambda: cKDTree(self.ref.points), framed=True),
                           cKDTree(self.res.points))
        return self._trees

    def gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Each scan's points' distances to the other scan (:func:`~pipeline.detection.scan_gaps`),
        measured once and read by steps 1 and 3."""
        if "gaps" not in self._cache:
            tree_ref, tree_res = self.trees()
            self._cache["gaps"] = (scan_gaps(self.ref.points, tree_res), scan_gaps(self.res.points, tree_ref))
        return self._cache["gaps"]

    def geometry(self) -> tuple[ScanGeometry, ScanGeometry]:
        """Step 4's :class:`~pipeline.objects.ScanGeometry` of both scans (the reference's once per scene)."""
        if "geometry" not in self._cache:
            tree_ref, tree_res = self.trees()
            normals, floor_z = self._reference_product(
                "geometry", lambda: (estimate_normals(self.ref.points), floor_height(self.ref.points)), framed=True)
            self._cache["geometry"] = (ScanGeometry(tree_ref, normals, floor_z), scan_geometry(self.res.points, tree_res))
        return self._cache["geometry"]

    def initial(self):
        def render():
            det, ref, res, prog = self.cfg.detection, self.ref, self.res, self.prog
            r_s = self._reference_product("depths", lambda: render_scan(
                ref, self.cameras, det.splat_radius_factor * ref.spacing, lambda f: prog.report(0.5 * f)),
                framed=True, when=self.pose_source == "generated")
            if not any(np.isfinite(d).any() for d in r_s.depths):
                raise InputError(f"poses: none of the {len(self.cameras)} views sees the reference scan",
                                 "poses_see_nothing")
            r_r = render_scan(res, self.cameras, det.splat_radius_factor * res.spacing,
                              lambda f: prog.report(0.5 + 0.5 * f))
            return r_s, r_r

        renders = self._once("render", render)

        def detect():
            coverage = self._reference_product(   # the share of the reference the views see
                "coverage", lambda: reference_coverage(self.ref, renders[0].depths, self.cameras), framed=True,
                when=self.pose_source == "generated")
            initial = detect_initial_changes(self.ref, self.res, self.cameras, self.cfg.detection,
                                             self.prog.report, renders=renders, coverage=coverage, trees=self.trees(),
                                             gaps=self.gaps())
            if initial.valid_pixels == 0:
                raise InputError("poses: no view sees both scans (the scans do not overlap in any view)",
                                 "poses_see_nothing")
            return initial

        return self._once("detect", detect)

    def supervoxels(self):
        def run():
            ref, res, cfg = self.ref, self.res, self.cfg
            a = self._reference_product("supervoxels", lambda: compute_supervoxels(
                ref.points, ref.colors, ref.normals, cfg.supervoxels, ref.spacing), framed=True)
            self.prog.report(0.5)
            return a, compute_supervoxels(res.points, res.colors, res.normals, cfg.supervoxels, res.spacing)
        return self._once("supervoxels", run)

    def descriptors(self):
        """Per side, the points that enter the matching and their descriptors (:class:`Described`).
        What the descriptor can do is what :class:`~pipeline.features.Descriptor` declares."""
        def run():
            cfg, initial = self.cfg, self.initial()
            eyes = np.array([c.center for c in self.cameras])
            ref_thinned = self._reference_product("thinned", lambda: thin_points(
                self.ref.points, self.ref.colors, cfg.descriptor.voxel_size), framed=True)
            thinned = [ref_thinned, thin_points(self.res.points, self.res.colors, cfg.descriptor.voxel_size)]
            # one descriptor for both scans (one that normalises by the room gives both one frame)
            base = get_descriptor(cfg.descriptor)
            descriptor = base.with_frame(thinned[0][0], thinned[1][0])
            context = descriptor.context_radius   # None: the whole scan is context

            def describe(k, pts, cols, det_pts):
                """(Described, points the descriptor ran on) of side k (0 reference, 1 rescan)."""
                keep = np.ones(len(pts), dtype=bool)
                if cfg.registration.match_region == "detections":   # each side near its own detections
                    dist = np.full(len(pts), np.inf)
                    if len(det_pts):
                        # only distances up to the region and its context matter (farther: inf)
                        reach = cfg.registration.region_radius + (context or 0.0)
                        dist, _ = cKDTree(det_pts).query(pts, distance_upper_bound=np.nextafter(reach, np.inf),
                                                         workers=-1)
                    keep = dist <= cfg.registration.region_radius
                    if context is not None:   # a local descriptor needs only the region and a margin
                        crop = dist <= cfg.registration.region_radius + context
                        pts, keep = pts[crop], keep[crop]
                        cols = cols[crop] if cols is not None else None
                if not keep.any():   # nothing detected on this side (a pair without change): no matches
                    return Described(pts[:0], np.zeros((0, 1), dtype=np.float32)), 0
                normals = oriented_normals(pts, cfg.descriptor.normal_radius, eyes)
                # the rescan of a descriptor that is not rotation invariant: also turned about the
                # vertical through its region's centre, one description per turn
                n_views = descriptor.yaw_views if k == 1 else 1
                turns = yaw_turns(n_views, pts[keep].mean(axis=0)) if n_views > 1 else np.eye(4)[None]
                descs, ran = [], 0
                for j, g in enumerate(turns):
                    moved_pts = transform_points(g, pts)
                    ran += descriptor.points_run(moved_pts, keep)
                    if j == 0:
                        # the building (floor, walls...) never moves: out of the matching, where the
                        # descriptor tells it (the network still sees it as context)
                        desc, structure = descriptor.describe_with_structure(moved_pts, cols, normals, where=keep)
                        if structure is not None:
                            keep = keep & ~structure
                    else:
                        desc = descriptor.describe(moved_pts, cols, normals @ g[:3, :3].T, where=keep)
                    descs.append(desc[keep])
                    self.prog.report(0.5 * (k + (j + 1) / len(turns)))
                if len(turns) == 1:
                    return Described(pts[keep], descs[0]), ran
                return Described(pts[keep], np.stack(descs), turns), ran

            # the reference's side depends on the reference alone (a scene caches it) when it is
            # described whole (match_region 'scene', not near the detections), in a frame of its
            # own (the descriptor's frame is not the two scans' joint one) and seen from its own
            # generated views (the normals face them)
            alone = (cfg.registration.match_region == "scene" and descriptor is base
                     and self.pose_source == "generated")
            (ref_pts, ref_cols), (res_pts, res_cols) = thinned
            ref_side, ref_ran = self._reference_product(
                "descriptors", lambda: describe(0, ref_pts, ref_cols, initial.reference_points), framed=True,
                when=alone)
            self.prog.report(0.5)
            res_side, res_ran = describe(1, res_pts, res_cols, initial.rescan_points)
            self.prog.report(1.0)
            self.described_points = ref_ran + res_ran   # points the descriptor ran on (for s per 100k points)
            return [ref_side, res_side]
        return self._once("descriptors", run, needs=[self.initial])

    def registration(self):
        def run():
            sides = self.descriptors()
            return dominant_transforms(sides[0].points, sides[0].descriptors, sides[1].points, sides[1].descriptors,
                                       self.cfg.registration, views_b=sides[1].views)
        return self._once("registration", run, needs=[self.descriptors])

    def optimized(self, transforms: list[RigidTransform], key: str):
        def run():
            (sv_ref, sv_res), initial = self.supervoxels(), self.initial()
            ref, res = self.ref, self.res
            tree_ref, tree_res = self.trees()
            gap_ref, gap_res = self.gaps()
            g_ref = SideGraph(ref.points, sv_ref.labels, sv_ref.edges, initial.reference_changed, tree_res, gap_ref)
            g_res = SideGraph(res.points, sv_res.labels, sv_res.edges, initial.rescan_changed, tree_ref, gap_res)
            lab_ref, lab_res = optimize(g_ref, g_res, [t.matrix for t in transforms], self.cfg.optimization)
            return lab_ref.changed[sv_ref.labels], lab_res.changed[sv_res.labels]
        return self._once(key, run, needs=[self.supervoxels, self.initial])

    def objects(self, changed: tuple[np.ndarray, np.ndarray], mats: list[np.ndarray], key: str):
        ref, res = self.ref, self.res

        def run():
            geometry = self.geometry() if changed[0].any() or changed[1].any() else None
            return extract_objects(ref.points, ref.colors, changed[0], res.points, res.colors, changed[1], mats,
                                   self.cfg.objects, geometry=geometry)
        return self._once(key, run)

    def method(self, name: str, gt_transforms=None) -> tuple[list, list[RigidTransform], dict, list[str]]:
        """(objects, transforms, match stats, stages used) of one method."""
        from .evaluation import baselines
        if name == "c2c":   # cloud to cloud: no rendering, no step 1
            objs = self._once("c2c", lambda: baselines.c2c_objects(self.ref, self.res))
            return objs, [], {}, ["c2c"]
        initial = self.initial()
        stats: dict = {}
        if name == "palazzolo":
            changed = (initial.reference_changed, initial.rescan_changed)
            return self.objects(changed, [], "objects:palazzolo"), [], stats, ["render", "detect", "objects:palazzolo"]
        if name == "taneja":
            changed = self._once("taneja", lambda: baselines.taneja_labels(self.ref, self.res, initial))
            return (self.objects(changed, [], "objects:taneja"), [], stats,
                    ["render", "detect", "taneja", "objects:taneja"])
        if name == "gt-transforms":
            transforms = [RigidTransform(m, 0) for m in load_gt_transforms(gt_transforms)]
            used = ["render", "detect", "supervoxels"]
        else:
            transforms, stats = self.registration()
            used = ["render", "detect", "descriptors", "registration"]
        if name == "ransac-inliers":
            changed = self._once("ransac-inliers", lambda: baselines.ransac_inlier_labels(
                self.ref, self.res, self.descriptors(), transforms, self.cfg.descriptor.voxel_size))
            mats = [t.matrix for t in transforms]
            return (self.objects(changed, mats, "objects:ransac-inliers"), transforms, stats,
                    used + ["ransac-inliers", "objects:ransac-inliers"])
        if name not in ("ours", "gt-transforms"):
            raise InputError(f"method: unknown method {name!r} (one of {', '.join(METHODS)})", "bad_config")
        changed = self.optimized(transforms, f"optimization:{name}")
        objs = self.objects(changed, [t.matrix for t in transforms], f"objects:{name}")
        if name == "ours":
            used.insert(2, "supervoxels")
        return objs, transforms, stats, used + [f"optimization:{name}", f"objects:{name}"]


def run_methods(reference: str | Path | Scan, rescan: str | Path | Scan, methods: list[str],
                poses: str | Path | list[Camera] | None = None,
                config: PipelineConfig | dict | str | Path | None = None,
                progress: ProgressFn | None = None,
                rescan_to_reference: str | Path | np.ndarray | None = None,
                gt_transforms=None, keep_stages: bool = False, reference_cache=None) -> dict[str, ChangeResult]:
    """Several methods on one pair, each shared stage computed once (the benchmark). Each
    result's ``timings_s`` holds the stages that method needs and their sum as ``total``, as if
    it had run alone. ``reference_cache``: a :class:`pipeline.reference.ReferenceCache` of this
    reference; what depends on the reference alone is taken from it (or stored in it)."""
    for m in methods:
        if m not in METHODS:
            raise InputError(f"method: unknown method {m!r} (one of {', '.join(METHODS)})", "bad_config")
    if "gt-transforms" in methods:   # bad or missing ground truth fails before any work
        gt_transforms = load_gt_transforms(gt_transforms)
    cfg = _as_config(config)
    if cfg.descriptor.name != "fpfh" and {"ours", "ransac-inliers"} & set(methods):
        get_descriptor(cfg.descriptor)   # missing or unreadable weights fail before any work
    prog = _Progress(progress)
    run = _Run(reference, rescan, poses, cfg, prog, rescan_to_reference, reference_cache)
    base = {k: run.stage_time[k] for k in ("load", "alignment", "views")}
    outputs = {m: run.method(m, gt_transforms) for m in methods}
    prog.finish()
    # step 1's summary, when a method ran it (c2c alone renders nothing)
    initial = run.initial() if "detect" in run._cache else None
    ref, res = run.ref, run.res
    back = np.linalg.inv(run.to_work)   # the working frame back to the reference's
    turned = not np.array_equal(run.to_work, np.eye(4))
    if turned:
        ref, res = transform_scan(ref, back), transform_scan(res, back)
        outputs = {m: ([object_in_frame(o, back) for o in objs],
                       [replace(t, matrix=back @ t.matrix @ run.to_work) for t in trs], stats, used)
                   for m, (objs, trs, stats, used) in outputs.items()}
    results = {}
    for m, (objects, transforms, match_stats, used) in outputs.items():
        timings = dict(base)
        for key in used:
            stage = key.split(":")[0]
            timings[stage] = timings.get(stage, 0.0) + run.stage_time.get(key, 0.0)
        timings["total"] = sum(timings.values())
        inputs = {"reference": {"kind": ref.kind, "points": ref.num_points, **(ref.source or {})},
                  "rescan": {"kind": res.kind, "points": res.num_points, **(res.source or {})},
                  "alignment": {**run.alignment.to_dict(), "matrix": np.round(run.rescan_to_reference, 6).tolist(),
                                "given_transform": run.given_transform},
                  "up": {**run.up.to_dict(), "turned_to_z_up": turned},
                  "views": len(run.cameras), "poses": run.pose_source, **match_stats}
        if reference_cache is not None:   # what of the reference's own work was reused (or stored)
            inputs["reference_cache"] = {"reused": sorted(set(reference_cache.hits)),
                                         "stored": sorted(set(reference_cache.stored))}
        if initial is not None:
            inputs.update({"coverage": round(initial.coverage, 4), "threshold_m": round(initial.threshold, 4),
                           "surface_tolerance_m": round(initial.tolerance, 4),
                           "initial_points": {"reference": int(len(initial.reference_points)),
                                              "rescan": int(len(initial.rescan_points))}})
        if "descriptors" in used:
            inputs["descriptor"] = {"name": cfg.descriptor.name, "points": int(run.described_points)}
            if cfg.descriptor.name == "dgcnn":
                inputs["descriptor"]["yaw_views"] = cfg.descriptor.dgcnn_yaw_views
        stages = {}
        if keep_stages and initial is not None:
            stages = {"initial_reference": (transform_points(back, initial.reference_points), None),
                      "initial_rescan": (transform_points(back, initial.rescan_points), None)}
            if "supervoxels" in run._cache:
                sv_ref, sv_res = run.supervoxels()
                inputs["supervoxels"] = {"reference": sv_ref.count, "rescan": sv_res.count}
                key = f"optimization:{m}"
                if key in run._cache:
                    ref_changed, res_changed = run._cache[key]
                    stages["supervoxels_reference"] = (ref.points, {"supervoxel": sv_ref.labels,
                                                                    "changed": ref_changed.astype(np.int32)})
                    stages["supervoxels_rescan"] = (res.points, {"supervoxel": sv_res.labels,
                                                                 "changed": res_changed.astype(np.int32)})
        elif "supervoxels" in run._cache:
            sv_ref, sv_res = run.supervoxels()
            inputs["supervoxels"] = {"reference": sv_ref.count, "rescan": sv_res.count}
        results[m] = ChangeResult(objects=objects, transforms=transforms, timings_s=timings,
                                  config=cfg.model_dump(mode="json"), inputs=inputs,
                                  reference_points=ref.points, rescan_points=res.points,
                                  reference_colors=ref.colors, rescan_colors=res.colors, method=m, stages=stages)
    return results


def detect_changes(reference: str | Path | Scan, rescan: str | Path | Scan,
                   poses: str | Path | list[Camera] | None = None,
                   config: PipelineConfig | dict | str | Path | None = None,
                   progress: ProgressFn | None = None,
                   rescan_to_reference: str | Path | np.ndarray | None = None,
                   keep_stages: bool = False, method: str = "ours", gt_transforms=None,
                   reference_cache=None) -> ChangeResult:
    """Detect moved, added and removed objects between two scans of one scene.

    Parameters
    ----------
    reference, rescan : scan files (or loaded :class:`Scan`), metres, roughly aligned.
    poses : poses JSON / 3RScan folder / list of cameras; None generates viewpoints.
    config : :class:`PipelineConfig`, a dict of it (unknown keys refused) or a JSON file.
    progress : ``progress(stage, overall_fraction)``.
    rescan_to_reference : 4x4 applied to the rescan first (file or array).
    keep_stages : keep intermediate results for ``ChangeResult.write(debug=True)``.
    method : ``ours`` (default), or a baseline of the paper (``pipeline/evaluation/baselines.py``):
        ``palazzolo`` (step 1 only), ``taneja`` (step 1 + voxel graph cut with a colour term),
        ``ransac-inliers`` (the RANSAC inlier sets as objects), ``gt-transforms`` (ours with the
        ground-truth transforms instead of RANSAC's: the upper bound); or ``c2c``, the
        practitioner's peer (cloud-to-cloud distance over 5 cm + Euclidean clustering, removed /
        added by side, no moves, no rendering).
    gt_transforms : for ``gt-transforms``: a ground-truth result.json (path or dict) or 4x4 list.
    reference_cache : a :class:`pipeline.reference.ReferenceCache` of this reference (a scene's):
        the reference's own products (loaded scan, up, generated views, renders, coverage,
        supervoxels, thinned points; its descriptors where they depend on it alone) are taken from
        it when there and stored in it when not; the result is the same.
    """
    return run_methods(reference, rescan, [method], poses=poses, config=config, progress=progress,
                       rescan_to_reference=rescan_to_reference, gt_transforms=gt_transforms,
                       keep_stages=keep_stages, reference_cache=reference_cache)[method]
