"""Tests of pipeline/views.py parsing: poses JSON variants, malformed poses, 3RScan folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.views import _OPENGL_TO_OPENCV, load_poses, look_at, parse_poses

INTR = {"width": 640, "height": 480, "fx": 525.0, "fy": 520.0, "cx": 319.5, "cy": 239.5}


def _pose(i: int = 0) -> np.ndarray:
    return look_at(np.array([1.0 + i, 2.0, 1.5]), np.array([0.0, 0.0, 0.5 * i]))


def _bad(obj, match=None):
    with pytest.raises(InputError) as e:
        parse_poses(obj)
    assert e.value.code == "bad_poses"
    if match:
        assert match in str(e.value)
    return e.value


def test_top_level_intrinsics_opencv():
    frames = [{"camera_to_world": _pose(i).tolist()} for i in range(3)]
    cams = parse_poses({"intrinsics": INTR, "convention": "opencv", "frames": frames})
    assert len(cams) == 3
    for i, c in enumerate(cams):
        assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (640, 480, 525.0, 520.0, 319.5, 239.5)
        assert isinstance(c.width, int) and isinstance(c.height, int)
        assert np.allclose(c.camera_to_world, _pose(i))
        assert np.allclose(c.K, [[525, 0, 319.5], [0, 520, 239.5], [0, 0, 1]])


def test_default_convention_is_opencv():
    cams = parse_poses({"intrinsics": INTR, "frames": [{"camera_to_world": _pose().tolist()}]})
    assert np.allclose(cams[0].camera_to_world, _pose())


def test_per_frame_intrinsics_override_top_level():
    other = dict(INTR, width=320, height=240, fx=262.5, fy=262.5, cx=159.5, cy=119.5)
    obj = {"intrinsics": INTR, "frames": [{"camera_to_world": _pose(0).tolist()},
                                          {"camera_to_world": _pose(1).tolist(), "intrinsics": other}]}
    a, b = parse_poses(obj)
    assert (a.width, a.fx) == (640, 525.0)
    assert (b.width, b.height, b.fx, b.cx) == (320, 240, 262.5, 159.5)
    # per-frame intrinsics only, no top level
    (c,) = parse_poses({"frames": [{"camera_to_world": _pose().tolist(), "intrinsics": other}]})
    assert c.width == 320


def test_opengl_convention_flips_y_and_z():
    gl = _pose(2) @ _OPENGL_TO_OPENCV            # the same camera written in OpenGL axes
    (c,) = parse_poses({"intrinsics": INTR, "convention": "opengl", "frames": [{"camera_to_world": gl.tolist()}]})
    assert np.allclose(c.camera_to_world, _pose(2))
    # OpenGL camera looks along its -z: the OpenCV forward axis is minus the OpenGL z column
    assert np.allclose(c.camera_to_world[:3, 2], -gl[:3, 2])
    assert np.allclose(c.camera_to_world[:3, 1], -gl[:3, 1])
    assert np.allclose(c.camera_to_world[:3, 0], gl[:3, 0])
    assert np.allclose(c.center, gl[:3, 3])


def test_load_poses_from_json_file(tmp_path):
    p = tmp_path / "poses.json"
    p.write_text(json.dumps({"intrinsics": INTR, "frames": [{"camera_to_world": _pose().tolist()}]}))
    (c,) = load_poses(p)
    assert np.allclose(c.camera_to_world, _pose())


@pytest.mark.parametrize("obj, match", [
    ([], "frames"),                                                        # not an object
    ({"intrinsics": INTR}, "frames"),                                      # frames missing
    ({"intrinsics": INTR, "frames": {}}, "frames"),                        # frames not a list
    ({"intrinsics": INTR, "frames": []}, "empty"),                         # no frames
    ({"intrinsics": INTR, "frames": [{}]}, "camera_to_world"),             # frame without pose
    ({"intrinsics": INTR, "frames": [[1, 2]]}, "camera_to_world"),         # frame not an object
    ({"frames": [{"camera_to_world": np.eye(4).tolist()}]}, "no intrinsics"),
    ({"intrinsics": INTR, "convention": "directx", "frames": [{"camera_to_world": np.eye(4).tolist()}]},
     "convention"),
])
def test_malformed_structure(obj, match):
    _bad(obj, match)


@pytest.mark.parametrize("matrix", [
    np.eye(3).tolist(),                                                    # 3x3
    np.eye(4)[:3].tolist(),                                                # 3x4
    list(range(16)),                                                       # flat
    [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]],                 # ragged
    "identity",                                                            # text
])
def test_pose_not_4x4(matrix):
    _bad({"intrinsics": INTR, "frames": [{"camera_to_world": matrix}]}, "camera_to_world")


def test_pose_non_finite():
    m = np.eye(4)
    m[0, 3] = np.nan
    _bad({"intrinsics": INTR, "frames": [{"camera_to_world": m.tolist()}]}, "non-finite")
    m[0, 3] = np.inf
    _bad({"intrinsics": INTR, "frames": [{"camera_to_world": m.tolist()}]}, "non-finite")


@pytest.mark.parametrize("rot", [np.diag([2.0, 1.0, 1.0]),             # scaled
                                 np.diag([1.0, 1.0, -1.0]),            # reflection (det -1)
                                 np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1.0]])])   # sheared
def test_pose_rotation_not_orthonormal(rot):
    m = np.eye(4)
    m[:3, :3] = rot
    _bad({"intrinsics": INTR, "frames": [{"camera_to_world": m.tolist()}]}, "orthonormal")


def test_the_bad_frame_is_named():
    m = np.eye(4)
    m[:3, :3] *= 3
    e = _bad({"intrinsics": INTR, "frames": [{"camera_to_world": np.eye(4).tolist()},
                                             {"camera_to_world": m.tolist()}]})
    assert "frame 1" in str(e)


@pytest.mark.parametrize("change", [
    {"fx": 0.0}, {"fy": -5.0}, {"width": 0}, {"height": -1}, {"fx": float("nan")},
    {"cx": float("inf")}, {"fx": "fast"}, {"width": None}, {"width": 5000, "height": 5000},
])
def test_bad_intrinsics(change):
    intr = dict(INTR, **change)
    _bad({"intrinsics": intr, "frames": [{"camera_to_world": np.eye(4).tolist()}]}, "top-level")
    _bad({"frames": [{"camera_to_world": np.eye(4).tolist(), "intrinsics": intr}]}, "frame 0")


def test_intrinsics_missing_key():
    intr = {k: v for k, v in INTR.items() if k != "cy"}
    _bad({"intrinsics": intr, "frames": [{"camera_to_world": np.eye(4).tolist()}]}, "intrinsics")


@pytest.mark.parametrize("text", ["{not json", '{"frames": [', "\xff\xfe garbage"])
def test_invalid_json_file(tmp_path, text):
    p = tmp_path / "poses.json"
    p.write_bytes(text.encode("latin-1"))
    with pytest.raises(InputError) as e:
        load_poses(p)
    assert e.value.code == "bad_poses"
    assert "poses.json" in str(e.value)


def test_missing_poses_file(tmp_path):
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "nope.json")
    assert e.value.code == "missing_file"


def _write_3rscan(folder, poses, fx=756.8, fy=756.0, cx=492.9, cy=270.6, w=960, h=540, start=0):
    seq = folder / "sequence"
    seq.mkdir(parents=True)
    (seq / "_info.txt").write_text(
        "m_versionNumber = 4\n"
        "m_sensorName = StructureSensor\n"
        f"m_colorWidth = {w}\n"
        f"m_colorHeight = {h}\n"
        "m_depthWidth = 224\n"
        "m_depthHeight = 172\n"
        f"m_calibrationColorIntrinsic = {fx} 0 {cx} 0 0 {fy} {cy} 0 0 0 1 0 0 0 0 1\n"
        "m_calibrationDepthIntrinsic = 1 0 1 0 0 1 1 0 0 0 1 0 0 0 0 1\n"
        f"m_frames.size = {len(poses)}\n")
    for i, m in enumerate(poses):
        np.savetxt(seq / f"frame-{start + i:06d}.pose.txt", m, fmt="%.9f")
    return seq


def test_3rscan_folder_loads(tmp_path):
    poses = [_pose(i) for i in range(12)]      # 12 frames: sorting must be numeric-safe
    _write_3rscan(tmp_path / "scene", poses)
    cams = load_poses(tmp_path / "scene")
    assert len(cams) == 12
    for c, m in zip(cams, poses):
        assert (c.width, c.height) == (960, 540)
        assert (c.fx, c.fy, c.cx, c.cy) == pytest.approx((756.8, 756.0, 492.9, 270.6))
        assert np.allclose(c.camera_to_world, m, atol=1e-8)
    # the sequence folder itself works too
    assert len(load_poses(tmp_path / "scene" / "sequence")) == 12


def test_3rscan_frames_in_numeric_order(tmp_path):
    poses = [_pose(i) for i in range(3)]
    seq = _write_3rscan(tmp_path / "scene", poses[:2], start=9)        # frames 9 and 10
    np.savetxt(seq / "frame-000100.pose.txt", poses[2])
    cams = load_poses(tmp_path / "scene")
    for c, m in zip(cams, poses):
        assert np.allclose(c.camera_to_world, m, atol=1e-8)


def test_3rscan_bad_folders(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "empty")
    assert e.value.code == "bad_poses"

    seq = _write_3rscan(tmp_path / "noframes", [])
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "noframes")
    assert e.value.code == "bad_poses"

    seq = _write_3rscan(tmp_path / "short", [np.eye(4)])
    (seq / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 0\n")
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "short")
    assert e.value.code == "bad_poses"

    seq = _write_3rscan(tmp_path / "nonrigid", [np.diag([2.0, 2.0, 2.0, 1.0])])
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "nonrigid")
    assert e.value.code == "bad_poses"

    seq = _write_3rscan(tmp_path / "noinfo", [np.eye(4)])
    (seq / "_info.txt").write_text("m_colorWidth = 960\n")
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "noinfo")
    assert e.value.code == "bad_poses"


@pytest.mark.parametrize("intrinsic", ["500 0 320", "fx 0 cx 0 0 fy cy 0 0 0 1 0 0 0 0 1",
                                       "0 0 320 0 0 500 240 0 0 0 1 0 0 0 0 1",
                                       "500 0 320 0 0 nan 240 0 0 0 1 0 0 0 0 1"])
def test_3rscan_bad_calibration(tmp_path, intrinsic):
    seq = _write_3rscan(tmp_path / "scene", [np.eye(4)])
    text = (seq / "_info.txt").read_text().splitlines()
    text = [f"m_calibrationColorIntrinsic = {intrinsic}" if t.startswith("m_calibrationColorIntrinsic") else t
            for t in text]
    (seq / "_info.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "scene")
    assert e.value.code == "bad_poses"


def test_3rscan_bad_image_size(tmp_path):
    _write_3rscan(tmp_path / "scene", [np.eye(4)], w=0)
    with pytest.raises(InputError) as e:
        load_poses(tmp_path / "scene")
    assert e.value.code == "bad_poses"
