"""Scoring a result against ground truth (both in the result.json schema).

- Per ground-truth object side (``reference``: where it stood, ``rescan``: where it
  stands): the best IoU of its ``voxel`` (0.1 m) occupancy against the same side of
  every predicted object.
- Transform errors of moved objects: translation error = distance between where the two
  transforms take the object's reference centroid (m); rotation error = angle of
  R_pred R_gt^T (degrees). An object that looks the same after a quarter or half turn
  about the vertical through its centroid (a box, a table) could have moved either way:
  the error is the smallest over those self-symmetries of its ground-truth points.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .io import read_points_ply, transform_points


def voxel_set(points: np.ndarray, voxel: float) -> set:
    """The set of occupied voxel keys of (N, 3) points."""
    if points is None or len(points) == 0:
        return set()
    return set(map(tuple, np.floor(points / voxel).astype(np.int64)))


def iou(a: set, b: set) -> float:
    """Intersection over union of two voxel sets (0 when both are empty)."""
    union = len(a | b)
    return len(a & b) / union if union else 0.0


def rotation_error_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    """Angle (degrees) of ra rb^T for two 3x3 rotations."""
    c = (np.trace(ra @ rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def self_symmetries(points: np.ndarray, tol: float = 0.02) -> list[np.ndarray]:
    """Yaw rotations by 0, 90, 180, 270 degrees about the vertical through the centroid
    that map ``points`` onto themselves (mean nearest-neighbour distance < tol m)."""
    c = points.mean(axis=0)
    tree = cKDTree(points)
    out = []
    for k in range(4):
        a = k * np.pi / 2
        m = np.eye(4)
        m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        m[:3, 3] = c - m[:3, :3] @ c
        if k == 0 or tree.query(transform_points(m, points))[0].mean() < tol:
            out.append(m)
    return out


def transform_error(pred: np.ndarray, truth: np.ndarray, ref_points: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) error of ``pred`` against ``truth``, up to the
    self-symmetries of ``ref_points`` (the object's ground-truth reference-side points)."""
    c = ref_points.mean(axis=0)
    best = (np.inf, np.inf)
    for s in self_symmetries(ref_points):
        t = truth @ s
        te = float(np.linalg.norm(transform_points(pred, c[None])[0] - transform_points(t, c[None])[0]))
        re = rotation_error_deg(pred[:3, :3], t[:3, :3])
        if te + re / 100 < best[0] + best[1] / 100:
            best = (te, re)
    return best


@dataclass
class ObjectScore:
    """Scores of one ground-truth object."""

    id: int
    change: str
    iou_reference: float | None
    iou_rescan: float | None
    predicted_change: str | None
    translation_error: float | None
    rotation_error: float | None

    @property
    def iou(self) -> float:
        vals = [v for v in (self.iou_reference, self.iou_rescan) if v is not None]
        return float(min(vals)) if vals else 0.0


def _side_points(folder: Path, obj: dict, side: str) -> np.ndarray | None:
    s = obj.get(side)
    if not s:
        return None
    return read_points_ply(folder / s["points"])


def score_objects(result_dir: str | Path, truth_dir: str | Path, voxel: float = 0.1) -> list[ObjectScore]:
    """Score every ground-truth object of ``truth_dir``/result.json against ``result_dir``."""
    import json
    result_dir, truth_dir = Path(result_dir), Path(truth_dir)
    pred = json.loads((result_dir / "result.json").read_text())
    truth = json.loads((truth_dir / "result.json").read_text())
    pred_sides = {side: [(o, voxel_set(_side_points(result_dir, o, side), voxel)) for o in pred["objects"]]
                  for side in ("reference", "rescan")}
    scores = []
    for g in truth["objects"]:
        ious, best_obj = {}, {}
        for side in ("reference", "rescan"):
            pts = _side_points(truth_dir, g, side)
            if pts is None:
                ious[side] = None
                continue
            gset = voxel_set(pts, voxel)
            cand = [(iou(gset, pset), o) for o, pset in pred_sides[side]]
            best = max(cand, key=lambda x: x[0]) if cand else (0.0, None)
            ious[side], best_obj[side] = best
        match = best_obj.get("reference") or best_obj.get("rescan")
        te = re = None
        if g["change"] == "moved" and match is not None and match.get("transform"):
            te, re = transform_error(np.asarray(match["transform"]), np.asarray(g["transform"]),
                                     _side_points(truth_dir, g, "reference"))
        scores.append(ObjectScore(g["id"], g["change"], ious["reference"], ious["rescan"],
                                  match["change"] if match else None, te, re))
    return scores
