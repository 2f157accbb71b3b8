"""The in-memory scan: a point set, with its triangle mesh when it came as one."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class Scan:
    """One scan of the scene, in metres.

    Attributes
    ----------
    points : (N, 3) float64
        Working points: samples of the mesh surface, or the (thinned) point cloud.
    colors : (N, 3) float64 in [0, 1], or None when the scan has no colour.
    normals : (N, 3) float64 unit vectors, or None until estimated.
    vertices : (V, 3) float64, or None for a point cloud.
    triangles : (F, 3) int32, or None for a point cloud.
    kind : "mesh" or "points".
    spacing : float
        Typical distance (m) between neighbouring working points.
    source : what the reader did, for result.json ``inputs`` (``format``; for E57 the scans
        merged or chosen, for an RGB-D folder the layout, frames and TSDF voxel...), or None.
    cameras : for a scan fused from RGB-D frames, their cameras (:class:`pipeline.views.Camera`,
        in the scan's own frame, OpenCV convention), which serve as the views; else None.
    """

    points: np.ndarray
    colors: np.ndarray | None
    normals: np.ndarray | None
    vertices: np.ndarray | None
    triangles: np.ndarray | None
    kind: Literal["mesh", "points"]
    spacing: float
    source: dict | None = None
    cameras: tuple | None = None

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])
