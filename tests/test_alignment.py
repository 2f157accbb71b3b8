"""The alignment stage (``pipeline/alignment.py``): scans that agree keep the identity,
residual misalignment is refined away, unaligned real revisits are aligned on their static
part, other units and scans of other rooms are refused with their codes, up is estimated.

Tests on real scans read ``../shared/data`` (not part of the repository) and skip, naming
the missing path, when it is absent.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.alignment import (align_scans, estimate_up, max_motion, rotation_angle_deg, rotation_onto,
                                up_from_poses)
from pipeline.evaluation.alignbench import structure_agreement
from pipeline.config import AlignmentConfig, PipelineConfig
from pipeline.errors import InputError
from pipeline.io import scan_from_arrays, transform_points, write_points_ply
from pipeline.evaluation.synth import SynthConfig, make_pair

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SCANNET = SHARED / "data" / "scannet_votenet_instances"
STRUCTURE = (1, 2, 22)     # NYU40 wall, floor, ceiling


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"needs {path} (shared data is not part of the repository)")
    return path


def _rigid(yaw_deg: float, t, tilt_deg: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    r = Rotation.from_euler("z", yaw_deg, degrees=True)
    if tilt_deg:
        r = Rotation.from_euler("x", tilt_deg, degrees=True) * r
    m[:3, :3] = r.as_matrix()
    m[:3, 3] = t
    return m


def _error(found: np.ndarray, true: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """(largest displacement m over the points' box, rotation deg) between two rescan->reference maps."""
    d = found @ np.linalg.inv(true)
    return max_motion(d, points), rotation_angle_deg(d)


@pytest.fixture(scope="module")
def synth_scans():
    pair = make_pair(1, SynthConfig(point_cloud=True))
    r, s = pair.reference, pair.rescan
    return scan_from_arrays(r.points, r.colors, None), scan_from_arrays(s.points, s.colors, None)


def _real(scene: str):
    v = np.load(_need(SCANNET / f"{scene}_vert.npy")).astype(np.float64)
    sem = np.load(_need(SCANNET / f"{scene}_sem_label.npy"))
    ins = np.load(_need(SCANNET / f"{scene}_ins_label.npy"))
    return v[:, :3], v[:, 3:] / 255.0, sem, ins


# ----------------------------------------------------------------------------------------------
# synthetic: already aligned, residual misalignment, units


def test_scans_that_agree_keep_the_identity(synth_scans):
    ref, res = synth_scans
    al = align_scans(ref.points, res.points, AlignmentConfig(), ref.spacing, res.spacing)
    assert al.method == "identity"
    assert np.array_equal(al.matrix, np.eye(4))
    assert al.overlap > 0.8 and al.confidence == 1.0
    assert al.search_seconds is None          # no global search was needed


def test_residual_misalignment_is_refined_and_off_keeps_it(synth_scans):
    ref, res = synth_scans
    true = _rigid(0.8, [0.015, -0.01, 0.005], tilt_deg=0.4)          # rescan -> reference
    moved = transform_points(np.linalg.inv(true), res.points)
    al = align_scans(ref.points, moved, AlignmentConfig(mode="refine"))
    assert al.method == "icp"
    t_err, r_err = _error(al.matrix, true, ref.points)
    assert t_err < 0.005 and r_err < 0.1, (t_err, r_err)
    before, _ = _error(np.eye(4), true, ref.points)
    assert before > 0.05
    off = align_scans(ref.points, moved, AlignmentConfig(mode="off"))
    assert off.method == "off" and np.array_equal(off.matrix, np.eye(4))


def test_turned_synthetic_pair_is_found_by_auto(synth_scans):
    ref, res = synth_scans
    true = _rigid(-123.0, [2.1, -0.7, 0.3], tilt_deg=1.5)
    moved = transform_points(np.linalg.inv(true), res.points)
    al = align_scans(ref.points, moved, AlignmentConfig())
    assert al.method != "icp"
    assert 0 < al.search_seconds <= al.seconds
    t_err, r_err = _error(al.matrix, true, ref.points)
    assert t_err < 0.05 and r_err < 2.0, (t_err, r_err)
    with pytest.raises(InputError) as exc:   # refine alone cannot get there, and says so
        align_scans(ref.points, moved, AlignmentConfig(mode="refine"))
    assert exc.value.code == "alignment_failed"


def _y_up(yaw_deg: float, t) -> np.ndarray:
    """4x4 taking a z-up frame to a +y-up one (ARKit), turned by ``yaw_deg`` about the new up."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix() @ rotation_onto(
        np.array([0, 0, 1.0]), np.array([0, 1.0, 0]))
    m[:3, 3] = t
    return m


def test_y_up_rescan_is_aligned_to_a_z_up_reference(synth_scans):
    ref, res = synth_scans
    to_file = _y_up(33.0, [0.4, 1.2, -0.7])              # the rescan as a +y-up device stores it
    moved = transform_points(to_file, res.points)
    al = align_scans(ref.points, moved, AlignmentConfig())
    assert al.up_rescan.to_dict()["axis"] == "+y" and al.up_reference.to_dict()["axis"] == "+z"
    t_err, r_err = _error(al.matrix, np.linalg.inv(to_file), ref.points)
    assert t_err < 0.02 and r_err < 0.5, (t_err, r_err)


@pytest.mark.shared_data
def test_y_up_real_revisit_is_aligned():
    a, _, sem_a, _ = _real("scene0003_00")
    b, _, sem_b, _ = _real("scene0003_01")
    moved = transform_points(_y_up(-71.0, [1.0, 0.3, 2.0]), b)
    al = align_scans(a, moved, AlignmentConfig())
    rms, walls = structure_agreement(a, sem_a, moved, sem_b, al.matrix)
    assert rms < 0.03 and walls > 0.8, (rms, walls)


@pytest.mark.parametrize("factor", [100, 10])
def test_rescan_in_other_units_is_refused_naming_the_factor(synth_scans, factor):
    ref, res = synth_scans
    big = scan_from_arrays(res.points * factor, res.colors, None)
    with pytest.raises(InputError) as exc:
        align_scans(ref.points, big.points, AlignmentConfig(), ref.spacing, big.spacing)
    assert exc.value.code == "units_mismatch"
    assert f"factor {factor}" in str(exc.value)


def test_centimetre_mesh_rescan_is_refused():
    """A mesh's working points are sampled at the configured spacing in any units: the check
    uses its triangle edges."""
    from pipeline import detect_changes
    pair = make_pair(0, SynthConfig())
    r, s = pair.reference, pair.rescan
    ref = scan_from_arrays(r.points, r.colors, r.triangles)
    res_cm = scan_from_arrays(s.points * 100.0, s.colors, s.triangles)
    assert res_cm.spacing == ref.spacing          # the sample spacing says nothing about units
    with pytest.raises(InputError) as exc:
        detect_changes(ref, res_cm)
    assert exc.value.code == "units_mismatch" and "factor 100" in str(exc.value)


def test_partial_rescan_is_not_a_units_mismatch(synth_scans):
    ref, res = synth_scans
    x = res.points[:, 0]
    part = res.points[x < np.percentile(x, 35)]           # a third of the room, same units
    al = align_scans(ref.points, part, AlignmentConfig(), ref.spacing, res.spacing)
    assert al.method == "identity"


def test_millimetre_rescan_file_is_refused_by_the_pipeline(synth_scans, tmp_path):
    from pipeline import detect_changes
    ref, res = synth_scans
    write_points_ply(tmp_path / "ref.ply", ref.points, ref.colors)
    write_points_ply(tmp_path / "res_mm.ply", res.points * 1000.0, res.colors)
    with pytest.raises(InputError) as exc:
        detect_changes(tmp_path / "ref.ply", tmp_path / "res_mm.ply")
    assert exc.value.code == "units_mismatch" and "factor 1000" in str(exc.value)


def test_cli_refuses_a_centimetre_rescan_with_exit_2_and_one_line(synth_scans, tmp_path):
    ref, res = synth_scans
    write_points_ply(tmp_path / "ref.ply", ref.points, ref.colors)
    write_points_ply(tmp_path / "res_cm.ply", res.points * 100.0, res.colors)
    env = {k: v for k, v in os.environ.items() if k != "OCM_TRACEBACK"}
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "detect", tmp_path / "ref.ply",
                        tmp_path / "res_cm.ply", "--out", tmp_path / "out", "--quiet"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "factor 100" in lines[0], p.stderr


@pytest.mark.slow
def test_cli_warns_when_off_leaves_unaligned_scans(synth_scans, tmp_path):
    ref, res = synth_scans
    write_points_ply(tmp_path / "ref.ply", ref.points, ref.colors)
    write_points_ply(tmp_path / "res.ply", transform_points(_rigid(90.0, [1.0, 2.0, 0.0]), res.points), res.colors)
    env = {k: v for k, v in os.environ.items() if k != "OCM_TRACEBACK"}
    args = [sys.executable, "-m", "pipeline.cli", "detect", tmp_path / "ref.ply", tmp_path / "res.ply",
            "--method", "c2c", "--quiet"]
    off = subprocess.run([*args, "--align", "off", "--out", tmp_path / "off"], capture_output=True, text=True,
                         env=env, timeout=300)
    assert off.returncode == 0 and "may not be aligned" in off.stderr, off.stderr
    auto = subprocess.run([*args, "--out", tmp_path / "auto"], capture_output=True, text=True, env=env, timeout=300)
    assert auto.returncode == 0 and "warning" not in auto.stderr, auto.stderr


def test_config_takes_the_mode_and_refuses_others():
    assert PipelineConfig().alignment.mode == "auto"
    assert PipelineConfig.model_validate({"alignment": {"mode": "refine"}}).alignment.mode == "refine"
    with pytest.raises(Exception):
        PipelineConfig.model_validate({"alignment": {"mode": "always"}})


# ----------------------------------------------------------------------------------------------
# up


def test_up_of_a_synthetic_room_turned_y_up(synth_scans):
    ref, _ = synth_scans
    r = rotation_onto(np.array([0, 0, 1.0]), np.array([0, 1.0, 0]))
    up = estimate_up(ref.points @ r.T)
    assert up.method == "floor"
    assert np.degrees(np.arccos(np.clip(up.vector @ [0, 1.0, 0], -1, 1))) < 1.0
    assert up.to_dict()["axis"] == "+y"


def test_floor_plane_ransac_finds_the_plane_and_is_reproducible():
    # the up estimate's floor plane: 60 % of the points on a plane tilted 8 deg, 5 mm noise, the rest
    # clutter above it; Open3D's segment_plane it replaces is not reproducible on threads
    from pipeline.alignment import plane_ransac
    rng = np.random.default_rng(3)
    n_true = Rotation.from_euler("x", 8, degrees=True).apply([0.0, 0.0, 1.0])
    a = np.cross(n_true, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n_true, a)
    uv = rng.uniform(-2, 2, (3000, 2))
    floor = uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, 0.005, (3000, 1)) * n_true
    clutter = rng.uniform([-2, -2, 0.1], [2, 2, 1.5], (2000, 3))
    pts = np.vstack([floor, clutter])
    n, inliers = plane_ransac(pts, 0.02, 300, np.random.default_rng(0))
    assert np.degrees(np.arccos(min(1.0, abs(n @ n_true)))) < 0.3
    assert 2900 <= inliers <= 3100
    again, count = plane_ransac(pts, 0.02, 300, np.random.default_rng(0))
    np.testing.assert_array_equal(n, again)
    assert count == inliers


def test_up_from_poses_of_upright_cameras():
    from pipeline.views import look_at
    rng = np.random.default_rng(0)
    tilt = rotation_onto(np.array([0, 0, 1.0]), np.array([0.1, -0.2, 1.0]))
    poses = []
    for _ in range(20):
        eye = rng.uniform(-2, 2, 3)
        c2w = look_at(eye, eye + np.r_[rng.normal(size=2), -0.5])   # upright cameras, z up
        m = np.eye(4)
        m[:3, :3] = tilt
        poses.append(m @ c2w)
    up = up_from_poses(poses)
    want = tilt @ [0, 0, 1.0]
    assert np.degrees(np.arccos(np.clip(up.vector @ want, -1, 1))) < 0.5


@pytest.mark.shared_data
@pytest.mark.parametrize("scene", ["scene0000_00", "scene0005_01", "scene0009_02"])
def test_up_of_real_scans_y_up_and_tilted(scene):
    pts, _, sem, _ = _real(scene)
    floor = pts[sem == 2] - pts[sem == 2].mean(axis=0)
    _, vec = np.linalg.eigh(floor.T @ floor)
    true = vec[:, 0] * np.sign(vec[2, 0])      # the labelled floor's normal (least squares), upwards
    for rot in (rotation_onto(np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),          # +y up (ARKit)
                Rotation.from_euler("xyz", [70, -20, 35], degrees=True).as_matrix()):
        up = estimate_up(pts @ rot.T)
        err = np.degrees(np.arccos(np.clip(up.vector @ (rot @ true), -1, 1)))
        assert err < 3.0, (scene, err)


# ----------------------------------------------------------------------------------------------
# real revisits


@pytest.mark.shared_data
def test_unaligned_real_revisit_is_aligned():
    # scene0003_00 and _01 are two real visits of one room, turned by about 90 degrees
    a, _, sem_a, _ = _real("scene0003_00")
    b, _, sem_b, _ = _real("scene0003_01")
    rms0, walls0 = structure_agreement(a, sem_a, b, sem_b, np.eye(4))
    assert walls0 < 0.4     # unaligned
    al = align_scans(a, b, AlignmentConfig())
    assert al.method != "identity"
    rms, walls = structure_agreement(a, sem_a, b, sem_b, al.matrix)
    assert rms < 0.03 and walls > 0.8, (rms, walls)
    assert al.overlap > 0.8 and al.confidence > 0.5, (al.overlap, al.confidence)


@pytest.mark.shared_data
def test_half_room_change_still_aligns_on_the_static_part():
    pts, _, sem, ins = _real("scene0009_00")
    rng = np.random.default_rng(3)
    # the rescan: another sampling of the surface (the other half of the points), 4 mm noise
    take = rng.random(len(pts)) < 0.5
    ref_pts, res_pts = pts[take], pts[~take] + rng.normal(0, 0.004, ((~take).sum(), 3))
    res_sem, res_ins = sem[~take], ins[~take]
    # every piece of furniture in one half of the room moved by 0.6 m and turned, or removed
    furniture = ~np.isin(res_sem, STRUCTURE) & (res_ins > 0)
    half = res_pts[:, 1] > np.median(res_pts[:, 1])
    drop = np.zeros(len(res_pts), dtype=bool)
    changed = 0
    for k in np.unique(res_ins[furniture & half]):
        obj = (res_ins == k) & furniture
        if k % 3 == 0:
            drop |= obj
        else:
            c = res_pts[obj].mean(axis=0)
            m = _rigid(40.0 * (1 if k % 2 else -1), [0, 0, 0])
            res_pts[obj] = (res_pts[obj] - c) @ m[:3, :3].T + c + [0.6, -0.3, 0]
        changed += int(obj.sum())
    res_pts, res_sem = res_pts[~drop], res_sem[~drop]
    assert changed > 0.15 * len(res_pts)   # a large change, not a token one
    true = _rigid(137.0, [1.8, -2.4, 0.2], tilt_deg=1.0)
    moved = transform_points(np.linalg.inv(true), res_pts)
    al = align_scans(ref_pts, moved, AlignmentConfig())
    t_err, r_err = _error(al.matrix, true, ref_pts)
    assert t_err < 0.03 and r_err < 0.5, (t_err, r_err)


@pytest.mark.shared_data
def test_rescan_whose_floor_estimate_picks_a_wall_is_still_aligned():
    """scene0006_02 moved by this offset (the 24th of ``ocm bench --suite align``'s seeded offsets):
    its own up estimate is a wall, 90 deg off; the search also tries the reference's up (scans of
    gravity-aware devices share it). Before, only FPFH + RANSAC found it, in 3.4-4.4 s."""
    a, _, sem_a, _ = _real("scene0006_01")
    b, _, sem_b, _ = _real("scene0006_02")
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec([0.021726, 0.038959, -2.755489]).as_matrix()
    off[:3, 3] = [-0.495632, 1.44451, 0.365506]
    moved = transform_points(np.linalg.inv(off), b)
    stored = align_scans(a, b, AlignmentConfig())
    al = align_scans(a, moved, AlignmentConfig())
    assert al.method == "structure+icp", al.candidates
    t_err, r_err = _error(al.matrix, stored.matrix @ off, b)
    assert t_err < 0.05 and r_err < 2.0, (t_err, r_err)
    rms, walls = structure_agreement(a, sem_a, moved, sem_b, al.matrix)
    assert rms < 0.03 and walls > 0.5, (rms, walls)


def test_fpfh_fallback_runs_only_when_the_structure_search_is_unclear():
    from pipeline.alignment import _needs_fallback
    cfg = AlignmentConfig()
    pts = np.random.default_rng(0).uniform(-3, 3, (500, 3))
    here, there, far = np.eye(4), _rigid(0.0, [0.05, 0, 0]), _rigid(90.0, [1.0, 0, 0])
    assert not _needs_fallback([("s", here, 0.7), ("s", far, 0.65)], pts, cfg)        # agrees
    assert not _needs_fallback([("s", here, 0.47), ("s", far, 0.17)], pts, cfg)       # one clear pose
    assert not _needs_fallback([("s", here, 0.47), ("s", there, 0.46), ("s", far, 0.2)], pts, cfg)  # a copy
    assert _needs_fallback([("s", here, 0.47), ("s", far, 0.40)], pts, cfg)           # two close poses
    assert _needs_fallback([("s", here, 0.30), ("s", far, 0.10)], pts, cfg)           # too little overlap
    assert _needs_fallback([], pts, cfg)


def test_pca_normals_match_open3d_on_a_scan(synth_scans):
    from pipeline.alignment import pca_normals, voxel_cloud
    ref, _ = synth_scans
    pcd = voxel_cloud(ref.points, 0.05, 40000, 0.12)
    pts, want = np.asarray(pcd.points), np.asarray(pcd.normals)
    pick = np.random.default_rng(0).choice(len(pts), 2000, replace=False)
    got = pca_normals(cKDTree(pts), pts, pts[pick], 0.12)
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0)
    agree = np.abs(np.einsum("ij,ij->i", got, want[pick]))
    assert np.median(agree) > 0.999 and (agree > 0.95).mean() > 0.97, (np.median(agree), (agree > 0.95).mean())


def test_einsum_products_match_matmul():
    from pipeline.alignment import _mm
    rng = np.random.default_rng(1)
    a, b, v = rng.normal(size=(50, 3)), rng.normal(size=(3, 7)), rng.normal(size=3)
    assert np.allclose(_mm(a, b), a @ b) and np.allclose(_mm(a, v), a @ v)


@pytest.mark.shared_data
def test_real_revisit_structure_is_near_its_best_rigid_fit():
    """scene0000_00/02: the best rigid fit of the labelled structure itself has 2.92 cm RMS; the
    polish (fine ICP with a kernel as wide as the coarse distance) brings ours from 3.08-3.12 to
    2.97 cm."""
    from pipeline.evaluation.alignbench import _reference_structure, _structure_residuals, best_structure_fit
    a, _, sem_a, _ = _real("scene0000_00")
    b, _, sem_b, _ = _real("scene0000_02")
    al = align_scans(a, b, AlignmentConfig())
    ref_struct, res_struct = _reference_structure(a, sem_a), b[np.isin(sem_b, STRUCTURE)]
    ours = np.sqrt(np.mean(_structure_residuals(ref_struct, res_struct, al.matrix)[0] ** 2))
    best = np.sqrt(np.mean(_structure_residuals(ref_struct, res_struct,
                                                best_structure_fit(ref_struct, res_struct, al.matrix))[0] ** 2))
    assert best <= ours + 1e-4           # the fit minimises the very figure
    assert ours < best + 0.0012, (ours, best)


@pytest.mark.shared_data
def test_polish_on_the_dominant_planes_brings_a_real_revisit_under_3_cm():
    """scene0006_00/01: polished on every ICP point ours had 3.12 cm structure RMS, 0.24 cm above the
    best rigid fit of the labelled structure (2.88 cm); polished only on the points whose normals lie
    near the reference's three dominant normal directions (floor, two wall directions) it is under
    3 cm and within 0.1 cm of that fit (2.93 cm measured)."""
    from pipeline.evaluation.alignbench import _reference_structure, _structure_residuals, best_structure_fit
    a, _, sem_a, _ = _real("scene0006_00")
    b, _, sem_b, _ = _real("scene0006_01")
    ref_struct, res_struct = _reference_structure(a, sem_a), b[np.isin(sem_b, STRUCTURE)]

    def rms(m):
        return float(np.sqrt(np.mean(_structure_residuals(ref_struct, res_struct, m)[0] ** 2)))
    al = align_scans(a, b, AlignmentConfig(polish_axes=3))    # off by default: the real suite's detection
    every = align_scans(a, b, AlignmentConfig(polish_axes=0))
    best = rms(best_structure_fit(ref_struct, res_struct, al.matrix))
    assert rms(al.matrix) <= 0.030 and rms(al.matrix) < best + 0.001, (rms(al.matrix), best)
    assert rms(al.matrix) < rms(every.matrix) - 0.001, (rms(al.matrix), rms(every.matrix))


def test_polish_source_keeps_the_points_on_the_dominant_planes(synth_scans):
    """The polish's points: normals within polish_axes_deg of one of the given axes; every ICP point
    when the setting is off or too few points qualify."""
    from pipeline.alignment import _polish_source, pca_normals, voxel_cloud
    pts = synth_scans[1].points
    res = voxel_cloud(pts, 0.05, 40000, 0.12, normals=False)
    xyz = np.asarray(res.points)
    pick = np.arange(0, len(xyz), 2)
    nrm = pca_normals(cKDTree(xyz), xyz, xyz[pick], 0.12)
    fallback = res.select_by_index(list(range(10)))
    axes = [np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])]
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    for m in (np.eye(4), turn):      # the normals are compared after m turns them
        got = np.asarray(_polish_source(res, pick, nrm, axes, m, AlignmentConfig(polish_axes=3), fallback).points)
        sel = cKDTree(got).query(xyz[pick])[0] == 0       # the probe points it kept
        turned = nrm[sel] @ m[:3, :3].T
        assert 100 < sel.sum() < len(pick) and len(got) == sel.sum()
        assert (np.abs(turned @ np.array(axes).T).max(axis=1) > np.cos(np.radians(12.0)) - 1e-9).all()
    assert _polish_source(res, pick, nrm, axes, np.eye(4), AlignmentConfig(polish_axes=0), fallback) is fallback
    assert _polish_source(res, pick, nrm, axes, np.eye(4), AlignmentConfig(polish_axes=3, polish_min_share=1.0),
                          fallback) is fallback


@pytest.mark.shared_data
def test_scans_of_different_rooms_are_refused():
    a, _, _, _ = _real("scene0002_00")
    b, _, _, _ = _real("scene0007_00")
    with pytest.raises(InputError) as exc:
        align_scans(a, b, AlignmentConfig())
    assert exc.value.code == "alignment_failed"
    assert "overlap" in str(exc.value)


# ----------------------------------------------------------------------------------------------
# the pipeline


@pytest.mark.slow
def test_pipeline_aligns_a_turned_rescan_and_reports_it(tmp_path):
    """A synthetic pair whose rescan is turned and shifted, no rescan-to-reference: the pipeline
    works on the rescan as if it had been given aligned (the c2c method, which needs no
    rendering, finds the same objects), and result.json says what was applied."""
    from pipeline import detect_changes
    from pipeline.io import load_scan
    from pipeline.pipeline import transform_scan
    from pipeline.evaluation.synth import write_pair
    write_pair(make_pair(0, SynthConfig()), tmp_path / "pair")
    d = tmp_path / "pair"
    ref, res = load_scan(d / "reference.ply"), load_scan(d / "rescan.ply")
    true = _rigid(90.0, [1.5, 2.0, 0.0])
    aligned = detect_changes(ref, res, poses=d / "poses.json", method="c2c")
    assert aligned.inputs["alignment"]["method"] == "identity"
    turned = detect_changes(ref, transform_scan(res, np.linalg.inv(true)), poses=d / "poses.json", method="c2c")
    info = turned.to_dict()["inputs"]
    assert info["alignment"]["mode"] == "auto" and info["alignment"]["method"] != "identity"
    t_err, r_err = _error(np.array(info["alignment"]["matrix"]), true, turned.reference_points)
    assert t_err < 0.02 and r_err < 0.5
    assert np.abs(turned.rescan_points - aligned.rescan_points).max() < 0.01
    assert info["up"]["axis"] == "+z"
    assert "alignment" in turned.timings_s
    assert turned.summary() == aligned.summary() and aligned.summary()["objects"] > 0


# ----------------------------------------------------------------------------------------------
# the benchmark (ocm bench --suite align)


def test_bench_offsets_stay_within_their_bounds():
    from pipeline.evaluation.alignbench import random_offset, residual_offset
    rng = np.random.default_rng(0)
    yaws, tilts = [], []
    for _ in range(200):
        m = random_offset(rng)
        assert np.linalg.norm(m[:3, 3]) <= 3.0 + 1e-9
        tilts.append(np.degrees(np.arccos(np.clip(m[2, 2], -1, 1))))
        yaws.append(np.degrees(np.arctan2(m[1, 0], m[0, 0])) % 360)
        r = residual_offset(rng)
        assert 0.005 - 1e-9 <= np.linalg.norm(r[:3, 3]) <= 0.02 + 1e-9
        assert 0.2 - 1e-6 <= rotation_angle_deg(r) <= 1.0 + 1e-6
    assert max(tilts) <= 2.0 + 1e-6 and max(tilts) > 1.5
    assert np.histogram(yaws, bins=4, range=(0, 360))[0].min() > 30     # any yaw


def test_bench_summary_counts_successes_and_refusals():
    from pipeline.evaluation.alignbench import format_align, summary
    trials = {"offset-real": [{"ok": True, "t_err": 0.01, "r_err": 0.1, "seconds": 1.0},
                              {"ok": False, "t_err": 0.5, "r_err": 90.0, "seconds": 3.0},
                              {"ok": False, "error": "alignment_failed", "seconds": 2.0}]}
    rows = summary(trials)
    assert rows[0]["success"] == pytest.approx(1 / 3) and rows[0]["refused"] == 1
    assert rows[0]["max_s"] == 3.0 and rows[0]["median_t_err_m"] == pytest.approx(0.255)
    assert "offset-real" in format_align({"rows": rows, "trials": trials})


@pytest.mark.shared_data
def test_bench_lists_every_pair_of_scans_of_one_room():
    from pipeline.evaluation.alignbench import revisit_pairs
    pairs = revisit_pairs(_need(SHARED / "data"))
    assert ("scene0000_00", "scene0000_02") in pairs and ("scene0003_01", "scene0003_02") in pairs
    assert all(a[:9] == b[:9] and a < b for a, b in pairs)
    assert len(pairs) == 15       # rooms scanned 3, 2, 2, 3, 2, 3, 3 times
