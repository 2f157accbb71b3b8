"""Tests of pipeline/io.py: every input format, mesh sampling, bad inputs and their codes,
transforms, and the PLY writer."""

from __future__ import annotations

import json
import struct

import numpy as np
import open3d as o3d
import pytest
from plyfile import PlyData, PlyElement

from pipeline.config import InputConfig
from pipeline.errors import InputError
from pipeline.io import load_scan, load_transform, read_points_ply, sample_surface, write_points_ply

BOX = (1.0, 2.0, 0.5)                       # area 2 (2 + 0.5 + 1) = 7 m^2
BOX_AREA = 2 * (BOX[0] * BOX[1] + BOX[0] * BOX[2] + BOX[1] * BOX[2])
COLOR = np.array([0.2, 0.4, 0.6])


def _box_mesh():
    m = o3d.geometry.TriangleMesh.create_box(*BOX)
    m.vertex_colors = o3d.utility.Vector3dVector(np.tile(COLOR, (8, 1)))
    return m


def _grid_cloud(step=0.05):
    """A 0.5 x 0.5 x 0.25 m grid (11 x 11 x 6 = 726 points), sparser than the 2 cm spacing."""
    g = np.stack(np.meshgrid(np.arange(11), np.arange(11), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
    pts = g * step + np.array([1.0, -2.0, 0.3])
    cols = (g / g.max(axis=0)).astype(np.float64)
    return pts, cols


def _write_glb(path, vertices, triangles, colors=None):
    """A minimal binary glTF 2.0 (one triangle primitive: indices, POSITION, COLOR_0)."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(triangles, np.uint32).ravel()
    blobs = [f.tobytes(), v.tobytes()] + ([np.asarray(colors, np.float32).tobytes()] if colors is not None else [])
    views, off = [], 0
    for b in blobs:
        views.append({"buffer": 0, "byteOffset": off, "byteLength": len(b)})
        off += len(b)
    acc = [{"bufferView": 0, "componentType": 5125, "count": int(f.size), "type": "SCALAR"},
           {"bufferView": 1, "componentType": 5126, "count": len(v), "type": "VEC3",
            "min": v.min(0).tolist(), "max": v.max(0).tolist()}]
    attrs = {"POSITION": 1}
    if colors is not None:
        acc.append({"bufferView": 2, "componentType": 5126, "count": len(v), "type": "VEC3"})
        attrs["COLOR_0"] = 2
    gltf = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": attrs, "indices": 0, "mode": 4}]}],
            "buffers": [{"byteLength": off}], "bufferViews": views, "accessors": acc}
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    body = b"".join(blobs)
    body += b"\0" * (-len(body) % 4)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(body)))
        fh.write(struct.pack("<I4s", len(js), b"JSON") + js)
        fh.write(struct.pack("<I4s", len(body), b"BIN\0") + body)


def _check_box_mesh(scan, colored=True):
    assert scan.kind == "mesh"
    assert scan.vertices.shape == (8, 3) and scan.triangles.shape == (12, 3)
    assert np.allclose(scan.points.min(axis=0), 0, atol=0.02)
    assert np.allclose(scan.points.max(axis=0), BOX, atol=0.02)
    # samples lie on the surface: on at least one face plane
    p = scan.points
    on_face = np.minimum.reduce([np.abs(p[:, i]) for i in range(3)] + [np.abs(p[:, i] - BOX[i]) for i in range(3)])
    assert on_face.max() < 1e-6
    assert scan.num_points == pytest.approx(BOX_AREA / 0.02 ** 2, rel=0.01)
    if colored:
        assert scan.colors is not None and np.allclose(scan.colors, COLOR, atol=1 / 255)
    assert scan.normals is not None and np.allclose(np.linalg.norm(scan.normals, axis=1), 1)


# --------------------------------------------------------------------------- formats


def test_ply_mesh_with_colours(tmp_path):
    p = tmp_path / "box.ply"
    o3d.io.write_triangle_mesh(str(p), _box_mesh())
    _check_box_mesh(load_scan(p))


def test_ply_mesh_with_uchar_colours_and_quads(tmp_path):
    # a 1 x 1 m square as one quad, colours as 0-255 uchar: fan-triangulated, colours / 255
    v = np.array([(0, 0, 0, 255, 0, 0), (1, 0, 0, 255, 0, 0), (1, 1, 0, 255, 0, 0), (0, 1, 0, 255, 0, 0)],
                 dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    f = np.array([([0, 1, 2, 3],)], dtype=[("vertex_indices", "i4", (4,))])
    p = tmp_path / "quad.ply"
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(p))
    scan = load_scan(p)
    assert scan.kind == "mesh" and scan.triangles.shape == (2, 3)
    assert scan.num_points == pytest.approx(1 / 0.02 ** 2, rel=0.01)
    assert np.allclose(scan.colors, [1, 0, 0])


def test_ply_point_cloud(tmp_path):
    pts, cols = _grid_cloud()
    p = tmp_path / "cloud.ply"
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(cols)
    o3d.io.write_point_cloud(str(p), pc)
    scan = load_scan(p)
    assert scan.kind == "points" and scan.vertices is None and scan.triangles is None
    assert scan.num_points == len(pts)
    order = np.lexsort(scan.points.T)
    ref = np.lexsort(pts.T)
    assert np.allclose(scan.points[order], pts[ref], atol=1e-6)
    assert np.allclose(scan.colors[order], cols[ref], atol=1 / 255)
    assert 0.04 < scan.spacing < 0.07


@pytest.mark.parametrize("suffix", ["obj", "off"])
def test_obj_and_off(tmp_path, suffix):
    p = tmp_path / f"box.{suffix}"
    assert o3d.io.write_triangle_mesh(str(p), _box_mesh())
    _check_box_mesh(load_scan(p), colored=(suffix == "off"))


def test_glb(tmp_path):
    m = _box_mesh()
    p = tmp_path / "box.glb"
    _write_glb(p, np.asarray(m.vertices), np.asarray(m.triangles), np.tile(COLOR, (8, 1)))
    _check_box_mesh(load_scan(p))


def test_glb_written_by_open3d_is_refused_cleanly(tmp_path):
    # Open3D 0.20 writes GLBs its own reader cannot read back; that must be an InputError, not a crash
    p = tmp_path / "o3d.glb"
    o3d.io.write_triangle_mesh(str(p), _box_mesh())
    try:
        scan = load_scan(p)
    except InputError as e:
        assert e.code in ("empty_geometry", "unreadable_file")
    else:
        _check_box_mesh(scan)


def test_gltf(tmp_path):
    p = tmp_path / "box.gltf"
    assert o3d.io.write_triangle_mesh(str(p), _box_mesh())
    _check_box_mesh(load_scan(p))


def test_pcd(tmp_path):
    pts, cols = _grid_cloud()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(cols)
    p = tmp_path / "cloud.pcd"
    o3d.io.write_point_cloud(str(p), pc)
    scan = load_scan(p)
    assert scan.kind == "points" and scan.num_points == len(pts)
    assert np.allclose(np.sort(scan.points, axis=0), np.sort(pts, axis=0), atol=1e-6)
    assert scan.colors is not None


def test_xyz(tmp_path):
    pts, _ = _grid_cloud()
    p = tmp_path / "cloud.xyz"
    np.savetxt(p, pts)
    scan = load_scan(p)
    assert scan.kind == "points" and scan.colors is None
    assert np.allclose(np.sort(scan.points, axis=0), np.sort(pts, axis=0))


def test_txt_six_columns_with_0_255_colours(tmp_path):
    pts, cols = _grid_cloud()
    p = tmp_path / "cloud.txt"
    np.savetxt(p, np.hstack([pts, np.round(cols * 255)]), fmt="%.6f", header="x y z r g b")
    scan = load_scan(p)
    order, ref = np.lexsort(scan.points.T), np.lexsort(pts.T)
    assert np.allclose(scan.points[order], pts[ref], atol=1e-6)
    assert np.allclose(scan.colors[order], np.round(cols[ref] * 255) / 255)
    assert scan.colors.max() <= 1.0 and scan.colors.max() > 0.99


@pytest.mark.parametrize("cols", [3, 6])
def test_npy(tmp_path, cols):
    pts, c = _grid_cloud()
    arr = pts if cols == 3 else np.hstack([pts, c])
    p = tmp_path / "cloud.npy"
    np.save(p, arr)
    scan = load_scan(p)
    assert scan.num_points == len(pts)
    order, ref = np.lexsort(scan.points.T), np.lexsort(pts.T)
    assert np.allclose(scan.points[order], pts[ref])
    if cols == 3:
        assert scan.colors is None
    else:
        assert np.allclose(scan.colors[order], c[ref])


def test_npy_structured(tmp_path):
    pts, c = _grid_cloud()
    arr = np.zeros(len(pts), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    arr["x"], arr["y"], arr["z"] = pts.T
    arr["red"] = 255
    p = tmp_path / "s.npy"
    np.save(p, arr)
    scan = load_scan(p)
    assert scan.num_points == len(pts) and np.allclose(scan.colors[:, 0], 1.0)


def test_dense_cloud_is_thinned_to_the_spacing(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.5, size=(40000, 3)) * [1, 1, 0.01]      # a 5 mm thick slab, very dense
    p = tmp_path / "dense.npy"
    np.save(p, pts)
    scan = load_scan(p, InputConfig(sample_spacing=0.02))
    assert scan.num_points < 0.05 * len(pts)
    assert scan.num_points <= (0.5 / 0.02 + 1) ** 2 * 2
    assert np.allclose(scan.points.mean(axis=0), pts.mean(axis=0), atol=0.01)


# --------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("spacing", [0.01, 0.02, 0.05])
def test_mesh_sampling_density(spacing):
    m = _box_mesh()
    v, t = np.asarray(m.vertices), np.asarray(m.triangles)
    pts, cols, normals = sample_surface(v, t, np.tile(COLOR, (8, 1)), spacing, 10 ** 7)
    assert len(pts) == round(BOX_AREA / spacing ** 2)
    # area-weighted: the share of points on the two 1 x 2 faces (z = 0, z = 0.5) is their area share
    on_z = (np.abs(pts[:, 2]) < 1e-9) | (np.abs(pts[:, 2] - 0.5) < 1e-9)
    assert on_z.mean() == pytest.approx(4.0 / BOX_AREA, abs=0.02)
    # cap
    assert len(sample_surface(v, t, None, spacing, 500)[0]) == 500


def test_mesh_sampling_is_deterministic(tmp_path):
    p = tmp_path / "box.ply"
    o3d.io.write_triangle_mesh(str(p), _box_mesh())
    a, b = load_scan(p), load_scan(p)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.colors, b.colors)
    # and it is a random sample, not a lattice: different seeds differ
    v, t = a.vertices, a.triangles
    assert not np.array_equal(sample_surface(v, t, None, 0.02, 10 ** 6, seed=1)[0], a.points)


# --------------------------------------------------------------------------- bad inputs


def _code(path, config=None):
    with pytest.raises(InputError) as e:
        load_scan(path, config, role="reference")
    # one line naming the file or the role (the arrays checks name only the role; see report)
    assert path.name in str(e.value) or "reference" in str(e.value)
    assert "\n" not in str(e.value)
    return e.value.code


def test_missing_file(tmp_path):
    assert _code(tmp_path / "nope.ply") == "missing_file"
    assert _code(tmp_path) == "bad_rgbd"   # a folder is read as RGB-D frames: an empty one holds none


def test_unknown_suffix(tmp_path):
    for name in ("scan.stl", "scan"):
        p = tmp_path / name
        p.write_text("solid x\n")
        assert _code(p) == "unknown_format"


def test_broken_ply_bytes(tmp_path):
    p = tmp_path / "broken.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n"
                  b"property float y\nproperty float z\nend_header\n" + b"\x00\x01" * 50)
    assert _code(p) == "unreadable_file"
    q = tmp_path / "garbage.ply"
    q.write_bytes(bytes(range(256)) * 4)
    assert _code(q) == "unreadable_file"


def test_broken_npy_and_text(tmp_path):
    p = tmp_path / "bad.npy"
    p.write_bytes(b"not a numpy file at all")
    assert _code(p) == "unreadable_file"
    q = tmp_path / "bad.xyz"
    q.write_text("1 2 3\n4 five 6\n")
    assert _code(q) == "unreadable_file"
    r = tmp_path / "four.npy"
    np.save(r, np.zeros((200, 4)))
    assert _code(r) == "unreadable_file"


def test_empty_geometry(tmp_path):
    v = np.zeros(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    p = tmp_path / "empty.ply"
    PlyData([PlyElement.describe(v, "vertex")]).write(str(p))
    assert _code(p) == "empty_geometry"
    o = tmp_path / "empty.obj"
    o.write_text("# nothing\n")
    assert _code(o) == "empty_geometry"
    t = tmp_path / "empty.xyz"
    t.write_text("")
    assert _code(t) == "empty_geometry"
    n = tmp_path / "empty.npy"
    np.save(n, np.zeros((0, 3)))
    assert _code(n) == "empty_geometry"


def test_too_few_points(tmp_path):
    p = tmp_path / "few.xyz"
    np.savetxt(p, np.random.default_rng(0).uniform(size=(50, 3)))
    assert _code(p) == "too_few_points"
    # a mesh whose surface gives fewer than 100 samples at the spacing
    tri = tmp_path / "tiny.ply"
    m = o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.05)
    o3d.io.write_triangle_mesh(str(tri), m)
    assert _code(tri) == "too_few_points"


def test_non_finite(tmp_path):
    pts, _ = _grid_cloud()
    pts[5, 1] = np.nan
    p = tmp_path / "nan.npy"
    np.save(p, pts)
    assert _code(p) == "non_finite"
    pts[5, 1] = np.inf
    np.save(p, pts)
    assert _code(p) == "non_finite"


def test_scene_too_large(tmp_path):
    pts, _ = _grid_cloud()
    pts[0] = [2000.0, 0.0, 0.0]                       # 2 km: millimetres read as metres
    p = tmp_path / "huge.npy"
    np.save(p, pts)
    assert _code(p) == "scene_too_large"


# --------------------------------------------------------------------------- transforms


def _rigid():
    m = np.eye(4)
    m[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz([0.1, -0.2, 0.3])
    m[:3, 3] = [1.0, -2.0, 0.5]
    return m


def test_load_transform_json_and_text(tmp_path):
    m = _rigid()
    a = tmp_path / "t.json"
    a.write_text(json.dumps(m.tolist()))
    b = tmp_path / "t2.json"
    b.write_text(json.dumps({"matrix": m.tolist()}))
    c = tmp_path / "t.txt"
    c.write_text("\n".join(" ".join(f"{x:.17g}" for x in row) for row in m))
    d = tmp_path / "t3.json"
    d.write_text(json.dumps({"transform": m.ravel().tolist()}))
    for p in (a, b, c, d):
        assert np.allclose(load_transform(p), m)


@pytest.mark.parametrize("content", [
    json.dumps((2 * np.eye(4)).tolist()),                                            # scaled
    json.dumps(np.diag([1.0, 1.0, -1.0, 1.0]).tolist()),                             # reflection
    json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.1, 0, 0, 1]]),          # projective row
    json.dumps([[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),          # shear
    json.dumps([[1, 0, 0, 5000], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),         # 5 km
    "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0",                                                 # 15 numbers
    "1 0 0 nan 0 1 0 0 0 0 1 0 0 0 0 1",                                             # non-finite
    "[[1, 0], [0, 1]]",                                                              # 2x2
    '{"matrix": "identity"}',
    "{broken json",
])
def test_non_rigid_or_malformed_transform_refused(tmp_path, content):
    p = tmp_path / "t.json"
    p.write_text(content)
    with pytest.raises(InputError) as e:
        load_transform(p)
    assert e.value.code == "bad_transform"


def test_missing_transform_file(tmp_path):
    with pytest.raises(InputError) as e:
        load_transform(tmp_path / "none.json")
    assert e.value.code == "missing_file"


# --------------------------------------------------------------------------- writing


def test_write_points_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, size=(500, 3))
    cols = rng.uniform(0, 1, size=(500, 3))
    ids = rng.integers(-5, 1000, size=500)
    p = tmp_path / "sub" / "out.ply"
    write_points_ply(p, pts, cols, extra={"objectId": ids})
    raw = p.read_bytes()
    header = raw[:raw.index(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in header
    for line in ("element vertex 500", "property float x", "property float y", "property float z",
                 "property uchar red", "property uchar green", "property uchar blue", "property int objectId"):
        assert line in header
    v = PlyData.read(str(p))["vertex"].data
    assert np.allclose(np.stack([v["x"], v["y"], v["z"]], 1), pts.astype(np.float32))
    assert np.array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), np.round(cols * 255).astype(np.uint8))
    assert np.array_equal(v["objectId"], ids)
    assert np.allclose(read_points_ply(p), pts, atol=1e-6)
    # 500 vertices x (3 float + 3 uchar + 1 int) bytes after the header
    assert len(raw) - (raw.index(b"end_header\n") + len(b"end_header\n")) == 500 * (12 + 3 + 4)
    assert not list(p.parent.glob("*.tmp"))
    # without colour; and what we write loads back as a scan
    q = tmp_path / "plain.ply"
    write_points_ply(q, pts)
    assert "red" not in q.read_bytes()[:400].decode(errors="replace")
    scan = load_scan(q, InputConfig(sample_spacing=0.001))
    assert scan.num_points == 500 and scan.colors is None
