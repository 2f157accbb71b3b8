"""Configuration of every stage, as pydantic models.

One model per stage, in the order the stages run (``docs/PIPELINE.md``); :class:`PipelineConfig`
strings them together. Unknown keys are refused everywhere (``extra="forbid"``),
so a typo in a config file is an error rather than a silently ignored setting.
Defaults are the paper's values where the paper gives one, else the released code's,
else ours (each field says which). All lengths are in metres, angles in degrees.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class RGBDConfig(_Strict):
    """An RGB-D frame folder (colour, depth, pose per frame, intrinsics) fused into a mesh by TSDF
    (``pipeline/rgbd.py``, Open3D's ``UniformTSDFVolume``). Defaults suit room scans from
    Kinect-class sensors (ours)."""

    voxel_size: float = Field(0.02, gt=0, description="TSDF voxel (m); grown when the scene's bounding cube "
                              "would need more than max_resolution voxels a side (result.json inputs gives the one used).")
    sdf_trunc: float = Field(0.08, gt=0, description="TSDF truncation distance (m), about 4 voxels.")
    depth_scale: float | None = Field(
        None, gt=0, description="Depth image units per metre; None: the layout's (7-Scenes 1000, 3RScan's "
        "m_depthShift, the generic layout's intrinsics.json depth_scale, else 1000: millimetres).")
    depth_trunc: float = Field(4.0, gt=0, description="Depth beyond this (m) is not fused (far readings are noisy; "
                               "7-Scenes' invalid 65535 mm lies beyond it).")
    frame_step: int = Field(1, ge=1, description="Fuse every n-th frame.")
    max_frames: int = Field(2000, ge=1, description="Refuse a folder with more frames than this (after frame_step).")
    max_resolution: int = Field(256, ge=16, description="At most this many voxels along each side of the TSDF cube "
                                "(memory grows with its cube: 256 is about 0.5 GB).")
    max_views: int = Field(100, ge=1, description="At most this many of the fused frames (evenly spaced) serve as "
                           "the views of step 1.")


class InputConfig(_Strict):
    """How scans become point sets for the 3D stages."""

    sample_spacing: float = Field(
        0.02, gt=0, description="Mean spacing (m) of the points sampled on a mesh's surface, "
        "and the voxel size a denser point cloud is thinned to (ours).")
    max_points: int = Field(
        2_000_000, gt=100, description="Refuse scans whose working point set would exceed this.")
    e57_scan: int | None = Field(
        None, ge=0, description="An E57 file with several scans: None merges them all, each placed by its pose; "
        "N takes scan N alone (0-based), in the file's frame.")
    rgbd: RGBDConfig = RGBDConfig()


class AlignmentConfig(_Strict):
    """The alignment stage before step 1: rescan onto reference (``pipeline/alignment.py``). Ours."""

    mode: Literal["auto", "refine", "off"] = Field(
        "auto", description="auto: keep the current pose when robust ICP from it converges with high overlap, "
        "else a global search over the room's structure (up, wall directions, occupancy correlation; FPFH + "
        "RANSAC when that is poor), then the robust refinement; refine: only the refinement; off: nothing.")
    voxel: float = Field(0.05, gt=0, description="Both scans are thinned to this voxel (m) for the stage.")
    max_points: int = Field(40000, ge=100, description="At most this many thinned points per scan (seeded "
                            "subsample): bounds the time on large scans.")
    icp_points: int = Field(10000, ge=100, description="Rescan points (seeded subsample) that the ICP moves "
                            "onto all the reference's thinned points.")
    screen_points: int = Field(3000, ge=100, description="Rescan points of the one coarse ICP that screens "
                               "each global hypothesis.")
    probe_points: int = Field(5000, ge=100, description="Points per scan on which the overlap is measured.")
    normal_radius: float = Field(0.12, gt=0, description="Normal estimation radius (m).")
    icp_distance: float = Field(0.1, gt=0, description="Robust ICP correspondence distance (m), first this, "
                                "then half of it.")
    tukey_k: float = Field(0.05, gt=0, description="Tukey kernel width (m) of the point-to-plane residuals, "
                           "first this, then half of it: moved furniture beyond it gets no weight.")
    icp_iterations: int = Field(30, ge=1, description="ICP iterations per run.")
    polish_axes: int = Field(0, ge=0, description="The polish moves only rescan points whose normals lie near one "
                             "of the reference's this many dominant normal directions (3: a room's floor and two wall "
                             "directions; real revisits within 3 cm structure RMS 12 -> 14 of 15, but the real suite's "
                             "detection loses 0.01 mean IoU and 0.02 precision); 0: every ICP point.")
    polish_axes_deg: float = Field(12.0, ge=0, lt=90, description="... within this angle (deg); 0: every ICP point.")
    polish_min_share: float = Field(0.25, ge=0, le=1, description="... unless fewer than this share of the probe "
                                    "points qualify (then every ICP point).")
    overlap_distance: float = Field(0.05, gt=0, description="A point on a non-horizontal surface with a point "
                                    "of the other scan within this (m) overlaps (the larger share of the two scans).")
    agree_overlap: float = Field(0.5, gt=0, le=1, description="auto: the scans already agree when ICP from the "
                                 "current pose reaches this overlap with a small correction.")
    agree_motion: float = Field(0.1, gt=0, description="auto: a small correction moves the rescan's centroid by at "
                                "most this (m): ICP slides a regular room along its walls by tens of cm into a "
                                "wrong pose with high overlap, so larger corrections go to the global search "
                                "(where the ICP pose still competes).")
    agree_rotation_deg: float = Field(3.0, gt=0, description="auto: ... and rotates by at most this (deg).")
    keep_motion: float = Field(
        0.005, ge=0, description="A refinement moving no point of the scan more than this (m) is not applied: "
        "scans that agree within noise keep the identity exactly.")
    tight_distance: float = Field(0.03, gt=0, description="A refinement is applied only when it lowers the mean "
                                  "squared point-to-plane residual of the rescan, residuals capped at this (m).")
    min_overlap: float = Field(0.35, gt=0, le=1, description="Below this overlap after the best alignment the "
                               "run is refused (alignment_failed): revisits of one real room overlap by 0.45-0.96, "
                               "different rooms by at most 0.27.")
    prefer_margin: float = Field(0.02, ge=0, description="auto: the current pose wins over a global hypothesis "
                                 "whose overlap is at most this much higher (symmetric rooms).")
    correlation_cell: float = Field(0.15, gt=0, description="Occupancy cell (m) of the translation search.")
    wall_peaks: int = Field(1, ge=1, description="Dominant wall directions per scan (each gives 4 yaws).")
    translations_per_yaw: int = Field(2, ge=1, description="Translation peaks kept per yaw hypothesis.")
    refine_hypotheses: int = Field(3, ge=1, description="The best hypotheses by overlap refined by ICP.")
    fpfh_voxel: float = Field(0.1, gt=0, description="Voxel (m) of the FPFH + RANSAC fallback.")
    ransac_iterations: int = Field(100000, ge=1, description="RANSAC iterations of the fallback.")
    check_units: bool = Field(True, description="Refuse a rescan whose extent and spacing differ from the "
                              "reference's by a factor near 10, 100 or 1000 (units_mismatch).")
    units_tolerance: float = Field(2.0, gt=1, description="... within this factor of 10, 100 or 1000.")
    seed: int = Field(0, description="Random seed of the subsample and RANSAC.")


class ViewsConfig(_Strict):
    """Viewpoints generated when no poses are given (see ``pipeline/views.py``)."""

    width: int = Field(320, ge=16, description="Image width (px) of generated views.")
    height: int = Field(240, ge=16, description="Image height (px) of generated views.")
    fov_deg: float = Field(75.0, gt=10, lt=170, description="Horizontal field of view of generated views.")
    grid_spacing: float = Field(1.2, gt=0, description="Spacing (m) of the grid of camera positions.")
    camera_height: float = Field(1.5, description="Camera height (m) above the scene's floor (lowest z).")
    yaw_steps: int = Field(8, ge=1, description="Viewing directions per position, evenly in yaw.")
    pitch_deg: list[float] = Field([-35.0], description="Pitch angles (down is negative) per direction.")
    min_clearance: float = Field(0.25, ge=0, description="Camera positions closer than this to the scan are dropped.")
    max_views: int = Field(240, ge=1, description="At most this many views (evenly thinned).")
    render_scale: float = Field(
        0.5, gt=0, le=1, description="Given poses are rendered at this fraction of their resolution "
        "(intrinsics scaled accordingly); 0.5 turns 640x480 into 320x240 (ours).")


class DetectionConfig(_Strict):
    """Step 1: depth-map comparison, GHT threshold, back-projection (``pipeline/detection.py``)."""

    ght_nu: float = Field(0.0, ge=0, description="GHT nu (Barron 2020). nu=tau=kappa=0, omega=0.5 is Otsu.")
    ght_tau: float = Field(0.0, ge=0, description="GHT tau.")
    ght_kappa: float = Field(0.0, ge=0, description="GHT kappa.")
    ght_omega: float = Field(0.5, gt=0, lt=1, description="GHT omega.")
    histogram_bins: int = Field(256, ge=8, description="Bins of the pooled depth-difference histogram.")
    min_difference: float = Field(
        0.05, ge=0, description="Hard floor (m) under the GHT threshold (released code: 0.10 m; ours 0.05 "
        "so that 5-10 cm moves are seen).")
    max_difference: float = Field(
        3.0, gt=0, description="Differences above this (m) are clipped into the last histogram bin.")
    surface_tolerance: float | Literal["auto"] = Field(
        "auto", description="A changed pixel is kept only when the scan point it shows (the nearest point "
        "of the nearer scan to the back-projected pixel) lies farther than this (m) from the other scan; "
        "nearer, the other scan explains it without change (misalignment, grazing angles, sampling). "
        "'auto' = tolerance_factor x the median distance of one scan's points to the other's nearest "
        "point (spacing, noise and residual misalignment together), within [tolerance_min, "
        "tolerance_max]. Ours; a float fixes it.")
    tolerance_factor: float = Field(
        2.5, gt=0, description="With surface_tolerance='auto': the multiple of the median point-to-scan "
        "distance (on a no-change real ScanNet pair the 99.5th percentile is 2.3 x the median).")
    tolerance_min: float = Field(0.01, ge=0, description="With 'auto': the smallest tolerance (m).")
    tolerance_max: float = Field(0.08, gt=0, description="With 'auto': the largest tolerance (m).")
    tolerance_per_range2: float = Field(
        0.0025, ge=0, description="Range term (1/m): the tolerance grows by this x depth^2 (m) of the "
        "view that sees the point; two real RGB-D visits disagree by about 1 cm at 2 m, 2 cm at 3 m, "
        "5 cm at 4-5 m.")
    min_cluster_points: int = Field(
        10, ge=1, description="Changed points in a cluster (26-connected on a 10 cm grid) of fewer points "
        "are speckle (sampling, grazing pixels) and not changed: on real scans such 1-3 point specks "
        "are scattered over the room, and each one widens step 2's matching region. Ours.")
    splat_radius_factor: float = Field(
        0.75, gt=0, description="Point-cloud splat radius = factor x point spacing (m).")
    dedup_voxel: float = Field(0.01, gt=0, description="Voxel (m) on which detections of all views are merged.")
    assign_radius: float | None = Field(
        None, description="A scan point within this (m) of a kept detection that is itself farther than "
        "the tolerance from the other scan is initially changed too; None = 1.5 x the scan's spacing.")


class SupervoxelConfig(_Strict):
    """VCCS supervoxels (Papon et al. 2013), ``pipeline/supervoxels.py``."""

    voxel_resolution: float | Literal["auto"] = Field(
        "auto", description="Voxel size (m). Released code: 0.008, which leaves supervoxels without "
        "neighbours on 1-2 cm data; 'auto' = max(0.008, auto_voxel_factor x point spacing) (ours).")
    auto_voxel_factor: float = Field(
        1.5, gt=0, description="With voxel_resolution='auto': voxel = this x the scan's point spacing; "
        "at 1.0 about a third of the voxels on randomly sampled surfaces are empty and the graph frays.")
    seed_resolution: float = Field(0.1, gt=0, description="Seed grid spacing (m). Released code: 0.1.")
    color_importance: float = Field(0.2, ge=0, description="Released code: 0.2.")
    spatial_importance: float = Field(0.4, ge=0, description="Released code: 0.4.")
    normal_importance: float = Field(1.0, ge=0, description="Released code: 1.0.")
    refinement_iterations: int = Field(3, ge=1, description="Expansion / recentring rounds.")


class DescriptorConfig(_Strict):
    """Per-point descriptors for matching (``pipeline/features/``)."""

    name: Literal["fpfh", "dgcnn"] = Field("fpfh", description="FPFH (Open3D) or the learned DGCNN.")
    voxel_size: float = Field(0.04, gt=0, description="Points are thinned to this voxel (m) before description.")
    fpfh_radius: float = Field(0.2, gt=0, description="FPFH feature radius (m).")
    normal_radius: float = Field(0.08, gt=0, description="Normal estimation radius (m).")
    dgcnn_weights: str | None = Field(
        None, description="Path of the DGCNN state_dict; None = environment variable OCM_DGCNN_WEIGHTS.")
    dgcnn_layer: Literal["stages", "conv7", "conv8"] = Field(
        "stages", description="DGCNN layer used as the descriptor: 'stages' (192-d EdgeConv outputs; best "
        "nearest-neighbour matches on the 3RScan sub-scans), 'conv7' (512-d) or 'conv8' (256-d).")
    dgcnn_device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="Device for the DGCNN; 'auto' = CUDA when available.")
    dgcnn_threads: int | None = Field(
        None, ge=1, description="torch CPU threads for the DGCNN; None = all CPUs this process may use.")
    dgcnn_yaw_views: int = Field(
        8, ge=1, le=36, description="The DGCNN is not rotation invariant: the rescan is also described "
        "turned about the vertical by 360/n degree steps (n views, 1 = as is), and the matches of every "
        "view enter the RANSAC.")
    dgcnn_skip_structure: bool = Field(
        True, description="Leave the points the DGCNN labels ceiling, floor, wall, beam or column (they never "
        "move) out of the matching: its position-dependent features match floor to floor and wall to wall "
        "at a block's stride, which makes strong false motions.")


class RegistrationConfig(_Strict):
    """Step 2: matching, static filter, iterative RANSAC (``pipeline/registration.py``)."""

    match_region: Literal["scene", "detections"] = Field(
        "detections", description="Match over the whole scene (paper) or, on each side, only near that "
        "side's initial detections (ours).")
    region_radius: float = Field(0.3, gt=0, description="With match_region='detections': radius (m) around them.")
    max_keypoints: int = Field(8000, ge=10, description="At most this many points per side enter the "
                               "matching (seeded uniform subsample; exact matching costs their product).")
    mutual: bool = Field(True, description="Keep only mutual nearest neighbours in descriptor space.")
    static_distance: float = Field(
        0.2, ge=0, description="Matches shorter than this (m) are static background (released code: 0.2).")
    inlier_distance: float = Field(
        0.08, gt=0, description="RANSAC inlier distance (m). Released code: 0.5, which lets one model absorb all.")
    ransac_iterations: int = Field(2000, ge=1, description="Hypotheses per RANSAC round.")
    furniture_motions: bool = Field(
        True, description="Only motions that furniture makes are hypotheses: turned about the vertical by "
        "at most max_tilt_deg off it, lifted by at most max_lift (z up). Ours.")
    max_tilt_deg: float = Field(10.0, ge=0, le=180, description="With furniture_motions: largest tilt (deg) of "
                                "the vertical.")
    max_lift: float = Field(0.2, ge=0, description="With furniture_motions: largest vertical shift (m) of the "
                            "moved points.")
    min_inliers: int = Field(15, ge=3, description="A round whose best model has fewer inliers ends the loop.")
    max_rounds: int = Field(15, ge=1, description="At most this many RANSAC rounds (ours: bounds the time; "
                            "rounds after the top-k rarely matter).")
    top_k: int = Field(5, ge=1, description="Keep the k transforms with most inliers (paper: 5).")
    refine: bool = Field(True, description="Refine every RANSAC model by ICP on the points around its "
                         "support, merge the ones that then move their support alike, and keep the top k "
                         "(rough copies of one motion, e.g. from a descriptor's turned views, then take one "
                         "slot instead of several).")
    refine_radius: float = Field(0.15, gt=0, description="With refine: points within this (m) of a model's "
                                 "matched points enter its ICP.")
    refine_distance: float = Field(0.05, gt=0, description="With refine: ICP correspondence distance (m), "
                                   "first twice this, then this.")
    seed: int = Field(0, description="Random seed (results are deterministic for a seed).")


class OptimizationConfig(_Strict):
    """Step 3: supervoxel labelling (``pipeline/optimization.py``)."""

    method: Literal["graphcut", "cutpursuit"] = Field(
        "graphcut", description="Paper: per-transform binary Potts labelling by s-t min cut. "
        "'cutpursuit': the released code's KL + d1 total variation over the union of the top-k "
        "(needs the 'cutpursuit' extra).")
    p_changed_detected: float = Field(0.8, gt=0, lt=1, description="p(changed) of a supervoxel holding "
                                      "initially changed points (paper 0.8; released code 0.9).")
    p_changed_other: float = Field(0.5, gt=0, lt=1, description="p(changed) otherwise (paper 0.5).")
    min_changed_share: float = Field(
        0.0, ge=0, le=1, description="A supervoxel 'holds changed points' when more than this share of its "
        "points is initially changed (paper: any, i.e. 0).")
    potts_weight: float = Field(1.0, gt=0, description="lambda of the Potts term.")
    consistency_tolerance: float = Field(
        0.04, gt=0, description="tau (m): a point is carried onto the other scan by T when T moves it "
        "within tau of that scan's surface.")
    consistency_share: float = Field(
        0.5, gt=0, le=1, description="A supervoxel is consistent under T when at least this share of its "
        "points is carried onto the other scan by T and less than this share by the identity.")
    cp_lambda: float = Field(0.0009, gt=0, description="cutpursuit: d1 weight (released code 0.0009).")
    cp_kl_smoothing: float = Field(0.1, ge=0, description="cutpursuit: KL smoothing (released code 0.1).")


class ObjectsConfig(_Strict):
    """Step 4: fusion, connected components, change type, transforms (``pipeline/objects.py``)."""

    voxel_size: float = Field(0.1, gt=0, description="Connected-component voxel grid (m), paper: 0.1.")
    min_points: int = Field(50, ge=1, description="Components with fewer points are dropped.")
    overlap_link: float = Field(0.2, gt=0, le=1, description="A reference and a rescan component sharing "
                                "at least this share of the smaller one's voxels are one object.")
    min_extent: float = Field(0.1, ge=0, description="Components whose bounding box diagonal is "
                              "shorter than this (m) are dropped.")
    min_thickness: float = Field(0.03, ge=0, description="Objects thinner than this (m) along their "
                                 "flattest direction are flat patches (holes in one scan), dropped.")
    icp_distance: float = Field(0.05, gt=0, description="ICP max correspondence distance (m).")
    icp_iterations: int = Field(50, ge=1)
    moved_fitness: float = Field(
        0.6, gt=0, le=1, description="A two-sided object is 'moved' when a rigid transform carries at "
        "least this share of each side onto the other (fitted on the scans around it); else 'changed'.")
    absent_distance: float = Field(0.04, gt=0, description="A point with no point of the other scan within "
                                   "this (m) is absent there.")
    min_absent: float = Field(0.25, ge=0, le=1, description="Objects whose absent share is below this are "
                              "explained without change and dropped.")
    min_motion: float = Field(0.03, ge=0, description="A transform moving no point more than this (m) is no motion.")
    fit_on_scene: bool = Field(True, description="Fit and score a two-sided object's rigid motion against "
                               "all points of both scans around it, not only the changed ones.")
    merge_distance: float = Field(0.5, ge=0, description="With grow_moved: moved objects with one motion whose "
                                  "points lie this close (m) are parts of one object and merged.")
    grow_moved: bool = Field(True, description="Grow a moved object by the points of its extent that its motion "
                             "explains (after a small motion most of it is consistent with no motion too).")
    grow_min_area_box: bool = Field(
        True, description="With grow_moved: the growth box is turned to the smallest-area rectangle around the "
        "object's footprint, not to the footprint's principal axes: a near-square or irregular footprint's "
        "principal axes can lie far off its sides (a real chair: 44 deg, its box 1.05 instead of 0.66 m^2), "
        "and the larger box takes in what stands beside the object (real suite: mean IoU 0.910 -> 0.912, "
        "floor-coloured 0.902 -> 0.918). False = principal axes. Ours.")
    grow_hull_margin: float = Field(
        0.02, ge=0, description="With grow_moved: a move whose changed points were most of the object already "
        "(see grow_hull_gain) grows only by points within this distance (m) of the convex hull of its points (its "
        "two sides brought together), not by every point of its bounding box: the table top beside a chair turned "
        "in place lies in the chair's box, and the turn carries it onto itself. 0 = the box for every move. Ours.")
    grow_hull_gain: float = Field(
        1.6, ge=1, description="With grow_hull_margin: the hull applies when growing within the box enlarges the "
        "move by less than this factor (real turned-scene0006_02: 1.28; the two slabs of a synthetic small move "
        "grow to 2.0 times their points, and keep the box).")
    grow_link: float = Field(
        0.05, ge=0, description="With grow_moved: what growth adds must join the object's own points through "
        "points of the scan in the object's box (not the floor) no farther apart than this (m; at least twice "
        "their median spacing): a table top over a chair turned in place is carried onto itself by the turn, "
        "but does not touch the chair (real suite: precision 0.960 -> 0.967, mean IoU 0.898 -> 0.902). 0 = no "
        "such check. Ours.")
    grow_min_overlap: float = Field(
        0.0, ge=0, le=1, description="With grow_moved: only a move whose two places overlap grows (the plan-view "
        "boxes of its extent where it stood and where it stands share at least this part of the smaller one); "
        "a move clear of its old place has both places changed whole, and growth only takes in touching "
        "neighbours. 0 = every move grows (default: at 0.05 the real suite's precision is 0.96 instead of 0.95, but "
        "synthetic small moves lose 0.03 mean IoU where a move's extent is a thin slab). Ours.")
    pair_robust_extent: bool = Field(
        True, description="Pairing a removed with an added candidate compares their sizes by the diagonal of "
        "the box between the 2nd and 98th percentiles of each axis, not the whole bounding box: a few stray "
        "points of a neighbour that step 3 took along do not make the object look larger (real suite: a chair "
        "slid along a table, 2.06 / 1.44 m -> 1.65 / 1.26 m, paired and moved instead of removed + added). Ours.")
    moved_static_distance: float = Field(
        0.02, ge=0, description="A moved candidate's points that the other scan holds within this distance (m) "
        "at their own place leave it before growth: they are the surroundings or a touching neighbour that "
        "step 3's supervoxels took along and that the motion also happens to explain (a wall a table slid "
        "along). Growth takes back what of the object lies in its box. 0 = off (real suite with "
        "pair_robust_extent: precision 0.977 -> 0.980). Ours.")
    trim_seeds: bool = Field(
        True, description="With grow_moved: a moved object's points that no motion explains better "
        "(trim_moved's test, static_better) leave before growth, not only after it, so the box and hull "
        "that growth works in are the object's own (real suite: precision 0.980 -> 0.981). Ours.")
    observed_share: float = Field(
        0.5, ge=0, le=1, description="A removed (added) object is kept only when at least this share of its "
        "unchanged surroundings is in the rescan (reference) too: where the other scan merely ends (part of "
        "the room unscanned) it is unobserved, not gone. 0 turns the check off. Ours.")
    surround_radius: float = Field(0.15, gt=0, description="Radius (m) of an object's surroundings for "
                                   "observed_share.")
    floor_observed_share: float = Field(
        0.85, ge=0, le=1, description="A removed (added) object is kept only when at least this share of the "
        "floor within floor_radius of it (support points, at least floor_min_points of them; fewer: no "
        "check) is in the other scan too. Taking an object away leaves the floor around it; a hole in the "
        "other scan's coverage takes the floor with it (real suite, the one-sided objects the other checks let "
        "through: truly removed or added ones 0.85-1.00; of the 14 hole and unscanned pieces with floor "
        "near them, 8 under 0.85, at 0.40-0.81). 0 turns the check off. Ours.")
    floor_radius: float = Field(0.5, gt=0, description="Radius (m) around an object of the floor that "
                                "floor_observed_share looks at.")
    floor_min_points: int = Field(20, ge=1, description="Fewer floor points than this within floor_radius: "
                                  "floor_observed_share does not apply (an object on a desk or shelf).")
    max_continuation: float = Field(
        0.45, gt=0, le=1, description="A removed (added) object is dropped when more than this share of its "
        "contact with unchanged points is the same surface going on (same plane, orientation and colour): "
        "a piece a hole in the other scan cut out of a surface that is still there, not a whole object "
        "gone (real suite: true 0.00-0.44, hole pieces that pass observed_share 0.30-0.49). 1 turns the "
        "check off. Ours.")
    max_rest_height: float = Field(
        0.2, ge=0, description="A removed (added) object must stand on something: its lowest point at most "
        "this high (m) above the floor under it, or its lowest points on a level surface that the other scan "
        "holds too, up to 10 cm below them (a monitor on a desk). Furniture goes or comes whole, feet "
        "included; a piece a hole in the other scan cut out of a sofa's back or a table's top floats (real "
        "suite at fbec421, the one-sided objects the other checks let through: true ones -0.05-0.18 m above "
        "the floor, 10 of the 14 false ones 0.21-0.87 m). 0 turns the check off. Ours.")
    base_observed_share: float = Field(
        0.4, ge=0, le=1, description="A removed (added) object is kept only when the other scan shows what it "
        "stood on: in at least this share of its footprint's 10 cm cells a point from 10 cm below to 5 cm above "
        "the object's lowest point (the floor or the desk top, in view once it is gone or before it came); a gap "
        "in the other scan's coverage takes that surface with it (real suite, the one-sided objects the other "
        "checks let through: true ones 0.49-1.00, four false ones 0.10-0.33). 0 turns the check off. Ours.")
    min_revealed_cells: int = Field(
        2, ge=0, description="A removed object is kept only when the rescan shows something it hid: in at least "
        "this many of its footprint's 10 cm cells (all of them when it has fewer) a point near its base (10 cm "
        "below to 5 cm above its lowest point) that the reference does not hold within absent_distance (the floor "
        "or desk top it stood on, out of a capture's view under it). A hole in the rescan's coverage reveals "
        "nothing: what the rescan holds there the reference held too (real suite, the removed objects the other "
        "checks let through: true ones 4-124 cells, the five false ones, all hole pieces, 0). An object under "
        "which the reference holds its base already (in 95 % of the cells: a complete model, or points sampled "
        "from one, as in the synthetic suite) hid nothing and is not held to it; nor are added objects, whose "
        "rescan need not hide what the reference saw under them. 0 turns the check off. Ours.")
    max_support_share: float = Field(
        0.3, gt=0, le=1, description="A removed (added) object more than this share of which is support (the "
        "lowest surface, within 5 cm, of its 0.5 m cell: the floor) is dropped: floor revealed where something "
        "stood, or a gap in the floor (on real-quick: false ones 0.31-0.99, true ones 0.06-0.17). Ours.")
    drop_support: bool = Field(
        True, description="Points of the floor (within 5 cm of the local floor height, z up) leave every "
        "object: the floor an object stood on is not part of it, and a motion along the floor carries the "
        "floor onto the floor. Ours.")
    trim_one_sided: bool = Field(
        True, description="A removed (added) object keeps only its points that the rescan (reference) does "
        "not hold within absent_distance: what is still there (the wall behind, a neighbour's edge that step 3 "
        "took along) is not what is gone. Ours.")
    furniture_motions: bool = Field(
        True, description="A two-sided object is 'moved' only by a motion furniture makes (step 2's "
        "registration.furniture_motions, here for the fits of step 4): turned about the vertical by at most "
        "max_tilt_deg off it, lifted by at most max_lift. Real suite: an added chair was paired with a strip of "
        "a door by a 40 deg tilt at fitness 0.70, and the false moves on the real revisits tilted 10-179 deg. "
        "Ours.")
    max_tilt_deg: float = Field(10.0, ge=0, le=180, description="With furniture_motions: largest tilt (deg) of "
                                "the vertical.")
    max_lift: float = Field(0.2, ge=0, description="With furniture_motions: largest vertical shift (m) of the "
                            "object's centroid.")
    pair_rejected: bool = Field(
        True, description="A removed (added) object is fitted into the larger one-sided candidates of the other "
        "side that were no whole change (within pair_radius); when pair_share of it lands on one, it is moved "
        "and its other side is the part it lands on (a chair slid out from under a table: its old place is one "
        "component with the table's flagged edge). Ours.")
    pair_radius: float = Field(2.0, gt=0, description="With pair_rejected: largest distance (m) between the "
                               "object's and the candidate's centroids.")
    pair_share: float = Field(0.8, gt=0, le=1, description="With pair_rejected: share of the object that must "
                              "land within icp_distance of the candidate.")
    trim_moved: float = Field(
        0.02, ge=0, description="A moved object's point that its motion carries farther than this (m) from "
        "the other scan, while the other scan holds a point at its own place nearer than trim_moved_ratio of "
        "that distance, leaves the object: the no-motion explanation is clearly the better one (a static "
        "neighbour's edge, a strip of wall that step 3 and the growth took along). Real suite, points of our "
        "moved objects at fcbbddb: true points carried within 1.4 cm (median) / 2.9 cm (95th "
        "percentile) by their motion, extra points 3.5 cm / 7.0 cm; at 2 cm and 0.7 the trim drops 1.1 % of "
        "the true points and 70 % of the extra ones. 0 turns it off. Ours.")
    trim_moved_ratio: float = Field(0.7, gt=0, le=1, description="See trim_moved.")
    held_distance: float = Field(
        0.02, ge=0, description="A moved object's point that the other scan holds within this distance (m) at "
        "its own place, by a point that is not the object's own other side, leaves it (the last trim, after "
        "growth): something that stayed is there, the neighbour the object touches (a table over a chair, "
        "the cabinet beside it), whose edge step 3's supervoxels and the growth took along. The object's own "
        "other side does not count: a chair turned in place still stands where it stood. Real suite: "
        "precision 0.983 -> 0.988, mean IoU 0.912 -> 0.914; at 3 cm 0.991 and 0.909. 0 = off. Ours.")
    held_far_distance: float = Field(
        0.04, ge=0, description="With held_distance: a moved object's point that the other scan holds at its "
        "own place, by something that is not the object, farther than held_distance but within this (m), "
        "leaves it too when the object's motion carries it no nearer to the other scan: the neighbour explains "
        "it as well as the move does, and the neighbour stayed (the chair's own edge beside the table is carried "
        "onto the chair's turned surface, nearer). Real suite: mean IoU 0.9151 -> 0.9165, precision 0.9923 -> "
        "0.9943 (turned-scene0006_02 0.89 -> 0.93). 0 = off. Ours.")
    held_max_share: float = Field(
        0.25, gt=0, le=1, description="With held_distance: when more than this share of an object side would "
        "leave, nothing leaves that side. What holds that much of it is the object's own body where it did "
        "not change (a small move: its old and new places overlap, and what overlaps is unchanged, so not "
        "part of the object's other side), not a neighbour's edge (real suite: at most 0.16 of a side; "
        "synthetic small-moves-201: 0.60, mean IoU 0.61 -> 0.58 without this cap). Ours.")
    isolated_distance: float = Field(
        0.1, ge=0, description="The last trim of every object: a point with no other point of the same object "
        "side within this distance (m) leaves it. Real objects are surfaces sampled every 2-4 cm; a point 10 cm "
        "or more from all the rest is a speck step 3 took along (a neighbour's edge, a point of the wall "
        "behind), and each costs a whole voxel of precision. Real suite (with held_distance): precision "
        "0.988 -> 0.991, mean IoU 0.914 -> 0.915. 0 = off. Ours.")
    side_min_share: float = Field(
        0.15, ge=0, le=1, description="A side with less than this share of the object's points counts as absent.")


class PipelineConfig(_Strict):
    """All stages. ``PipelineConfig.model_validate(dict)`` refuses unknown keys."""

    input: InputConfig = InputConfig()
    alignment: AlignmentConfig = AlignmentConfig()
    views: ViewsConfig = ViewsConfig()
    detection: DetectionConfig = DetectionConfig()
    supervoxels: SupervoxelConfig = SupervoxelConfig()
    descriptor: DescriptorConfig = DescriptorConfig()
    registration: RegistrationConfig = RegistrationConfig()
    optimization: OptimizationConfig = OptimizationConfig()
    objects: ObjectsConfig = ObjectsConfig()

    @classmethod
    def from_file(cls, path: str | Path) -> "PipelineConfig":
        """Read a JSON config file (any subset of the keys of :func:`default_config_dict`)."""
        with open(path, encoding="utf-8") as fh:
            return cls.model_validate(json.load(fh))


def default_config_dict() -> dict:
    """The defaults of every stage as a JSON-ready dict (what ``ocm config`` prints)."""
    return PipelineConfig().model_dump(mode="json")
