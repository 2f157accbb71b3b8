"""FPFH (Rusu et al. 2009) from Open3D: the default descriptor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d


@dataclass(frozen=True)
class FPFHDescriptor:
    """Fast Point Feature Histograms, 33-d per point.

    Parameters
    ----------
    radius : float
        Feature radius (m); neighbours within it (at most 100) enter each histogram.
    normal_radius : float
        Radius (m) for normal estimation when no normals are given.
    """

    radius: float = 0.2
    normal_radius: float = 0.08
    name: str = "fpfh"

    @property
    def context_radius(self) -> float:
        """The margin (m) the pipeline's crop keeps around the points it needs. Points farther
        than this still change a row a little (each row weights its neighbours' SPFH, whose own
        neighbours reach 2 x ``radius``; normals need ``normal_radius`` more): on a test room,
        up to 1e-4 of a unit row at this margin, 0 at 2 x ``radius`` with given normals."""
        return self.radius + self.normal_radius

    @property
    def yaw_views(self) -> int:
        """1: histograms of angles between normals do not change when the scene turns."""
        return 1

    def with_frame(self, *scans: np.ndarray) -> "FPFHDescriptor":
        """Itself: the histograms depend on the neighbourhood alone, not on a scene frame."""
        return self

    def describe(self, points: np.ndarray, colors: np.ndarray | None = None,
                 normals: np.ndarray | None = None, where: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) points -> (N, 33) float32 histograms, L2-normalised (zero rows stay zero).
        With ``where`` (N,) bool only those rows are computed (Open3D's ``indices``: the same
        values as computing every row, to the last bit); the others are zero."""
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        if normals is not None:
            pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
        else:
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.normal_radius, max_nn=30))
        search = o3d.geometry.KDTreeSearchParamHybrid(radius=self.radius, max_nn=100)
        if where is None:
            f = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(pcd, search).data, dtype=np.float32).T.copy()
        else:
            rows = np.flatnonzero(where)
            f = np.zeros((len(points), 33), dtype=np.float32)
            if len(rows):
                feat = o3d.pipelines.registration.compute_fpfh_feature(pcd, search, rows)
                f[rows] = np.asarray(feat.data, dtype=np.float32).T
        norm = np.linalg.norm(f, axis=1, keepdims=True)
        np.divide(f, norm, out=f, where=norm > 0)
        return f

    def describe_with_structure(self, points: np.ndarray, colors: np.ndarray | None = None,
                                normals: np.ndarray | None = None, where: np.ndarray | None = None
                                ) -> tuple[np.ndarray, None]:
        """:meth:`describe`, and None: FPFH does not tell structure from furniture."""
        return self.describe(points, colors, normals, where), None

    def points_run(self, points: np.ndarray, where: np.ndarray | None = None) -> int:
        """The rows :meth:`describe` computes: those of ``where`` (every point without it)."""
        return len(points) if where is None else int(np.count_nonzero(where))
