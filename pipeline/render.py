"""Depth rendering of a scan from a camera.

- Meshes: ray casting with Open3D's ``RaycastingScene`` (one ray per pixel centre,
  direction ``R K^-1 [u v 1]^T`` so that the hit distance is the depth along the optical
  axis).
- Point clouds: z-buffer splatting. Each point is a camera-facing disc of radius
  ``splat_radius`` (m), drawn as the pixels within ``splat_radius * f / z`` of its
  projection; each pixel keeps the nearest depth (``np.minimum.at``).

Depth maps are (H, W) float32 in metres; ``inf`` where no surface is hit.
"""

from __future__ import annotations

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


_DISCS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _disc(r: int) -> tuple[np.ndarray, np.ndarray]:
    if r not in _DISCS:
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        keep = dx ** 2 + dy ** 2 <= (r + 0.5) ** 2
        _DISCS[r] = (dx[keep].ravel(), dy[keep].ravel())
    return _DISCS[r]


def splat_depth(points: np.ndarray, cam: Camera, radius: float) -> np.ndarray:
    """(H, W) float32 z-buffer of (N, 3) points drawn as discs of ``radius`` (m)."""
    h, w = cam.height, cam.width
    buf = np.full(h * w, np.inf, dtype=np.float32)
    u, v, z = project(points, cam)
    ok = (z > 1e-3) & (u > -MAX_SPLAT_PX) & (u < w + MAX_SPLAT_PX) & (v > -MAX_SPLAT_PX) & (v < h + MAX_SPLAT_PX)
    u, v, z = u[ok], v[ok], z[ok]
    ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    rad = np.clip(np.rint(radius * cam.fx / z - 0.5), 0, MAX_SPLAT_PX).astype(np.int64)
    zf = z.astype(np.float32)
    for r in np.unique(rad):
        sel = rad == r
        dx, dy = _disc(int(r))
        uu = (ui[sel, None] + dx[None]).ravel()
        vv = (vi[sel, None] + dy[None]).ravel()
        zz = np.repeat(zf[sel], len(dx))
        inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        np.minimum.at(buf, vv[inside] * w + uu[inside], zz[inside])
    return buf.reshape(h, w)
