"""Reading scans and transforms, writing point files.

Scans: triangle meshes (PLY, OBJ, GLB/glTF, OFF) and point clouds (PLY without faces,
PCD, XYZ/TXT, NPY of shape N x 3 or N x 6, E57 with one or several scans, LAS/LAZ), colour
where present, metres; or a folder of RGB-D frames (``pipeline/rgbd.py``), fused by TSDF into
a mesh whose cameras serve as the views. A mesh's
working points are an area-weighted random sample of its surface at
``InputConfig.sample_spacing`` (seeded: the same file gives the same points); a point
cloud denser than that spacing is thinned on a voxel grid of that size.

Every problem with an input raises :class:`~pipeline.errors.InputError` whose message
names the file and the problem in one line.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
from plyfile import PlyData, PlyElement

from .config import InputConfig
from .errors import InputError
from .scan import Scan

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

MESH_SUFFIXES = {".ply", ".obj", ".glb", ".gltf", ".off"}
CLOUD_SUFFIXES = {".pcd", ".xyz", ".txt", ".npy", ".e57", ".las", ".laz"}
MIN_POINTS = 100
MAX_EXTENT_M = 1000.0


def load_scan(path: str | Path, config: InputConfig | None = None, role: str = "scan") -> Scan:
    """Read a mesh or point cloud file, or an RGB-D frame folder, into a :class:`~pipeline.scan.Scan`.

    Parameters
    ----------
    path : file path, the format taken from the suffix; or a folder of RGB-D frames
        (:func:`pipeline.rgbd.load_rgbd_folder`, layout recognised by its file names).
    config : sampling settings (``sample_spacing`` in m, ``max_points``), the E57 scan to take
        (``e57_scan``) and the TSDF fusion of RGB-D folders (``rgbd``).
    role : word used in error messages ("reference", "rescan").

    The scan's ``source`` says what the reader did (``format``, and for E57 the scans merged
    or chosen and the points read, for LAS/LAZ the version, point format, scale and offset).
    """
    config = config or InputConfig()
    path = Path(path)
    if not path.exists():
        raise InputError(f"{role}: file not found: {path}", "missing_file")
    if path.is_dir():
        from .rgbd import load_rgbd_folder
        return load_rgbd_folder(path, config, role=f"{role} {path.name}")
    if not path.is_file():
        raise InputError(f"{role}: not a file: {path}", "missing_file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES | CLOUD_SUFFIXES:
        raise InputError(f"{role}: unknown format {suffix or '(no suffix)'!r} of {path.name} "
                         f"(expected one of {', '.join(sorted(MESH_SUFFIXES | CLOUD_SUFFIXES))})",
                         "unknown_format")
    _check_content(path, suffix, role)
    source = {"format": suffix[1:]}
    try:
        if suffix == ".e57":
            vertices, colors, triangles, source = _read_e57(path, config.e57_scan)
        elif suffix in (".las", ".laz"):
            vertices, colors, triangles, source = _read_las(path)
        elif suffix == ".ply":
            vertices, colors, triangles = _read_ply(path)
        elif suffix in {".obj", ".glb", ".gltf", ".off"}:
            vertices, colors, triangles = _read_o3d_mesh(path)
        elif suffix == ".pcd":
            vertices, colors, triangles = _read_pcd(path)
        elif suffix == ".npy":
            vertices, colors, triangles = _read_npy(path)
        else:
            vertices, colors, triangles = _read_text(path)
    except InputError:
        raise
    except Exception as exc:  # the reader's own message is the useful part
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{role}: cannot read {path.name}: {first}", "unreadable_file") from None
    scan = scan_from_arrays(vertices, colors, triangles, config, role=f"{role} {path.name}")
    return replace(scan, source=source)


def scan_from_arrays(vertices: np.ndarray, colors: np.ndarray | None, triangles: np.ndarray | None,
                     config: InputConfig | None = None, role: str = "scan") -> Scan:
    """Validate arrays and build a :class:`Scan` (mesh when ``triangles`` has rows).

    vertices (V, 3) m; colors (V, 3) in [0, 1] or None; triangles (F, 3) int or None.
    """
    config = config or InputConfig()
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise InputError(f"{role}: empty geometry (no points)", "empty_geometry")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise InputError(f"{role}: {bad} point(s) with non-finite coordinates", "non_finite")
    extent = float(np.max(vertices.max(axis=0) - vertices.min(axis=0)))
    if extent > MAX_EXTENT_M:
        raise InputError(f"{role}: scene extent {extent:.0f} m is larger than 1 km "
                         "(units must be metres)", "scene_too_large")
    if colors is not None:
        colors = np.clip(np.asarray(colors, dtype=np.float64), 0.0, 1.0)
    if triangles is not None and len(triangles) > 0:
        triangles = np.asarray(triangles, dtype=np.int64)
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise InputError(f"{role}: triangle indices out of range", "unreadable_file")
        points, pcolors, normals = sample_surface(vertices, triangles, colors, config.sample_spacing,
                                                  config.max_points)
        if len(points) < MIN_POINTS:
            raise InputError(f"{role}: mesh surface too small: {len(points)} sample points "
                             f"(< {MIN_POINTS}) at {config.sample_spacing} m spacing", "too_few_points")
        return Scan(points, pcolors, normals, vertices, triangles.astype(np.int32), "mesh",
                    float(config.sample_spacing))
    if len(vertices) < MIN_POINTS:
        raise InputError(f"{role}: only {len(vertices)} points (< {MIN_POINTS})", "too_few_points")
    points, colors = thin_points(vertices, colors, config.sample_spacing)
    if len(points) > config.max_points:
        raise InputError(f"{role}: {len(points)} points after thinning exceed max_points="
                         f"{config.max_points}", "too_many_points")
    spacing = max(point_spacing(points), 1e-4)
    return Scan(points, colors, None, None, None, "points", spacing)


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None,
                   spacing: float, max_points: int, seed: int = 0):
    """Area-weighted uniform sample of a mesh surface.

    Returns points (N, 3), colours (N, 3) or None (barycentric blend of vertex colours),
    normals (N, 3) (face normals); N = area / spacing^2, capped at ``max_points``.
    """
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    keep = double_area > 1e-12
    if not keep.any():
        return np.zeros((0, 3)), None, None
    tri, a, b, c, cross, double_area = triangles[keep], a[keep], b[keep], c[keep], cross[keep], double_area[keep]
    total = 0.5 * double_area.sum()
    n = int(min(max_points, max(1, round(total / spacing ** 2))))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(tri), size=n, p=double_area / double_area.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    wa, wb, wc = 1 - r1, r1 * (1 - r2), r1 * r2
    pts = wa[:, None] * a[face] + wb[:, None] * b[face] + wc[:, None] * c[face]
    normals = cross[face] / double_area[face, None]
    cols = None
    if colors is not None:
        cv = colors[tri[face]]
        cols = wa[:, None] * cv[:, 0] + wb[:, None] * cv[:, 1] + wc[:, None] * cv[:, 2]
    return pts, cols, normals


def thin_points(points: np.ndarray, colors: np.ndarray | None, voxel: float):
    """Average points (and colours) per voxel of size ``voxel`` (m); (N,3) -> (M,3), M <= N."""
    key = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    if len(counts) == len(points):
        return points, colors

    def mean(values):
        return np.stack([np.bincount(inverse, weights=values[:, i], minlength=len(counts))
                         for i in range(values.shape[1])], axis=1) / counts[:, None]
    return mean(points), (mean(colors) if colors is not None else None)


def point_spacing(points: np.ndarray) -> float:
    """Typical spacing (m) of (N, 3) surface samples: sqrt(surface area per point), from the
    local density (see :func:`pipeline.supervoxels.estimate_spacing`)."""
    from .supervoxels import estimate_spacing
    return float(estimate_spacing(points))


# what a file that is no scan often is, by its first bytes
SIGNATURES = {b"\x89PNG": "a PNG image", b"\xff\xd8\xff": "a JPEG image", b"GIF8": "a GIF image",
              b"%PDF": "a PDF document", b"PK\x03\x04": "a zip archive", b"\x1f\x8b": "a gzip file",
              b"\x93NUMPY": "a NumPy .npy array", b"glTF": "a binary glTF (.glb)", b"ply": "a PLY file",
              b"ASTM-E57": "an E57 file", b"LASF": "a LAS/LAZ file"}
EXPECTED_START = {".ply": b"ply", ".npy": b"\x93NUMPY", ".glb": b"glTF", ".e57": b"ASTM-E57", ".las": b"LASF",
                  ".laz": b"LASF"}


def _check_content(path: Path, suffix: str, role: str) -> None:
    """An :class:`InputError` naming the file when its first bytes say it is not what its suffix
    claims (a PNG renamed .ply), before any reader sees it."""
    with open(path, "rb") as f:
        head = f.read(16)
    found = next((what for sig, what in SIGNATURES.items() if head.startswith(sig)), None)
    want = EXPECTED_START.get(suffix)
    if want is not None and head.startswith(want):
        return
    if want is None and (found is None or found == "a PLY file"):
        return   # text formats (OBJ, OFF, PCD, XYZ/TXT, glTF) are left to their readers
    if not head:
        raise InputError(f"{role}: {path.name} is empty (0 bytes)", "empty_geometry")
    what = found or f"not a {suffix[1:].upper()} file (it does not start with {want.decode('latin-1')!r})"
    if found:
        what = f"{found}, not a {suffix} scan"
    raise InputError(f"{role}: {path.name} is {what}", "unreadable_file")


def _colors_from_fields(data, names) -> np.ndarray | None:
    for trio in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(t in names for t in trio):
            c = np.stack([np.asarray(data[t], dtype=np.float64) for t in trio], axis=1)
            return c / 255.0 if c.max(initial=0) > 1.0 else c
    return None


def _read_e57(path: Path, choose: int | None):
    """E57 (ASTM E2807) with pye57: every scan's points (cartesian, or spherical converted), each
    placed in the file's frame by its pose (rotation quaternion and translation), invalid points
    dropped; all scans merged (``choose`` None) or scan ``choose`` alone. Returns vertices (N, 3) m,
    colours (N, 3) in [0, 1] by each scan's colorLimits (or None unless every scan has colour),
    no triangles, and the source record."""
    import pye57
    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path.name}: not a readable E57 file ({msg})", "unreadable_file") from None
    try:
        n = e57.scan_count
        if n == 0:
            raise InputError(f"{path.name}: E57 without points (it holds no scan)", "empty_geometry")
        if choose is not None and choose >= n:
            raise InputError(f"{path.name}: E57 scan {choose} asked (input.e57_scan / --e57-scan) but the file holds "
                             f"{n} scan(s), 0..{n - 1}", "bad_config")
        which = list(range(n)) if choose is None else [choose]
        parts, cols, counts = [], [], []
        for i in which:
            header = e57.get_header(i)
            fields = set(header.point_fields)
            has_color = {"colorRed", "colorGreen", "colorBlue"} <= fields
            data = e57.read_scan(i, colors=has_color, ignore_missing_fields=True, transform=True)
            xyz = np.stack([np.asarray(data[k], dtype=np.float64) for k in ("cartesianX", "cartesianY", "cartesianZ")],
                           axis=1)
            parts.append(xyz)
            counts.append(len(xyz))
            if has_color:
                c = np.stack([np.asarray(data[k], dtype=np.float64) for k in ("colorRed", "colorGreen", "colorBlue")],
                             axis=1)
                lo, hi = np.zeros(3), np.full(3, 255.0 if c.max(initial=0) <= 255 else 65535.0)
                try:
                    limits = header["colorLimits"]
                    lo = np.array([limits[f"color{k}Minimum"].value() for k in ("Red", "Green", "Blue")], float)
                    hi = np.array([limits[f"color{k}Maximum"].value() for k in ("Red", "Green", "Blue")], float)
                except Exception:   # no colorLimits: 8 bit unless the values say otherwise
                    pass
                cols.append((c - lo) / np.maximum(hi - lo, 1e-12))
            else:
                cols.append(None)
    finally:
        e57.close()
    vertices = np.concatenate(parts) if parts else np.zeros((0, 3))
    if len(vertices) == 0:
        raise InputError(f"{path.name}: E57 without points (its {len(which)} scan(s) hold no valid point)",
                         "empty_geometry")
    colors = np.concatenate(cols) if all(c is not None for c in cols) else None
    source = {"format": "e57", "scans": n, "points_read": int(len(vertices)), "points_per_scan": counts}
    if choose is None:
        source["scans_merged"] = which
    else:
        source["scan_chosen"] = choose
    return vertices, colors, None, source


def _read_las(path: Path):
    """LAS 1.0-1.4 / LAZ (laspy, LAZ decompressed by lazrs): coordinates X * scale + offset per
    axis from the header (float64, metres expected), colour from the red/green/blue fields of the
    point formats that have them, 16 bit by the specification (divided by 65535; files whose
    values stay within 0-255, written 8 bit as some tools do, divided by 255). Returns vertices
    (N, 3), colours (N, 3) in [0, 1] or None, no triangles, and the source record."""
    import laspy
    try:
        las = laspy.read(str(path))
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path.name}: not a readable LAS/LAZ file ({msg})", "unreadable_file") from None
    h = las.header
    if len(las.points) == 0:
        raise InputError(f"{path.name}: LAS without points (the header says {h.point_count})", "empty_geometry")
    vertices = np.stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                         np.asarray(las.z, dtype=np.float64)], axis=1)
    names = set(las.point_format.dimension_names)
    colors = None
    if {"red", "green", "blue"} <= names:
        c = np.stack([np.asarray(las[k], dtype=np.float64) for k in ("red", "green", "blue")], axis=1)
        colors = c / (255.0 if c.max(initial=0) <= 255 else 65535.0)
    source = {"format": "laz" if h.are_points_compressed else "las", "version": f"{h.version.major}.{h.version.minor}",
              "point_format": int(las.point_format.id), "points_read": int(len(vertices)),
              "scale": [float(v) for v in h.scales], "offset": [float(v) for v in h.offsets]}
    return vertices, colors, None, source


def _read_ply(path: Path):
    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise InputError(f"{path.name}: PLY without a vertex element", "empty_geometry")
    v = ply["vertex"].data
    names = v.dtype.names or ()
    if not all(k in names for k in ("x", "y", "z")):
        raise InputError(f"{path.name}: PLY vertices lack x, y, z", "unreadable_file")
    vertices = np.stack([np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
    colors = _colors_from_fields(v, names)
    triangles = None
    if "face" in ply and ply["face"].count > 0:
        fdata = ply["face"].data
        key = "vertex_indices" if "vertex_indices" in fdata.dtype.names else fdata.dtype.names[0]
        faces = fdata[key]
        lengths = np.fromiter((len(f) for f in faces), dtype=np.int64, count=len(faces))
        tris = []
        if (lengths == 3).all():
            triangles = np.stack(faces).astype(np.int64)
        else:  # fan-triangulate polygons
            for f in faces:
                f = np.asarray(f, dtype=np.int64)
                for i in range(1, len(f) - 1):
                    tris.append((f[0], f[i], f[i + 1]))
            triangles = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    return vertices, colors, triangles


def _read_o3d_mesh(path: Path):
    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices)
    if len(vertices) == 0:
        raise InputError(f"{path.name}: no geometry could be read (empty or unreadable)", "empty_geometry")
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    triangles = np.asarray(mesh.triangles) if mesh.has_triangles() else None
    return vertices, colors, triangles


def _read_pcd(path: Path):
    pcd = o3d.io.read_point_cloud(str(path), format="pcd")
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise InputError(f"{path.name}: no points could be read (empty or unreadable)", "empty_geometry")
    return pts, (np.asarray(pcd.colors) if pcd.has_colors() else None), None


def _split_columns(arr: np.ndarray, name: str):
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise InputError(f"{name}: expected N x 3 or N x 6 values, got shape {arr.shape}", "unreadable_file")
    colors = None
    if arr.shape[1] == 6:
        colors = arr[:, 3:6].astype(np.float64)
        if colors.max(initial=0) > 1.0:
            colors = colors / 255.0
    return arr[:, :3].astype(np.float64), colors, None


def _read_npy(path: Path):
    arr = np.load(path, allow_pickle=False)
    if arr.dtype.names:  # structured array with x y z (and maybe colour)
        names = arr.dtype.names
        if not all(k in names for k in ("x", "y", "z")):
            raise InputError(f"{path.name}: structured array lacks x, y, z", "unreadable_file")
        pts = np.stack([arr[k].astype(np.float64) for k in ("x", "y", "z")], axis=1)
        return pts, _colors_from_fields(arr, names), None
    return _split_columns(np.asarray(arr, dtype=np.float64), path.name)


def _read_text(path: Path):
    arr = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    if arr.size == 0:
        raise InputError(f"{path.name}: empty geometry (no points)", "empty_geometry")
    return _split_columns(arr, path.name)


class FrameViews(list):
    """Cameras of the RGB-D frames a scan was fused from; ``source`` says whose (result.json
    ``inputs.poses``: ``reference_frames`` or ``rescan_frames``)."""

    def __init__(self, cameras, source: str):
        super().__init__(cameras)
        self.source = source


def frame_views(reference: Scan, rescan: Scan, rescan_to_reference: np.ndarray) -> FrameViews | None:
    """The views of a pair with an RGB-D folder among its inputs: the reference's frames (in its
    frame already), else the rescan's carried into the reference's frame by ``rescan_to_reference``
    (4x4, what the alignment applied); None when neither scan came from frames."""
    if reference.cameras:
        return FrameViews(reference.cameras, "reference_frames")
    if rescan.cameras:
        m = np.asarray(rescan_to_reference, dtype=np.float64)
        return FrameViews([replace(c, camera_to_world=m @ c.camera_to_world) for c in rescan.cameras],
                          "rescan_frames")
    return None


def load_transform(path: str | Path) -> np.ndarray:
    """A 4x4 rigid transform from JSON (a 4x4 list, or {"matrix": ...}) or whitespace text (16 numbers)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"rescan-to-reference: file not found: {path}", "missing_file")
    text = path.read_text(encoding="utf-8", errors="replace").strip()
    try:
        if text.startswith("{") or text.startswith("["):
            obj = json.loads(text)
            if isinstance(obj, dict):
                obj = obj.get("matrix", obj.get("transform"))
            m = np.asarray(obj, dtype=np.float64)
        else:
            m = np.asarray(text.split(), dtype=np.float64)
        m = m.reshape(4, 4)
    except Exception:
        raise InputError(f"rescan-to-reference: {path.name} is not a 4x4 matrix "
                         "(JSON list of lists or 16 numbers)", "bad_transform") from None
    return validate_rigid(m, "rescan-to-reference")


def validate_rigid(m: np.ndarray, what: str, tol: float = 1e-3) -> np.ndarray:
    """Check a 4x4 matrix is finite and rigid (orthonormal rotation, det +1, last row 0 0 0 1)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InputError(f"{what}: not a finite 4x4 matrix", "bad_transform")
    r = m[:3, :3]
    if (not np.allclose(r @ r.T, np.eye(3), atol=tol) or np.linalg.det(r) < 0
            or not np.allclose(m[3], [0, 0, 0, 1], atol=tol)):
        raise InputError(f"{what}: not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)",
                         "bad_transform")
    if np.abs(m[:3, 3]).max() > MAX_EXTENT_M:
        raise InputError(f"{what}: translation larger than 1 km", "bad_transform")
    return m


def transform_points(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points: (N, 3) m.

    One matrix product, then the translation added column by column in place: broadcasting an
    (N, 3) + (3,) addition (or an einsum) runs a 3-long inner loop and took 3-9 times as long
    on 100k points on the 2-core development machine."""
    out = np.asarray(points, dtype=np.float64) @ np.asarray(m[:3, :3], dtype=np.float64).T
    for i in range(3):
        out[:, i] += m[i, 3]
    return out


def write_points_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
                     extra: dict[str, np.ndarray] | None = None) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue (colours in [0, 1]), extra int
    properties (name -> (N,) array). Written to a temp file, then renamed (atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name in extra or {}:
        fields.append((name, "<i4"))
    arr = np.empty(len(points), dtype=fields)
    for i, k in enumerate("xyz"):
        arr[k] = points[:, i]
    if colors is not None:
        c = np.clip(np.round(np.asarray(colors) * 255), 0, 255).astype(np.uint8)
        arr["red"], arr["green"], arr["blue"] = c[:, 0], c[:, 1], c[:, 2]
    for name, values in (extra or {}).items():
        arr[name] = values
    tmp = path.with_name(path.name + ".tmp")
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(tmp))
    tmp.replace(path)


def read_points_ply(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY file's vertex element."""
    v = PlyData.read(str(path))["vertex"].data
    return np.stack([np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
