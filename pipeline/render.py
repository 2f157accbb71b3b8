"""Depth rendering of a scan from a camera.

- Meshes: ray casting with Open3D's ``RaycastingScene`` (one ray per pixel centre,
  direction ``R K^-1 [u v 1]^T`` so that the hit distance is the depth along the optical
  axis).
- Point clouds: z-buffer splatting. Each point is a camera-facing disc of radius
  ``splat_radius`` (m), drawn as the pixels within ``splat_radius * f / z`` of its
  projection; each pixel keeps the nearest depth (``np.minimum.at``) and, on request, which
  point drew it (:func:`splat_depth_index`: the point a pixel shows, so step 1 needs no
  search for it).

Depth maps are (H, W) float32 in metres; ``inf`` where no surface is hit. Index maps are
(H, W) int32 point indices; -1 where no point is drawn.
"""

from __future__ import annotations

import sys

import numpy as np
import open3d as o3d

from .scan import Scan
from .views import Camera, project

MAX_SPLAT_PX = 12


class DepthRenderer:
    """Renders one scan from any camera.

    Parameters
    ----------
    scan : the scan; a mesh is ray cast, a point cloud is splatted.
    splat_radius : disc radius (m) of a point splat (point clouds only).
    """

    def __init__(self, scan: Scan, splat_radius: float):
        self.scan = scan
        self.splat_radius = float(splat_radius)
        self._scene = None
        if scan.kind == "mesh":
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(o3d.core.Tensor(scan.vertices.astype(np.float32)),
                                      o3d.core.Tensor(scan.triangles.astype(np.uint32)))

    def render(self, cam: Camera) -> np.ndarray:
        """(H, W) float32 depth of the scan seen by ``cam``."""
        if self._scene is not None:
            return raycast_depth(self._scene, cam)
        return splat_depth(self.scan.points, cam, self.splat_radius)

    def render_indexed(self, cam: Camera) -> tuple[np.ndarray, np.ndarray | None]:
        """(depth, index): the depth as :meth:`render` and, for a point cloud, the (H, W) int32
        index of the point each pixel shows (-1: none); ``None`` for a mesh."""
        if self._scene is not None:
            return raycast_depth(self._scene, cam), None
        return splat_depth_index(self.scan.points, cam, self.splat_radius)


def pixel_rays(cam: Camera) -> np.ndarray:
    """(H*W, 6) float32 rays (origin, direction) through the pixel centres, row-major."""
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    d = np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy,
                  np.ones(u.size)], axis=1)
    c2w = cam.camera_to_world
    dirs = np.einsum("ij,nj->ni", c2w[:3, :3], d)
    origins = np.broadcast_to(c2w[:3, 3], dirs.shape)
    return np.concatenate([origins, dirs], axis=1).astype(np.float32)


def raycast_depth(scene: "o3d.t.geometry.RaycastingScene", cam: Camera) -> np.ndarray:
    """(H, W) float32 depth (m along the optical axis) of a ray-casting scene."""
    ans = scene.cast_rays(o3d.core.Tensor(pixel_rays(cam)))
    return ans["t_hit"].numpy().reshape(cam.height, cam.width).astype(np.float32)


_OFFSETS: dict[tuple[int, int], np.ndarray] = {}


def _disc_offsets(r: int, stride: int) -> np.ndarray:
    """Flat index offsets (int64) of the pixels of a disc of radius ``r`` px in a row-major
    buffer ``stride`` pixels wide."""
    if (r, stride) not in _OFFSETS:
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        keep = dx ** 2 + dy ** 2 <= (r + 0.5) ** 2
        _OFFSETS[r, stride] = (dy[keep] * stride + dx[keep]).ravel().astype(np.int64)
    return _OFFSETS[r, stride]


def splat_depth(points: np.ndarray, cam: Camera, radius: float) -> np.ndarray:
    """(H, W) float32 z-buffer of (N, 3) points drawn as discs of ``radius`` (m).

    The z-buffer has a margin of ``2 MAX_SPLAT_PX + 1`` pixels on every side, so a disc never
    needs clipping (a point is kept when its projection lies within ``MAX_SPLAT_PX`` of the
    image); the margin is cut off at the end. Points are grouped by their disc radius in pixels
    and each group is drawn with one ``np.minimum.at``."""
    return _splat(points, cam, radius, False)[0]


def splat_depth_index(points: np.ndarray, cam: Camera, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(depth, index): the z-buffer of :func:`splat_depth` (the very same depths) and the (H, W)
    int32 index into ``points`` of the point whose disc each pixel shows (-1 where none; of
    equally near discs the lowest index). The z-buffer holds each disc's float32 depth bits
    (for positive floats ordered as the values) above its point index in one uint64, so one
    ``np.minimum.at`` keeps both the nearest depth and its point."""
    return _splat(points, cam, radius, True)


# an empty pixel: infinite depth above index 0xFFFFFFFF (read as int32: -1), beyond every drawn disc
_EMPTY = (np.uint64(np.array(np.inf, dtype=np.float32).view(np.uint32)) << np.uint64(32)) | np.uint64(0xFFFFFFFF)


def _splat(points: np.ndarray, cam: Camera, radius: float, index: bool) -> tuple[np.ndarray, np.ndarray | None]:
    h, w = cam.height, cam.width
    pad = 2 * MAX_SPLAT_PX + 1
    stride = w + 2 * pad
    u, v, z = project(points, cam)
    ok = (z > 1e-3) & (u > -MAX_SPLAT_PX) & (u < w + MAX_SPLAT_PX) & (v > -MAX_SPLAT_PX) & (v < h + MAX_SPLAT_PX)
    keep = np.flatnonzero(ok)
    u, v, z = u[keep], v[keep], z[keep]
    centre = (np.rint(v).astype(np.int64) + pad) * stride + (np.rint(u).astype(np.int64) + pad)
    rad = np.clip(np.rint(radius * cam.fx / z - 0.5), 0, MAX_SPLAT_PX).astype(np.int64)
    zf = z.astype(np.float32)
    if index:
        buf = np.full((h + 2 * pad) * stride, _EMPTY, dtype=np.uint64)
        val = (zf.view(np.uint32).astype(np.uint64) << np.uint64(32)) | keep.astype(np.uint64)
    else:
        buf = np.full((h + 2 * pad) * stride, np.inf, dtype=np.float32)
        val = zf
    order = np.argsort(rad, kind="stable")
    start = 0
    for r, count in enumerate(np.bincount(rad, minlength=MAX_SPLAT_PX + 1)):
        if not count:
            continue
        sel = order[start:start + count]
        start += count
        off = _disc_offsets(r, stride)
        np.minimum.at(buf, (centre[sel, None] + off[None]).ravel(), np.repeat(val[sel], len(off)))
    buf = buf.reshape(h + 2 * pad, stride)[pad:pad + h, pad:pad + w]
    if not index:
        return np.ascontiguousarray(buf), None
    words = np.ascontiguousarray(buf).view(np.uint32).reshape(h, w, 2)   # each pixel's two halves
    low, high = (0, 1) if sys.byteorder == "little" else (1, 0)
    return (np.ascontiguousarray(words[..., high]).view(np.float32),
            np.ascontiguousarray(words[..., low]).view(np.int32))
