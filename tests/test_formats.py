"""The formats users have: E57 (pye57), LAS/LAZ (laspy + lazrs) and RGB-D frame folders fused by
TSDF, each read from a real file written here with the format's own writer library (or, for
RGB-D, from the 7-Scenes frames in ../shared/data), and each broken file refused in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import InputConfig
from pipeline.errors import InputError
from pipeline.io import load_scan

ROOT = Path(__file__).resolve().parents[1]
SEVEN_SCENES = ROOT.parent / "shared" / "data" / "7scenes_redkitchen_rgbd_tsdf_fusion"
FAST = {"input": {"sample_spacing": 0.03}, "descriptor": {"voxel_size": 0.06}}


def quat_z(deg: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a turn about +z."""
    a = np.radians(deg) / 2
    return np.array([np.cos(a), 0.0, 0.0, np.sin(a)])


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def write_e57(path: Path, scans: list[dict]) -> None:
    """An E57 file with one scan per dict: world points ``xyz`` (N, 3), optional ``rgb`` (N, 3)
    0-255, and the scan's pose (``yaw`` deg about z, ``t``): the points are stored in the scan's
    own frame, as a scanner writes them."""
    import pye57
    e57 = pye57.E57(str(path), mode="w")
    for s in scans:
        r, t = rot_z(s.get("yaw", 0.0)), np.asarray(s.get("t", (0, 0, 0)), float)
        local = (s["xyz"] - t) @ r   # r^T (x - t)
        data = {"cartesianX": local[:, 0].copy(), "cartesianY": local[:, 1].copy(), "cartesianZ": local[:, 2].copy()}
        if "rgb" in s:
            for k, name in enumerate(("colorRed", "colorGreen", "colorBlue")):
                data[name] = s["rgb"][:, k].astype(np.uint8)
        e57.write_scan_raw(data, rotation=quat_z(s.get("yaw", 0.0)), translation=t)
    e57.close()


def write_las(path: Path, xyz: np.ndarray, rgb16: np.ndarray | None = None, offsets=(0.0, 0.0, 0.0),
              scales=(0.001, 0.001, 0.001), point_format: int = 3) -> None:
    """LAS (or LAZ by the suffix, through lazrs) with the given header offsets and scales."""
    import laspy
    header = laspy.LasHeader(point_format=point_format, version="1.2")
    header.offsets, header.scales = np.asarray(offsets, float), np.asarray(scales, float)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb16 is not None:
        las.red, las.green, las.blue = (rgb16[:, k] for k in range(3))
    las.write(str(path))


def room_points(n: int = 4000, seed: int = 0) -> np.ndarray:
    """Points on a 3 x 2 m floor and two walls (metres)."""
    rng = np.random.default_rng(seed)
    a = rng.random((n, 2))
    floor = np.c_[a[: n // 2, 0] * 3, a[: n // 2, 1] * 2, np.zeros(n // 2)]
    wall = np.c_[a[n // 2:, 0] * 3, np.full(n - n // 2, 2.0), a[n // 2:, 1] * 2.5]
    return np.vstack([floor, wall])


def near(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return cKDTree(b).query(a)[0]


# --- E57 -------------------------------------------------------------------------------------------


def test_e57_scans_merged_by_their_poses(tmp_path):
    pts = room_points()
    rgb = np.tile([[200, 100, 50]], (len(pts), 1))
    half = pts[:, 0] < 1.5
    path = tmp_path / "site.e57"
    write_e57(path, [{"xyz": pts[half], "rgb": rgb[half], "yaw": 30.0, "t": (1.0, 0.5, 1.6)},
                     {"xyz": pts[~half], "rgb": rgb[~half], "yaw": -70.0, "t": (2.5, 1.0, 1.5)}])
    scan = load_scan(path, InputConfig(sample_spacing=0.001), "reference")
    # both scans, each placed by its pose, give back the room in the file's frame (float32 storage)
    assert scan.num_points == len(pts)
    assert near(scan.points, pts).max() < 1e-4 and near(pts, scan.points).max() < 1e-4
    assert np.allclose(scan.colors, np.array([200, 100, 50]) / 255.0, atol=1e-6)
    assert scan.source == {"format": "e57", "scans": 2, "points_read": len(pts),
                           "points_per_scan": [int(half.sum()), int((~half).sum())], "scans_merged": [0, 1]}


def test_e57_one_scan_chosen(tmp_path):
    pts = room_points()
    half = pts[:, 0] < 1.5
    path = tmp_path / "site.e57"
    write_e57(path, [{"xyz": pts[half], "yaw": 30.0, "t": (1.0, 0.5, 1.6)},
                     {"xyz": pts[~half], "yaw": -70.0, "t": (2.5, 1.0, 1.5)}])
    scan = load_scan(path, InputConfig(sample_spacing=0.001, e57_scan=1))
    assert scan.num_points == int((~half).sum()) and scan.colors is None
    assert near(scan.points, pts[~half]).max() < 1e-4   # in the file's frame, by its pose
    assert scan.source["scan_chosen"] == 1 and "scans_merged" not in scan.source
    with pytest.raises(InputError, match=r"E57 scan 2 asked .* holds 2 scan\(s\), 0\.\.1") as e:
        load_scan(path, InputConfig(e57_scan=2))
    assert e.value.code == "bad_config"


def test_e57_broken_or_without_points(tmp_path):
    import pye57
    empty = tmp_path / "empty.e57"
    pye57.E57(str(empty), mode="w").close()
    with pytest.raises(InputError, match="E57 without points") as e:
        load_scan(empty)
    assert e.value.code == "empty_geometry"
    good = tmp_path / "good.e57"
    write_e57(good, [{"xyz": room_points()}])
    cut = tmp_path / "cut.e57"
    cut.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(InputError, match="cut.e57: not a readable E57 file") as e:
        load_scan(cut)
    assert e.value.code == "unreadable_file"
    fake = tmp_path / "photo.e57"
    fake.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(InputError, match="is a PNG image, not a .e57 scan"):
        load_scan(fake)


# --- LAS / LAZ -------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_offsets_scales_and_16_bit_colour(tmp_path, suffix):
    pts = room_points() + np.array([1000.0, 2000.0, 10.0])   # a site frame far from the origin
    rng = np.random.default_rng(1)
    rgb = rng.random((len(pts), 3))
    path = tmp_path / f"site{suffix}"
    write_las(path, pts, np.round(rgb * 65535).astype(np.uint16), offsets=(1000.0, 2000.0, 10.0))
    if suffix == ".laz":
        raw = path.read_bytes()
        assert raw[104] & 0x80, "written compressed (LAZ point format bit)"
    scan = load_scan(path, InputConfig(sample_spacing=0.0001))
    assert scan.num_points == len(pts)
    # X * scale + offset: back within the 1 mm quantisation
    order = cKDTree(scan.points).query(pts)[1]
    assert np.abs(scan.points[order] - pts).max() <= 0.0005 + 1e-9
    assert np.abs(scan.colors[order] - rgb).max() < 1e-4       # 16 bit: / 65535
    assert scan.source["format"] == suffix[1:] and scan.source["offset"] == [1000.0, 2000.0, 10.0]
    assert scan.source["scale"] == [0.001] * 3 and scan.source["point_format"] == 3


def test_las_8_bit_colour_in_16_bit_fields(tmp_path):
    pts = room_points()
    path = tmp_path / "eight.las"
    write_las(path, pts, np.tile(np.array([[255, 128, 0]], np.uint16), (len(pts), 1)))
    scan = load_scan(path, InputConfig(sample_spacing=0.0001))
    assert np.allclose(scan.colors, [1.0, 128 / 255, 0.0])


def test_las_without_colour(tmp_path):
    path = tmp_path / "plain.las"
    write_las(path, room_points(), point_format=1)
    scan = load_scan(path, InputConfig(sample_spacing=0.0001))
    assert scan.colors is None and scan.source["point_format"] == 1


def test_las_bad_header_refused(tmp_path):
    good = tmp_path / "good.las"
    write_las(good, room_points())
    raw = bytearray(good.read_bytes())
    bad = tmp_path / "bad.las"
    raw[24:26] = bytes([9, 9])   # version 9.9
    bad.write_bytes(bytes(raw))
    with pytest.raises(InputError, match=r"bad.las: not a readable LAS/LAZ file") as e:
        load_scan(bad)
    assert e.value.code == "unreadable_file"
    short = tmp_path / "short.laz"
    short.write_bytes(good.read_bytes()[:120])
    with pytest.raises(InputError, match="short.laz: not a readable LAS/LAZ file"):
        load_scan(short)


def test_cli_broken_las_and_e57_exit_2_one_line(tmp_path):
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"LASF" + bytes(50))
    good = tmp_path / "good.las"
    write_las(good, room_points())
    for args in ([str(bad), str(good)], [str(good), str(good), "--e57-scan", "-1"]):
        r = subprocess.run([sys.executable, "-m", "pipeline.cli", "detect", *args, "--out", str(tmp_path / "o"),
                            "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("ocm: error: "), r.stderr
    assert "bad.las: not a readable LAS/LAZ file" in subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "detect", str(bad), str(good), "--out", str(tmp_path / "o")],
        cwd=ROOT, capture_output=True, text=True, timeout=120).stderr


# --- RGB-D folders ---------------------------------------------------------------------------------


def _box_room():
    """A 3 x 3 x 2.5 m room (inward walls, floor, ceiling) with a table-sized box: open3d mesh."""
    import open3d as o3d
    room = o3d.geometry.TriangleMesh.create_box(3.0, 3.0, 2.5)
    room.triangles = o3d.utility.Vector3iVector(np.asarray(room.triangles)[:, ::-1])   # faces inwards
    box = o3d.geometry.TriangleMesh.create_box(0.8, 0.6, 0.7).translate((1.6, 1.8, 0.0))
    return room + box


def write_generic_rgbd(folder: Path, mesh, n_frames: int = 12, drop_pose: int | None = None,
                       pose_frame: np.ndarray | None = None) -> np.ndarray:
    """The generic layout, from depth ray-cast on ``mesh`` (exact depth, mm, 16-bit PNG): frames
    on a circle at 1.4 m height looking around the room; ``pose_frame`` (4x4) is applied to the
    poses written (the capture in another frame). Returns the (n, 4, 4) poses in the mesh's frame."""
    import open3d as o3d
    from PIL import Image

    from pipeline.views import look_at
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    w, h, f = 160, 120, 120.0
    k = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    for sub in ("color", "depth", "pose"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    (folder / "intrinsics.json").write_text(json.dumps({"width": w, "height": h, "fx": f, "fy": f,
                                                        "cx": (w - 1) / 2, "cy": (h - 1) / 2, "depth_scale": 1000}))
    poses = []
    for i in range(n_frames):
        a = 2 * np.pi * i / n_frames
        eye = np.array([1.5, 1.5, 1.4]) + 0.4 * np.array([np.cos(a), np.sin(a), 0])
        target = eye + np.array([np.cos(a + 0.3), np.sin(a + 0.3), -0.45])
        c2w = look_at(eye, target)
        poses.append(c2w)
        rays = scene.create_rays_pinhole(o3d.core.Tensor(k), o3d.core.Tensor(np.linalg.inv(c2w)), w, h)
        depth = scene.cast_rays(rays)["t_hit"].numpy()
        mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.uint16)
        Image.fromarray(mm).save(folder / "depth" / f"{i:04d}.png")
        shade = np.clip(80 + 60 * depth, 0, 255).astype(np.uint8)
        Image.fromarray(np.dstack([shade, shade, 255 - shade])).save(folder / "color" / f"{i:04d}.png")
        if i != drop_pose:
            np.savetxt(folder / "pose" / f"{i:04d}.txt", c2w if pose_frame is None else pose_frame @ c2w)
    return np.array(poses)


def test_rgbd_generic_folder_fused_into_the_room(tmp_path):
    import open3d as o3d
    mesh = _box_room()
    poses = write_generic_rgbd(tmp_path / "room", mesh)
    cfg = InputConfig(sample_spacing=0.02, rgbd={"voxel_size": 0.02, "sdf_trunc": 0.06, "max_views": 5})
    scan = load_scan(tmp_path / "room", cfg, "reference")
    assert scan.kind == "mesh"
    # the fused surface lies on the true one (TSDF error about a voxel), and covers the seen walls
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d = scene.compute_distance(o3d.core.Tensor(scan.points.astype(np.float32))).numpy()
    assert np.median(d) < 0.01 and np.quantile(d, 0.95) < 0.03, (np.median(d), np.quantile(d, 0.95))
    s = scan.source
    assert s["format"] == "rgbd" and s["layout"] == "generic" and s["frames"] == 12 and s["frame_step"] == 1
    assert s["tsdf_voxel_m"] == 0.02 and s["sdf_trunc_m"] == 0.06 and s["depth_scale"] == 1000.0
    assert s["mesh_triangles"] > 1000 and s["views"] == 5
    # the views: evenly spaced frames, their poses and intrinsics
    assert len(scan.cameras) == 5
    assert np.allclose(scan.cameras[0].camera_to_world, poses[0], atol=1e-6)
    assert np.allclose(scan.cameras[-1].camera_to_world, poses[-1], atol=1e-6)
    assert (scan.cameras[0].width, scan.cameras[0].height, scan.cameras[0].fx) == (160, 120, 120.0)
    # a coarser voxel: a cap on the cube's resolution grows it, and says so
    coarse = load_scan(tmp_path / "room", InputConfig(rgbd={"max_resolution": 32}))
    assert coarse.source["tsdf_resolution"] == 32 and coarse.source["tsdf_voxel_m"] > 0.1


def test_rgbd_rescan_folder_views_carried_into_the_references_frame(tmp_path):
    """A mesh reference and an RGB-D rescan captured in another frame (turned 90 degrees, shifted):
    the rescan's frames, carried by the rescan-to-reference transform, are the views: the reference
    is seen exactly as from the same frames captured in its own frame, not as from the frames left
    where they were."""
    import open3d as o3d

    from pipeline import detect_changes
    mesh = _box_room()
    o3d.io.write_triangle_mesh(str(tmp_path / "room.ply"), mesh)
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot_z(90), [4.0, -1.0, 0.3]   # rescan -> reference
    write_generic_rgbd(tmp_path / "other", mesh, n_frames=8, pose_frame=np.linalg.inv(t))
    write_generic_rgbd(tmp_path / "same", mesh, n_frames=8)
    cfg = {**FAST, "input": {"sample_spacing": 0.03, "rgbd": {"voxel_size": 0.03}}, "alignment": {"mode": "off"}}
    moved = detect_changes(tmp_path / "room.ply", tmp_path / "other", rescan_to_reference=t, config=cfg)
    inp = moved.inputs
    assert inp["poses"] == "rescan_frames" and inp["views"] == 8 and inp["rescan"]["format"] == "rgbd"
    assert inp["reference"]["format"] == "ply"
    same = detect_changes(tmp_path / "room.ply", tmp_path / "same", config=cfg).inputs
    assert abs(inp["coverage"] - same["coverage"]) < 1e-3, (inp["coverage"], same["coverage"])
    left = load_scan(tmp_path / "other", InputConfig(sample_spacing=0.03, rgbd={"voxel_size": 0.03})).cameras
    stayed = detect_changes(tmp_path / "room.ply", tmp_path / "other", poses=list(left), rescan_to_reference=t,
                            config=cfg).inputs
    assert abs(stayed["coverage"] - same["coverage"]) > 0.01, (stayed["coverage"], same["coverage"])
    assert len(moved.objects) == 0, [o.change for o in moved.objects]   # the same room


def test_rgbd_folder_errors(tmp_path):
    mesh = _box_room()
    unmatched = tmp_path / "unmatched"
    write_generic_rgbd(unmatched, mesh, n_frames=4, drop_pose=2)
    with pytest.raises(InputError, match=r"4 depth images but 3 poses .*frame 0002 has no pose") as e:
        load_scan(unmatched)
    assert e.value.code == "bad_rgbd"
    no_intr = tmp_path / "no_intrinsics"
    write_generic_rgbd(no_intr, mesh, n_frames=2)
    (no_intr / "intrinsics.json").unlink()
    with pytest.raises(InputError, match="no intrinsics.json"):
        load_scan(no_intr)
    seven = tmp_path / "seven"
    seven.mkdir()
    for name in ("frame-000000.color.png", "frame-000000.depth.png", "frame-000000.pose.txt"):
        (seven / name).write_bytes(b"x")
    with pytest.raises(InputError, match="no camera-intrinsics.txt"):
        load_scan(seven)
    (tmp_path / "nothing").mkdir()
    (tmp_path / "nothing" / "readme.txt").write_text("hello")
    with pytest.raises(InputError, match="not an RGB-D frame folder"):
        load_scan(tmp_path / "nothing")
    bad_pose = tmp_path / "bad_pose"
    write_generic_rgbd(bad_pose, mesh, n_frames=2)
    (bad_pose / "pose" / "0001.txt").write_text("1 2 3")
    with pytest.raises(InputError, match="pose 0001.txt is not 4x4 numbers"):
        load_scan(bad_pose)
    far = tmp_path / "far"
    write_generic_rgbd(far, mesh, n_frames=2)
    with pytest.raises(InputError, match="no depth reading within 0.1 m"):
        load_scan(far, InputConfig(rgbd={"depth_trunc": 0.1}))
    # the CLI: exit 2, one line
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "detect", str(unmatched), str(unmatched),
                        "--out", str(tmp_path / "o"), "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("ocm: error: reference unmatched: RGB-D folder: 4 depth images but 3 poses"), r.stderr


def test_frame_views_reference_first_else_the_rescans_carried_by_the_alignment():
    from dataclasses import replace

    from pipeline.io import frame_views
    from pipeline.views import Camera, look_at
    pts = room_points(200)
    ref = load_scan_from(pts)
    cams = tuple(Camera(160, 120, 100.0, 100.0, 79.5, 59.5, look_at(np.array([1.0, 1.0, 1.5]), np.array([2.0, 1.0, 1.0])))
                 for _ in range(2))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot_z(90), [0.5, -1.0, 0.2]
    assert frame_views(ref, ref, m) is None   # no folder: generated views (or --poses)
    views = frame_views(replace(ref, cameras=cams), replace(ref, cameras=cams[:1]), m)
    assert views.source == "reference_frames" and len(views) == 2
    assert np.array_equal(views[0].camera_to_world, cams[0].camera_to_world)   # already in the reference's frame
    views = frame_views(ref, replace(ref, cameras=cams), m)
    assert views.source == "rescan_frames"
    assert np.allclose(views[1].camera_to_world, m @ cams[1].camera_to_world)   # carried into the reference's frame


def load_scan_from(points):
    from pipeline.io import scan_from_arrays
    return scan_from_arrays(points, None, None, InputConfig(sample_spacing=0.001))


def test_find_layout_by_names():
    from pipeline.rgbd import find_layout
    names = ["camera-intrinsics.txt", "SOURCE.txt"] + [f"frames/frame-{i:06d}.{k}" for i in range(3)
                                                         for k in ("color.jpg", "depth.png", "pose.txt")]
    lay = find_layout(names)
    assert lay.kind == "7scenes" and lay.intrinsics == "camera-intrinsics.txt" and len(lay.frames) == 3
    assert lay.frames[0] == ("frame-000000", "frames/frame-000000.color.jpg", "frames/frame-000000.depth.png",
                             "frames/frame-000000.pose.txt")
    # one top-level folder (a zip of a folder) is looked through; __MACOSX and dot files are ignored
    lay = find_layout([f"kitchen/{n}" for n in names] + ["__MACOSX/._x", "kitchen/.DS_Store"])
    assert lay.intrinsics == "kitchen/camera-intrinsics.txt" and lay.frames[2][3] == "kitchen/frames/frame-000002.pose.txt"
    rs = ["sequence/_info.txt"] + [f"sequence/frame-{i:06d}.{k}" for i in range(2)
                                   for k in ("color.jpg", "depth.pgm", "pose.txt")] + ["mesh.refined.v2.obj"]
    lay = find_layout(rs)
    assert lay.kind == "3rscan" and lay.intrinsics == "sequence/_info.txt" and len(lay.frames) == 2
    with pytest.raises(InputError, match="1 frame\\(s\\) without a colour image"):
        find_layout([n for n in rs if n != "sequence/frame-000001.color.jpg"])


def _seven_scenes_subset(dst: Path, indices) -> Path:
    """A 7-Scenes-layout folder of some of the shared frames (links to the files)."""
    (dst / "seq").mkdir(parents=True)
    (dst / "camera-intrinsics.txt").symlink_to(SEVEN_SCENES / "camera-intrinsics.txt")
    for i in indices:
        for k in ("color.jpg", "depth.png", "pose.txt"):
            name = f"frame-{i:06d}.{k}"
            (dst / "seq" / name).symlink_to(SEVEN_SCENES / "frames" / name)
    return dst


needs_7scenes = pytest.mark.skipif(not (SEVEN_SCENES / "frames").is_dir(),
                                   reason=f"the 7-Scenes frames are not in {SEVEN_SCENES} (../shared/data)")


@needs_7scenes
@pytest.mark.shared_data
def test_seven_scenes_fused_mesh_matches_the_real_depth():
    """The shared 7-Scenes copy (camera-intrinsics.txt above frames/), every 20th frame fused: the
    mesh, ray-cast from the fused frames' own cameras (the views), gives back their real depth
    (7-13 mm median at 73661ee; a wrong pose convention or depth scale is off by decimetres)."""
    import open3d as o3d
    from PIL import Image

    from pipeline.render import raycast_depth
    scan = load_scan(SEVEN_SCENES, InputConfig(rgbd={"frame_step": 20, "voxel_size": 0.03}), "reference")
    assert scan.source["layout"] == "7scenes" and scan.source["frames"] == 25 and len(scan.cameras) == 25
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(scan.vertices.astype(np.float32)),
                        o3d.core.Tensor(scan.triangles.astype(np.uint32)))
    for k in (0, 7, 15, 24):   # fused frame k is the folder's frame 20 k: frame-(40 k)
        depth = raycast_depth(scene, scan.cameras[k])
        real = np.asarray(Image.open(SEVEN_SCENES / "frames" / f"frame-{40 * k:06d}.depth.png")) / 1000.0
        ok = np.isfinite(depth) & (real > 0) & (real < 4)
        assert ok.mean() > 0.6, (k, ok.mean())
        assert np.median(np.abs(depth[ok] - real[ok])) < 0.02, (k, np.median(np.abs(depth[ok] - real[ok])))


@needs_7scenes
@pytest.mark.shared_data
def test_rgbd_3rscan_layout_from_real_frames(tmp_path):
    """The 3RScan layout (sequence/_info.txt, 16-bit PGM depth at a lower resolution than colour)
    made from real 7-Scenes frames: depth halved to 320x240, colour kept at 640x480."""
    from PIL import Image
    seq = tmp_path / "scan" / "sequence"
    seq.mkdir(parents=True)
    (seq / "_info.txt").write_text(
        "m_versionNumber = 4\nm_sensorName = Kinect\nm_colorWidth = 640\nm_colorHeight = 480\n"
        "m_depthWidth = 320\nm_depthHeight = 240\nm_depthShift = 1000\n"
        "m_calibrationColorIntrinsic = 585 0 320 0 0 585 240 0 0 0 1 0 0 0 0 1\n"
        "m_calibrationDepthIntrinsic = 292.5 0 159.75 0 0 292.5 119.75 0 0 0 1 0 0 0 0 1\nm_frames.size = 10\n")
    for i in range(0, 200, 20):
        name = f"frame-{i:06d}"
        d = np.asarray(Image.open(SEVEN_SCENES / "frames" / f"{name}.depth.png"))[::2, ::2].astype(np.uint16)
        Image.fromarray(d).save(seq / f"{name}.depth.pgm")
        (seq / f"{name}.color.jpg").symlink_to(SEVEN_SCENES / "frames" / f"{name}.color.jpg")
        (seq / f"{name}.pose.txt").symlink_to(SEVEN_SCENES / "frames" / f"{name}.pose.txt")
    scan = load_scan(tmp_path / "scan", InputConfig(rgbd={"voxel_size": 0.04}))
    assert scan.source["layout"] == "3rscan" and scan.source["frames"] == 10
    assert scan.num_points > 5000 and scan.colors is not None and scan.colors.std() > 0.05   # real photo colour
    assert (scan.cameras[0].width, scan.cameras[0].fx) == (640, 585.0)   # views: the colour camera


@needs_7scenes
@pytest.mark.shared_data
@pytest.mark.slow
def test_seven_scenes_folders_through_ocm_detect(tmp_path):
    """Two disjoint frame subsets of one real 7-Scenes session, fused each into a mesh: a real
    no-change pair (`ocm detect REF_DIR RESCAN_DIR`), the reference's frames as the views."""
    ref = _seven_scenes_subset(tmp_path / "ref", range(0, 400, 16))
    res = _seven_scenes_subset(tmp_path / "res", range(8, 400, 16))
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps({**FAST, "input": {"sample_spacing": 0.03, "rgbd": {"voxel_size": 0.03,
                                                                                 "max_views": 25}}}))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "detect", str(ref), str(res), "--config", str(cfg),
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads((out / "result.json").read_text())
    inp = result["inputs"]
    for side in ("reference", "rescan"):
        assert inp[side]["format"] == "rgbd" and inp[side]["layout"] == "7scenes" and inp[side]["frames"] == 25
        assert inp[side]["kind"] == "mesh" and inp[side]["tsdf_voxel_m"] >= 0.03
    assert inp["poses"] == "reference_frames" and inp["views"] == 25
    assert inp["coverage"] > 0.3   # the frames see the fused scene
    # one static session: the alignment keeps it, and little is found changed
    assert np.allclose(np.asarray(inp["alignment"]["matrix"])[:3, 3], 0, atol=0.05)
    assert len(result["objects"]) <= 1, [o["change"] for o in result["objects"]]   # 0 at 80dd786


# --- end to end: a synthetic pair given as E57 and LAZ --------------------------------------------


@pytest.mark.slow
def test_e57_and_laz_pair_finds_the_moved_object(tmp_path):
    from plyfile import PlyData

    from pipeline.evaluation.metrics import score_objects
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair
    syn = tmp_path / "synth"
    write_pair(make_pair(1, SynthConfig(room_size=(3.0, 3.0), num_objects=2, num_moved=1, num_added=0,
                                        num_removed=0, holes=0, point_cloud=True, sample_spacing=0.03,
                                        num_views=6)), syn)

    def cloud(name):
        v = PlyData.read(str(syn / name))["vertex"].data
        xyz = np.stack([v[k] for k in "xyz"], axis=1).astype(np.float64)
        rgb = np.stack([v[k] for k in ("red", "green", "blue")], axis=1)
        return xyz, rgb

    xyz, rgb = cloud("reference.ply")
    left = xyz[:, 0] < np.median(xyz[:, 0])   # two scanner stations, each with its own pose
    write_e57(tmp_path / "reference.e57", [{"xyz": xyz[left], "rgb": rgb[left], "yaw": 40.0, "t": (0.8, 1.5, 1.5)},
                                           {"xyz": xyz[~left], "rgb": rgb[~left], "yaw": 200.0, "t": (2.2, 1.5, 1.5)}])
    xyz, rgb = cloud("rescan.ply")
    write_las(tmp_path / "rescan.laz", xyz, rgb.astype(np.uint16) * 257, offsets=(0.0, 0.0, 0.0))
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(FAST))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "detect", str(tmp_path / "reference.e57"),
                        str(tmp_path / "rescan.laz"), "--poses", str(syn / "poses.json"), "--config", str(cfg),
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["inputs"]["reference"]["format"] == "e57"
    assert result["inputs"]["reference"]["scans_merged"] == [0, 1]
    assert result["inputs"]["rescan"]["format"] == "laz"
    scores = score_objects(out, syn / "ground_truth")
    moved = [s for s in scores if s.change == "moved"]
    assert len(moved) == 1
    assert moved[0].predicted_change == "moved" and moved[0].iou > 0.5, moved[0]
    assert moved[0].translation_error < 0.05 and moved[0].rotation_error < 5.0, moved[0]
