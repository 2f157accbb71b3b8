"""Viewpoints: reading poses, and generating them when none are given.

A :class:`Camera` is a pinhole camera in the OpenCV convention (x right, y down, z
forward) with a camera-to-world 4x4 pose. Poses come from

- the poses JSON (``{"intrinsics": {...}, "convention": "opencv"|"opengl", "frames": [...]}``,
  row-major ``camera_to_world``, optional per-frame ``intrinsics``), or
- a 3RScan scene folder (``sequence/frame-*.pose.txt`` and ``sequence/_info.txt``).

Without poses, :func:`generate_views` places cameras so that the whole scene is seen:
positions on a horizontal grid (``grid_spacing``) over the scene's x-y bounding box at
``camera_height`` above its lowest point (z is up), positions closer than
``min_clearance`` to the scan dropped (inside furniture or walls), and from each position
``yaw_steps`` directions at each pitch of ``pitch_deg``. When the scene is too small to
stand in (an object scan), cameras on a ring around it look at its centre instead.
:func:`coverage` measures the share of the scan the views see; the pipeline records it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .config import ViewsConfig
from .errors import InputError
from .io import transform_points

_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Camera:
    """Pinhole camera; ``camera_to_world`` (4, 4) in the OpenCV convention; lengths in px."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera_to_world: np.ndarray

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def center(self) -> np.ndarray:
        return self.camera_to_world[:3, 3]

    def scaled(self, s: float) -> "Camera":
        """The same camera at ``s`` times the resolution (pixel centres kept consistent)."""
        if s == 1.0:
            return self
        w, h = max(1, int(round(self.width * s))), max(1, int(round(self.height * s)))
        sx, sy = w / self.width, h / self.height
        return replace(self, width=w, height=h, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)


def _intrinsics(d, where: str) -> dict:
    try:
        out = {k: float(d[k]) for k in ("width", "height", "fx", "fy", "cx", "cy")}
    except (KeyError, TypeError, ValueError):
        raise InputError(f"poses: {where} intrinsics need width, height, fx, fy, cx, cy as numbers",
                         "bad_poses") from None
    if not all(np.isfinite(list(out.values()))) or out["width"] < 1 or out["height"] < 1 \
            or out["fx"] <= 0 or out["fy"] <= 0:
        raise InputError(f"poses: {where} intrinsics must be finite with positive size and focal length",
                         "bad_poses")
    if out["width"] * out["height"] > 4096 * 4096:
        raise InputError(f"poses: {where} image size {int(out['width'])}x{int(out['height'])} is too large",
                         "bad_poses")
    out["width"], out["height"] = int(out["width"]), int(out["height"])
    return out


def _pose_matrix(m, where: str) -> np.ndarray:
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"poses: {where} camera_to_world is not a 4x4 matrix of numbers", "bad_poses") from None
    if a.shape != (4, 4):
        raise InputError(f"poses: {where} camera_to_world must be 4x4, got shape {a.shape}", "bad_poses")
    if not np.isfinite(a).all():
        raise InputError(f"poses: {where} camera_to_world has non-finite values", "bad_poses")
    r = a[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-3) or np.linalg.det(r) < 0:
        raise InputError(f"poses: {where} camera_to_world rotation is not orthonormal", "bad_poses")
    return a


def parse_poses(obj) -> list[Camera]:
    """Cameras from the poses JSON object (see module docstring)."""
    if not isinstance(obj, dict) or not isinstance(obj.get("frames"), list):
        raise InputError("poses: expected an object with a 'frames' list", "bad_poses")
    conv = obj.get("convention", "opencv")
    if conv not in ("opencv", "opengl"):
        raise InputError(f"poses: convention must be 'opencv' or 'opengl', not {conv!r}", "bad_poses")
    default = _intrinsics(obj["intrinsics"], "top-level") if "intrinsics" in obj else None
    if not obj["frames"]:
        raise InputError("poses: 'frames' is empty", "bad_poses")
    cams = []
    for i, fr in enumerate(obj["frames"]):
        if not isinstance(fr, dict) or "camera_to_world" not in fr:
            raise InputError(f"poses: frame {i} lacks camera_to_world", "bad_poses")
        intr = _intrinsics(fr["intrinsics"], f"frame {i}") if "intrinsics" in fr else default
        if intr is None:
            raise InputError(f"poses: frame {i} has no intrinsics (none at top level either)", "bad_poses")
        m = _pose_matrix(fr["camera_to_world"], f"frame {i}")
        if conv == "opengl":
            m = m @ _OPENGL_TO_OPENCV
        cams.append(Camera(camera_to_world=m, **intr))
    return cams


def load_poses(path: str | Path) -> list[Camera]:
    """Cameras from a poses JSON file or a 3RScan scene folder."""
    path = Path(path)
    if path.is_dir():
        return load_3rscan_sequence(path)
    if not path.is_file():
        raise InputError(f"poses: file not found: {path}", "missing_file")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"poses: {path.name} is not valid JSON ({exc.__class__.__name__}: "
                         f"{str(exc).splitlines()[0]})", "bad_poses") from None
    return parse_poses(obj)


def load_3rscan_sequence(folder: str | Path) -> list[Camera]:
    """Cameras of a 3RScan scene folder: ``sequence/_info.txt`` and ``frame-*.pose.txt``."""
    folder = Path(folder)
    seq = folder / "sequence" if (folder / "sequence").is_dir() else folder
    info_path = seq / "_info.txt"
    if not info_path.is_file():
        raise InputError(f"poses: {folder} is neither a poses JSON nor a 3RScan folder (no sequence/_info.txt)",
                         "bad_poses")
    info = {}
    for line in info_path.read_text(errors="replace").splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            info[k.strip()] = v.strip()
    try:
        k = [float(x) for x in info["m_calibrationColorIntrinsic"].split()]
        w, h = int(info["m_colorWidth"]), int(info["m_colorHeight"])
        fx, cx, fy, cy = k[0], k[2], k[5], k[6]
    except (KeyError, ValueError, IndexError):
        raise InputError(f"poses: {info_path} lacks m_calibrationColorIntrinsic / m_colorWidth / m_colorHeight",
                         "bad_poses") from None
    intr = _intrinsics(dict(width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy), info_path.name)
    files = sorted(seq.glob("frame-*.pose.txt"), key=lambda p: int(re.findall(r"\d+", p.name)[0]))
    if not files:
        raise InputError(f"poses: no frame-*.pose.txt in {seq}", "bad_poses")
    cams = []
    for f in files:
        try:
            m = np.loadtxt(f, dtype=np.float64).reshape(4, 4)
        except ValueError:
            raise InputError(f"poses: {f.name} is not 16 numbers", "bad_poses") from None
        cams.append(Camera(camera_to_world=_pose_matrix(m, f.name), **intr))
    return cams


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world (4, 4) at ``eye`` looking at ``target`` with world ``up``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    if abs(np.dot(z, up)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def generate_views(points: np.ndarray, config: ViewsConfig | None = None) -> list[Camera]:
    """Cameras that cover a z-up scene given by its (N, 3) points (see module docstring)."""
    config = config or ViewsConfig()
    lo, hi = points.min(axis=0), points.max(axis=0)
    f = 0.5 * config.width / np.tan(np.radians(config.fov_deg) / 2)
    intr = dict(width=config.width, height=config.height, fx=f, fy=f,
                cx=(config.width - 1) / 2, cy=(config.height - 1) / 2)
    tree = cKDTree(points)
    eyes = []
    size = hi[:2] - lo[:2]
    if min(size) >= 2 * config.min_clearance + 0.5 and hi[2] - lo[2] > 0.5:
        nx = max(1, int(np.ceil(size[0] / config.grid_spacing)))
        ny = max(1, int(np.ceil(size[1] / config.grid_spacing)))
        xs = lo[0] + (np.arange(nx) + 0.5) * size[0] / nx
        ys = lo[1] + (np.arange(ny) + 0.5) * size[1] / ny
        z = min(lo[2] + config.camera_height, hi[2] - 0.1)
        grid = np.array([(x, y, z) for x in xs for y in ys])
        d, _ = tree.query(grid)
        eyes = list(grid[d >= config.min_clearance])
    cams: list[Camera] = []
    if eyes:
        for eye in eyes:
            for pitch in config.pitch_deg:
                for k in range(config.yaw_steps):
                    yaw = 2 * np.pi * k / config.yaw_steps
                    p = np.radians(pitch)
                    direction = np.array([np.cos(yaw) * np.cos(p), np.sin(yaw) * np.cos(p), np.sin(p)])
                    cams.append(Camera(camera_to_world=look_at(eye, eye + direction), **intr))
    else:  # object-sized scene: a ring of cameras around it looking at its centre
        centre = (lo + hi) / 2
        radius = max(float(np.linalg.norm(hi - lo)), 0.5)
        n = max(config.yaw_steps, 8)
        for pitch in (20.0, 45.0):
            for k in range(n):
                yaw = 2 * np.pi * k / n
                p = np.radians(pitch)
                eye = centre + radius * np.array([np.cos(yaw) * np.cos(p), np.sin(yaw) * np.cos(p), np.sin(p)])
                cams.append(Camera(camera_to_world=look_at(eye, centre), **intr))
    if len(cams) > config.max_views:
        idx = np.round(np.linspace(0, len(cams) - 1, config.max_views)).astype(int)
        cams = [cams[i] for i in idx]
    return cams


def project(points: np.ndarray, cam: Camera):
    """Project (N, 3) world points: returns u, v (px, float), z (m, along the optical axis)."""
    pc = transform_points(np.linalg.inv(cam.camera_to_world), points)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * pc[:, 0] / z + cam.cx
        v = cam.fy * pc[:, 1] / z + cam.cy
    return u, v, z


def backproject(depth: np.ndarray, cam: Camera, mask: np.ndarray | None = None) -> np.ndarray:
    """World points (M, 3) of the pixels of ``depth`` (H, W, m along the optical axis) where
    ``mask`` (H, W) is true: X = R (K^-1 [u v 1]^T d) + t for camera_to_world [R|t]
    (equivalently the paper's R^T (K^-1 [x y 1]^T D - Tr) for P = K[R|Tr] world-to-camera)."""
    if mask is None:
        mask = np.isfinite(depth)
    v, u = np.nonzero(mask)
    d = depth[v, u]
    pc = np.stack([(u - cam.cx) / cam.fx * d, (v - cam.cy) / cam.fy * d, d], axis=1)
    return transform_points(cam.camera_to_world, pc)
