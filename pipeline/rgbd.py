"""RGB-D frame folders: colour, depth and a camera-to-world pose per frame, and the intrinsics,
fused by TSDF into a mesh whose cameras then serve as the views.

Layouts, recognised by the names of the files in the folder (one top-level folder, as zip
archives often have, is looked through; ``__MACOSX/`` and dot files are ignored):

``7scenes``
    ``frame-NNNNNN.color.(jpg|png)``, ``frame-NNNNNN.depth.png`` (16 bit), ``frame-NNNNNN.pose.txt``
    (4x4 camera-to-world, row-major), in the folder or in one sub-folder (``seq-01/``, ``frames/``),
    and ``camera-intrinsics.txt`` (the 3x3 K) beside the frames or in the folder above them (as
    tsdf-fusion's copy of 7-Scenes has it). Depth in millimetres; 65535 (no reading) lies beyond
    ``depth_trunc``.
``3rscan``
    ``sequence/_info.txt`` (``m_calibrationDepthIntrinsic``, ``m_depthWidth``, ``m_depthHeight``,
    ``m_depthShift``, and the colour ones) with ``frame-NNNNNN.color.jpg``, ``frame-NNNNNN.depth.pgm``
    and ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world) beside it. Colour is resized to the depth
    image's size for the fusion; the views use the colour camera (as ``--poses`` of a 3RScan folder).
``generic``
    ``intrinsics.json`` (``{"width", "height", "fx", "fy", "cx", "cy"}`` of the depth image, optional
    ``"depth_scale"``: units per metre, default 1000, and ``"convention"``: ``"opencv"`` (default) or
    ``"opengl"`` for the poses), ``color/NAME.(jpg|png)``, ``depth/NAME.png`` (16 bit, 0 = no reading)
    and ``pose/NAME.txt`` (4x4 camera-to-world, row-major), matched by NAME.

Every frame needs all three files: a depth image without a pose (or the other way round), a
missing colour image or missing intrinsics is an :class:`~pipeline.errors.InputError` naming it.

:func:`find_layout` works on file names alone (the standard library only: the service checks an
uploaded zip with it before queuing a job); :func:`load_rgbd_folder` reads and fuses (Open3D).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Iterable

from .config import InputConfig, RGBDConfig
from .errors import InputError

LAYOUTS = ("7scenes", "3rscan", "generic")
_FRAME = re.compile(r"^frame-(\d+)\.(color|depth|pose)\.(jpg|jpeg|png|pgm|txt)$", re.I)
_IMAGE = (".jpg", ".jpeg", ".png")


@dataclass
class Layout:
    """What :func:`find_layout` found: ``kind`` (one of :data:`LAYOUTS`), the intrinsics file and
    the frames ``(name, color, depth, pose)`` in order, every path relative to the folder."""

    kind: str
    intrinsics: str
    frames: list[tuple[str, str, str, str]] = field(default_factory=list)


def _ignored(parts: tuple[str, ...]) -> bool:
    return any(p.startswith(".") or p == "__MACOSX" for p in parts)


def _key(name: str):
    digits = re.findall(r"\d+", name)
    return (int(digits[-1]) if digits else -1, name)


def _match(kind: str, depth: dict, pose: dict, color: dict, where: str) -> list[tuple[str, str, str, str]]:
    """Frames of names present in all three maps; an InputError naming the first mismatch."""
    if not depth:
        raise InputError(f"no depth images in {where}", "bad_rgbd")
    if set(depth) != set(pose):
        lone = sorted(set(depth) ^ set(pose), key=_key)[0]
        what = "no pose" if lone in depth else "no depth image"
        raise InputError(f"{len(depth)} depth images but {len(pose)} poses in {where} "
                         f"(frame {lone} has {what})", "bad_rgbd")
    missing = sorted(set(depth) - set(color), key=_key)
    if missing:
        raise InputError(f"{len(missing)} frame(s) without a colour image in {where} "
                         f"(first: {missing[0]})", "bad_rgbd")
    return [(n, color[n], depth[n], pose[n]) for n in sorted(depth, key=_key)]


def find_layout(names: Iterable[str]) -> Layout:
    """The layout of a folder given by the relative posix paths of its files (module docstring)."""
    paths = [PurePosixPath(n) for n in names]
    paths = [p for p in paths if p.parts and not _ignored(p.parts)]
    tops = {p.parts[0] for p in paths}
    if len(tops) == 1 and all(len(p.parts) > 1 for p in paths):   # one top-level folder: look through it
        top = next(iter(tops))
        inner = find_layout([str(PurePosixPath(*p.parts[1:])) for p in paths])
        pre = lambda s: f"{top}/{s}"   # noqa: E731
        inner.intrinsics = pre(inner.intrinsics)
        inner.frames = [(n, pre(c), pre(d), pre(q)) for n, c, d, q in inner.frames]
        return inner
    files = {str(p) for p in paths}
    # generic: intrinsics.json + color/ depth/ pose/
    if "intrinsics.json" in files or {"color", "depth", "pose"} <= tops:
        if "intrinsics.json" not in files:
            raise InputError("no intrinsics.json beside color/, depth/ and pose/ (generic layout)", "bad_rgbd")
        sub = {k: {p.stem: str(p) for p in paths if len(p.parts) == 2 and p.parts[0] == k
                   and (p.suffix.lower() in (_IMAGE if k != "pose" else (".txt",)))}
               for k in ("color", "depth", "pose")}
        sub["depth"] = {k: v for k, v in sub["depth"].items() if v.lower().endswith(".png")}
        return Layout("generic", "intrinsics.json",
                      _match("generic", sub["depth"], sub["pose"], sub["color"], "depth/ and pose/"))
    # 3RScan / 7-Scenes: frame-N.{color,depth,pose}.* in one folder
    by_dir: dict[str, dict[str, dict[str, str]]] = {}
    for p in paths:
        m = _FRAME.match(p.name)
        if m:
            d = by_dir.setdefault(str(p.parent), {"color": {}, "depth": {}, "pose": {}})
            d[m.group(2).lower()][f"frame-{m.group(1)}"] = str(p)
    if not by_dir:
        raise InputError("not an RGB-D frame folder: no frame-N.depth.* files (7-Scenes, 3RScan) and no "
                         "intrinsics.json with color/, depth/, pose/ (generic layout)", "bad_rgbd")
    if len(by_dir) > 1:
        raise InputError(f"frames in {len(by_dir)} folders ({', '.join(sorted(by_dir)[:3])}...): give one "
                         "sequence per scan", "bad_rgbd")
    folder, maps = next(iter(by_dir.items()))
    here = PurePosixPath(folder)
    rel = (lambda n: str(here / n)) if folder != "." else (lambda n: n)   # noqa: E731
    where = folder if folder != "." else "the folder"
    if rel("_info.txt") in files:
        depth = {k: v for k, v in maps["depth"].items() if v.lower().endswith(".pgm")}
        return Layout("3rscan", rel("_info.txt"), _match("3rscan", depth, maps["pose"], maps["color"], where))
    depth = {k: v for k, v in maps["depth"].items() if v.lower().endswith(".png")}
    for cand in (rel("camera-intrinsics.txt"), str(here.parent / "camera-intrinsics.txt")):
        cand = cand[2:] if cand.startswith("./") else cand
        if cand in files:
            return Layout("7scenes", cand, _match("7scenes", depth, maps["pose"], maps["color"], where))
    if maps["depth"] and any(v.lower().endswith(".pgm") for v in maps["depth"].values()):
        raise InputError(f"frames with .pgm depth in {where} but no _info.txt beside them (3RScan layout: "
                         "the intrinsics)", "bad_rgbd")
    raise InputError(f"frames in {where} but no camera-intrinsics.txt beside them or above (7-Scenes "
                     "layout: the 3x3 intrinsics)", "bad_rgbd")


def folder_files(folder: Path) -> list[str]:
    """Relative posix paths of the files under ``folder``."""
    out = []
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out.append(p.relative_to(folder).as_posix())
    return out


# --- reading and fusing (numpy, Pillow and Open3D from here on, imported when used) -------------------


def _read_matrix(path: Path, shape: tuple[int, int], what: str):
    import numpy as np
    try:
        m = np.loadtxt(path, dtype=np.float64)
        if m.size != shape[0] * shape[1]:
            raise ValueError
        m = m.reshape(shape)
    except ValueError:
        raise InputError(f"{what} {path.name} is not {shape[0]}x{shape[1]} numbers", "bad_rgbd") from None
    if not np.isfinite(m).all():
        raise InputError(f"{what} {path.name} has non-finite values", "bad_rgbd")
    return m


def _read_image(path: Path, depth: bool):
    """(H, W) uint16 depth or (H, W, 3) uint8 colour."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(path) as im:
            im.load()
            if depth:
                if im.mode not in ("I;16", "I;16B", "I;16L", "I", "L"):
                    raise InputError(f"depth image {path.name} is {im.mode}, not 16-bit greyscale", "bad_rgbd")
                arr = np.asarray(im)
                return arr.astype(np.uint16) if arr.dtype != np.uint16 else arr
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise InputError(f"cannot read image {path.name}: {str(exc).splitlines()[0] if str(exc) else exc}",
                         "bad_rgbd") from None


def _intrinsics(folder: Path, layout: Layout, first_depth_shape):
    """(depth camera dict, view camera dict, depth_scale or None, convention)."""
    path = folder / layout.intrinsics
    h, w = first_depth_shape
    if layout.kind == "7scenes":
        k = _read_matrix(path, (3, 3), "intrinsics")
        cam = dict(width=w, height=h, fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2])
        return cam, cam, 1000.0, "opencv"
    if layout.kind == "3rscan":
        info = {}
        for line in path.read_text(errors="replace").splitlines():
            if "=" in line:
                a, b = line.split("=", 1)
                info[a.strip()] = b.strip()
        try:
            kd = [float(x) for x in info["m_calibrationDepthIntrinsic"].split()]
            kc = [float(x) for x in info["m_calibrationColorIntrinsic"].split()]
            dw, dh = int(info["m_depthWidth"]), int(info["m_depthHeight"])
            cw, ch = int(info["m_colorWidth"]), int(info["m_colorHeight"])
            shift = float(info.get("m_depthShift", 1000))
            depth_cam = dict(width=dw, height=dh, fx=kd[0], fy=kd[5], cx=kd[2], cy=kd[6])
            view_cam = dict(width=cw, height=ch, fx=kc[0], fy=kc[5], cx=kc[2], cy=kc[6])
        except (KeyError, ValueError, IndexError):
            raise InputError(f"{layout.intrinsics} lacks m_calibrationDepthIntrinsic, m_depthWidth, "
                             "m_depthHeight or the colour ones", "bad_rgbd") from None
        if (dh, dw) != (h, w):
            raise InputError(f"depth images are {w}x{h} but {layout.intrinsics} says {dw}x{dh}", "bad_rgbd")
        return depth_cam, view_cam, shift, "opencv"
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
        cam = {k: float(obj[k]) for k in ("width", "height", "fx", "fy", "cx", "cy")}
        scale = float(obj["depth_scale"]) if obj.get("depth_scale") is not None else None
        conv = obj.get("convention", "opencv")
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise InputError("intrinsics.json needs width, height, fx, fy, cx, cy as numbers", "bad_rgbd") from None
    if conv not in ("opencv", "opengl"):
        raise InputError(f"intrinsics.json convention must be 'opencv' or 'opengl', not {conv!r}", "bad_rgbd")
    cam["width"], cam["height"] = int(cam["width"]), int(cam["height"])
    if (cam["height"], cam["width"]) != (h, w):
        raise InputError(f"depth images are {w}x{h} but intrinsics.json says {cam['width']}x{cam['height']}",
                         "bad_rgbd")
    return cam, cam, scale, conv


def load_rgbd_folder(folder: str | Path, config: InputConfig | None = None, role: str = "scan"):
    """Fuse an RGB-D frame folder into a :class:`~pipeline.scan.Scan` (a mesh, metres).

    Each frame's depth (``depth_scale`` units per metre, readings beyond ``depth_trunc`` dropped)
    is integrated with its colour at its camera-to-world pose into a ``UniformTSDFVolume`` cube
    over the frames' reach (voxel ``voxel_size``, grown to keep at most ``max_resolution`` voxels
    a side; truncation ``sdf_trunc``); the mesh is extracted by marching cubes and sampled like
    any mesh (``InputConfig.sample_spacing``). The scan's ``cameras`` are up to ``max_views``
    of the frames (OpenCV convention, their own intrinsics and size), its ``source`` what was
    done: layout, frames, voxel, truncation, depth scale, mesh vertices and triangles.
    """
    try:
        return _load(Path(folder), config or InputConfig())
    except InputError as exc:   # every message names the folder's role and says it is an RGB-D folder
        raise InputError(f"{role}: RGB-D folder: {exc}", exc.code) from None


def _load(folder: Path, config: InputConfig):
    import numpy as np
    import open3d as o3d

    from .io import scan_from_arrays
    from .views import _OPENGL_TO_OPENCV, Camera, _intrinsics as check_intrinsics, _pose_matrix

    cfg: RGBDConfig = config.rgbd
    layout = find_layout(folder_files(folder))
    frames = layout.frames[::cfg.frame_step]
    if len(frames) > cfg.max_frames:
        raise InputError(f"{len(frames)} RGB-D frames exceed input.rgbd.max_frames={cfg.max_frames} "
                         "(raise it or input.rgbd.frame_step)", "too_many_frames")
    first = _read_image(folder / frames[0][2], depth=True)
    depth_cam, view_cam, layout_scale, conv = _intrinsics(folder, layout, first.shape)
    depth_cam = check_intrinsics(depth_cam, "rgbd depth")
    view_cam = check_intrinsics(view_cam, "rgbd")
    scale = cfg.depth_scale or layout_scale or 1000.0
    poses = []
    for name, _, _, pose in frames:
        m = _pose_matrix(_read_matrix(folder / pose, (4, 4), "pose"), f"{name}")
        poses.append(m @ _OPENGL_TO_OPENCV if conv == "opengl" else m)
    k = np.array([[depth_cam["fx"], 0, depth_cam["cx"]], [0, depth_cam["fy"], depth_cam["cy"]], [0, 0, 1.0]])
    kinv = np.linalg.inv(k)

    def depth_of(i: int) -> np.ndarray:
        d = first if i == 0 else _read_image(folder / frames[i][2], depth=True)
        if d.shape != first.shape:
            raise InputError(f"depth image {Path(frames[i][2]).name} is {d.shape[1]}x{d.shape[0]}, the "
                             f"first {first.shape[1]}x{first.shape[0]}", "bad_rgbd")
        return d

    # the cube: where the frames' depth readings (within depth_trunc) reach
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    ys, xs = np.mgrid[0:first.shape[0]:8, 0:first.shape[1]:8]
    rays = kinv @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    depths = []
    for i in range(len(frames)):
        d = depth_of(i)
        depths.append(d if len(frames) <= 64 else None)   # a short sequence is read once
        z = d[ys.ravel(), xs.ravel()].astype(np.float64) / scale
        ok = (z > 0) & (z <= cfg.depth_trunc)
        if ok.any():
            pw = (poses[i][:3, :3] @ (rays[:, ok] * z[ok]) + poses[i][:3, 3:4]).T
            lo, hi = np.minimum(lo, pw.min(axis=0)), np.maximum(hi, pw.max(axis=0))
    if not np.isfinite(lo).all():
        raise InputError(f"no depth reading within {cfg.depth_trunc} m in {len(frames)} RGB-D frames "
                         f"(depth scale {scale:g} units per metre)", "empty_geometry")
    margin = cfg.sdf_trunc + 2 * cfg.voxel_size
    lo, hi = lo - margin, hi + margin
    length = float((hi - lo).max())
    if length > 1000.0:
        raise InputError(f"the RGB-D frames reach over {length:.0f} m (larger than 1 km: poses in metres?)",
                         "scene_too_large")
    resolution = int(np.ceil(length / cfg.voxel_size))
    voxel = cfg.voxel_size
    if resolution > cfg.max_resolution:
        resolution = cfg.max_resolution
        voxel = length / resolution
    length = resolution * voxel
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=resolution, sdf_trunc=max(cfg.sdf_trunc, 2 * voxel),
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=lo.reshape(3, 1))
    intr = o3d.camera.PinholeCameraIntrinsic(depth_cam["width"], depth_cam["height"], depth_cam["fx"],
                                             depth_cam["fy"], depth_cam["cx"], depth_cam["cy"])
    h, w = first.shape
    for i, (name, color, _, _) in enumerate(frames):
        d = depths[i] if depths[i] is not None else depth_of(i)
        c = _read_image(folder / color, depth=False)
        if c.shape[:2] != (h, w):   # 3RScan: colour 960x540, depth 224x172 (nearest pixel)
            rows = np.minimum((np.arange(h) + 0.5) * c.shape[0] / h, c.shape[0] - 1).astype(int)
            cols = np.minimum((np.arange(w) + 0.5) * c.shape[1] / w, c.shape[1] - 1).astype(int)
            c = c[rows][:, cols]
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(c)), o3d.geometry.Image(np.ascontiguousarray(d)),
            depth_scale=scale, depth_trunc=cfg.depth_trunc, convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intr, np.linalg.inv(poses[i]))
    mesh = volume.extract_triangle_mesh()
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(vertices) == 0 or len(triangles) == 0:
        raise InputError(f"the TSDF fusion of {len(frames)} RGB-D frames gave an empty mesh", "empty_geometry")
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    scan = scan_from_arrays(vertices, colors, triangles, config, role="the fused mesh")
    pick = np.unique(np.round(np.linspace(0, len(frames) - 1, min(cfg.max_views, len(frames)))).astype(int))
    cameras = tuple(Camera(camera_to_world=poses[i], **view_cam) for i in pick)
    source = {"format": "rgbd", "layout": layout.kind, "frames": len(frames), "frames_in_folder": len(layout.frames),
              "frame_step": cfg.frame_step, "tsdf_voxel_m": round(voxel, 5),
              "sdf_trunc_m": round(max(cfg.sdf_trunc, 2 * voxel), 5), "depth_scale": scale,
              "depth_trunc_m": cfg.depth_trunc, "tsdf_resolution": resolution,
              "mesh_vertices": int(len(vertices)), "mesh_triangles": int(len(triangles)), "views": len(cameras)}
    from dataclasses import replace
    return replace(scan, source=source, cameras=cameras)
