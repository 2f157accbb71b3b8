"""Reading scans and transforms, writing point files.

Scans: triangle meshes (PLY, OBJ, GLB/glTF, OFF) and point clouds (PLY without faces,
PCD, XYZ/TXT, NPY of shape N x 3 or N x 6), colour where present, metres. A mesh's
working points are an area-weighted random sample of its surface at
``InputConfig.sample_spacing`` (seeded: the same file gives the same points); a point
cloud denser than that spacing is thinned on a voxel grid of that size.

Every problem with an input raises :class:`~pipeline.errors.InputError` whose message
names the file and the problem in one line.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
from plyfile import PlyData, PlyElement

from .config import InputConfig
from .errors import InputError
from .scan import Scan

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

MESH_SUFFIXES = {".ply", ".obj", ".glb", ".gltf", ".off"}
CLOUD_SUFFIXES = {".pcd", ".xyz", ".txt", ".npy"}
MIN_POINTS = 100
MAX_EXTENT_M = 1000.0


def load_scan(path: str | Path, config: InputConfig | None = None, role: str = "scan") -> Scan:
    """Read a mesh or point cloud file into a :class:`~pipeline.scan.Scan`.

    Parameters
    ----------
    path : file path; the format is taken from the suffix.
    config : sampling settings (``sample_spacing`` in m, ``max_points``).
    role : word used in error messages ("reference", "rescan").
    """
    config = config or InputConfig()
    path = Path(path)
    if not path.exists():
        raise InputError(f"{role}: file not found: {path}", "missing_file")
    if not path.is_file():
        raise InputError(f"{role}: not a file: {path}", "missing_file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES | CLOUD_SUFFIXES:
        raise InputError(f"{role}: unknown format {suffix or '(no suffix)'!r} of {path.name} "
                         f"(expected one of {', '.join(sorted(MESH_SUFFIXES | CLOUD_SUFFIXES))})",
                         "unknown_format")
    _check_content(path, suffix, role)
    try:
        if suffix == ".ply":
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
    return scan_from_arrays(vertices, colors, triangles, config, role=f"{role} {path.name}")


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
              b"\x93NUMPY": "a NumPy .npy array", b"glTF": "a binary glTF (.glb)", b"ply": "a PLY file"}
EXPECTED_START = {".ply": b"ply", ".npy": b"\x93NUMPY", ".glb": b"glTF"}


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
    """Apply a 4x4 transform to (N, 3) points (einsum: a (N, 3) x (3, 3) matmul goes through
    BLAS and is several times slower here)."""
    return np.einsum("ij,nj->ni", m[:3, :3], points) + m[:3, 3]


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
