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

from ..io import read_points_ply, transform_points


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


# --------------------------------------------------------------------------- the full evaluation
#
# Everything below scores one pair (``evaluate_pair``) and a suite of pairs (``aggregate``).
# Objects are :class:`EvalObject` (points per side, in the reference frame), read from a
# result folder by :func:`load_objects`; the pure functions take them directly (unit tests).
#
# Per pair:
# - object sides: for every ground-truth object side (reference: where it stood, rescan: where
#   it stands) the best IoU on ``voxel`` occupancy against the same side of every predicted
#   object. ``mean_iou`` is the mean of those IoU values; ``discovery`` the share above 0.2.
# - ``discovery_cc`` (the paper's protocol, what the authors' code prints as "Mean IoU"): per
#   side, 26-connected components of ALL ground-truth voxels against components of ALL
#   predicted voxels; the share of ground-truth components with a best IoU above 0.2.
# - voxel ``recall`` = |predicted & truth| / |truth| and ``precision`` = |predicted & truth| /
#   |predicted|, both sides' voxels together.
# - point ``accuracy`` / ``completeness`` (``point_tolerance``, 1 cm as the released code), per
#   discovered ground-truth side against its best predicted side: the share of predicted
#   points within the tolerance of a ground-truth point, and the share of ground-truth points
#   within it of a predicted point.
# - transforms of ground-truth moved objects: the prediction is the transform of the object
#   best matching the object (either side); recall within (10 cm, 10 deg) and (20 cm, 20 deg)
#   over all ground-truth moved objects (no transform = miss); median errors over recovered ones.
# - change type: the share of ground-truth objects whose best-matching predicted object
#   (IoU > 0.2 on some side) has the same change type.
# - false objects: predicted objects sharing no voxel with any ground-truth object, and their
#   volume (occupied voxels x voxel^3, m^3). On a pair with no ground-truth change every
#   predicted object is false.

DISCOVERY_IOU = 0.2
TRANSFORM_THRESHOLDS = ((0.10, 10.0), (0.20, 20.0))
SIDES = ("reference", "rescan")


@dataclass
class EvalObject:
    """An object for evaluation: change type, 4x4 transform or None, points per side or None."""

    change: str
    transform: np.ndarray | None = None
    reference: np.ndarray | None = None
    rescan: np.ndarray | None = None
    id: int = 0

    def side(self, side: str) -> np.ndarray | None:
        pts = self.reference if side == "reference" else self.rescan
        return None if pts is None or len(pts) == 0 else pts


def load_objects(folder: str | Path) -> list[EvalObject]:
    """The objects of a result folder (``result.json`` and its point files)."""
    import json
    folder = Path(folder)
    data = json.loads((folder / "result.json").read_text())
    out = []
    for o in data.get("objects", []):
        t = o.get("transform")
        out.append(EvalObject(o["change"], None if t is None else np.asarray(t, dtype=float),
                              _side_points(folder, o, "reference"), _side_points(folder, o, "rescan"),
                              int(o.get("id", len(out)))))
    return out


def voxel_keys(points: np.ndarray | None, voxel: float) -> np.ndarray:
    """(M, 3) int64 unique occupied voxel keys."""
    if points is None or len(points) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return np.unique(np.floor(points / voxel).astype(np.int64), axis=0)


def key_components(keys: np.ndarray) -> np.ndarray:
    """(M,) 26-connected component id of each voxel key."""
    if len(keys) == 0:
        return np.zeros(0, dtype=np.int64)
    from ..objects import voxel_components
    # voxel_components floors points / voxel: voxel centres at unit voxel give the keys back
    return voxel_components(keys.astype(np.float64) + 0.5, 1.0)


def _share_near(src: np.ndarray, dst: np.ndarray, tol: float) -> float:
    if src is None or len(src) == 0:
        return 0.0
    if dst is None or len(dst) == 0:
        return 0.0
    d, _ = cKDTree(dst).query(src, distance_upper_bound=tol)
    return float(np.isfinite(d).mean())


def discovery_cc(truth_sets: list[set], pred_sets: list[set], threshold: float = DISCOVERY_IOU) -> tuple[int, int]:
    """(discovered, total) ground-truth components: per side, components of the union of the
    ground-truth voxel sets against components of the union of the predicted ones."""
    total = found = 0
    for tset, pset in zip(truth_sets, pred_sets):
        if not tset:
            continue
        tk = np.array(sorted(tset), dtype=np.int64)
        tc = key_components(tk)
        pcs = []
        if pset:
            pk = np.array(sorted(pset), dtype=np.int64)
            pc = key_components(pk)
            pcs = [set(map(tuple, pk[pc == c])) for c in np.unique(pc)]
        for c in np.unique(tc):
            g = set(map(tuple, tk[tc == c]))
            total += 1
            best = max((iou(g, p) for p in pcs if g & p), default=0.0)
            found += best > threshold
    return found, total


def evaluate_pair(pred: list[EvalObject], truth: list[EvalObject], voxel: float = 0.1,
                  point_tolerance: float = 0.01) -> dict:
    """All metrics of one pair (see the comment above). Values are None where undefined
    (no ground-truth object, no moved object...); the ``counts`` entry lets :func:`aggregate`
    pool pairs."""
    pv = {s: [voxel_set(o.side(s), voxel) for o in pred] for s in SIDES}
    sides, objects = [], []
    for gi, g in enumerate(truth):
        best_match, best_iou = None, 0.0
        for s in SIDES:
            pts = g.side(s)
            if pts is None:
                continue
            gset = voxel_set(pts, voxel)
            cand = [(iou(gset, p), k) for k, p in enumerate(pv[s])]
            b, k = max(cand) if cand else (0.0, None)
            row = {"object": gi, "side": s, "change": g.change, "iou": b, "discovered": b > DISCOVERY_IOU,
                   "accuracy": None, "completeness": None}
            if b > DISCOVERY_IOU:
                ppts = pred[k].side(s)
                row["accuracy"] = _share_near(ppts, pts, point_tolerance)
                row["completeness"] = _share_near(pts, ppts, point_tolerance)
            sides.append(row)
            if k is not None and b > best_iou:
                best_match, best_iou = k, b
        m = pred[best_match] if best_match is not None else None
        te = re = None
        if g.change == "moved" and m is not None and m.transform is not None and g.transform is not None:
            te, re = transform_error(m.transform, g.transform, g.side("reference"))
        objects.append({"object": gi, "change": g.change,
                        "predicted": m.change if m is not None and best_iou > DISCOVERY_IOU else None,
                        "iou": min([r["iou"] for r in sides if r["object"] == gi], default=0.0),
                        "translation_error_m": te, "rotation_error_deg": re})
    # voxel recall / precision and the paper's components, per side
    tv_side = {s: set().union(*[voxel_set(g.side(s), voxel) for g in truth]) if truth else set() for s in SIDES}
    pv_side = {s: set().union(*pv[s]) if pred else set() for s in SIDES}
    n_truth = sum(len(tv_side[s]) for s in SIDES)
    n_pred = sum(len(pv_side[s]) for s in SIDES)
    n_inter = sum(len(tv_side[s] & pv_side[s]) for s in SIDES)
    cc_found, cc_total = discovery_cc([tv_side[s] for s in SIDES], [pv_side[s] for s in SIDES])
    # false objects: no voxel shared with any ground-truth object
    false_vol = []
    for k, o in enumerate(pred):
        if not any(pv[s][k] & tv_side[s] for s in SIDES):
            false_vol.append(sum(len(pv[s][k]) for s in SIDES) * voxel ** 3)
    moved = [o for o in objects if o["change"] == "moved"]
    counts = {
        "sides": len(sides), "iou_sum": float(sum(r["iou"] for r in sides)),
        "discovered": int(sum(r["discovered"] for r in sides)),
        "cc_found": int(cc_found), "cc_total": int(cc_total),
        "truth_voxels": n_truth, "pred_voxels": n_pred, "inter_voxels": n_inter,
        "objects": len(objects), "type_correct": int(sum(o["predicted"] == o["change"] for o in objects)),
        "moved": len(moved),
        "moved_errors": [(o["translation_error_m"], o["rotation_error_deg"]) for o in moved
                         if o["translation_error_m"] is not None],
        "accuracy": [r["accuracy"] for r in sides if r["accuracy"] is not None],
        "completeness": [r["completeness"] for r in sides if r["completeness"] is not None],
        "false_volumes": false_vol, "predicted": len(pred),
    }
    out = _metrics_from_counts([counts])
    out.update({"sides": sides, "objects": objects, "counts": counts})
    return out


STRUCTURE_TOLERANCE = 0.02


def structure_counts(pred: list[EvalObject], structure_reference: np.ndarray, structure_rescan: np.ndarray,
                     tolerance: float = STRUCTURE_TOLERANCE) -> dict:
    """How many building points end up inside reported objects (for pairs scored on structure
    only, e.g. real revisits without change labels).

    Parameters
    ----------
    pred : the predicted objects (points per side, reference frame, m).
    structure_reference, structure_rescan : (N, 3), (M, 3) m, the NYU40 wall / floor / ceiling
        points of each scan.
    tolerance : m; a structure point within it of a reported object's point (same side) is inside.

    Returns
    -------
    {"structure_only": True, "structure_points": N + M, "structure_inside": count inside}
    """
    inside = 0
    for side, pts in (("reference", structure_reference), ("rescan", structure_rescan)):
        objs = [o.side(side) for o in pred if o.side(side) is not None]
        if len(pts) and objs:
            d, _ = cKDTree(np.concatenate(objs)).query(pts, distance_upper_bound=tolerance)
            inside += int(np.isfinite(d).sum())
    return {"structure_only": True, "structure_points": int(len(structure_reference) + len(structure_rescan)),
            "structure_inside": inside}


def evaluate_structure_pair(pred: list[EvalObject], structure_reference: np.ndarray, structure_rescan: np.ndarray,
                            tolerance: float = STRUCTURE_TOLERANCE) -> dict:
    """The evaluation of a pair scored on structure only (no object truth): ``structure_share``
    (see :func:`structure_counts`), the other metrics None; :func:`aggregate` leaves such pairs
    out of every other figure."""
    counts = structure_counts(pred, structure_reference, structure_rescan, tolerance)
    counts["predicted"] = len(pred)
    out = _metrics_from_counts([counts])
    out.update({"sides": [], "objects": [], "counts": counts})
    return out


def _median(v):
    return float(np.median(v)) if len(v) else None


def _metrics_from_counts(pairs: list[dict], false_volume_limit: float = 0.02) -> dict:
    """Suite metrics from per-pair counts. Object-side metrics pool all sides of all pairs;
    discovery_cc, recall and precision are per-pair values averaged over pairs with change
    (the paper averages per scan); false objects are per pair. Pairs scored on structure only
    (``structure_only``) count for ``structure_share`` (pooled points) alone."""
    structure = [c for c in pairs if "structure_points" in c]
    pairs = [c for c in pairs if not c.get("structure_only")]
    with_gt = [c for c in pairs if c["objects"] > 0]
    nochange = [c for c in pairs if c["objects"] == 0]
    n_sides = sum(c["sides"] for c in pairs)

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    errs = [e for c in pairs for e in c["moved_errors"]]
    n_moved = sum(c["moved"] for c in pairs)
    out = {
        "pairs": len(pairs), "pairs_with_change": len(with_gt), "pairs_without_change": len(nochange),
        "mean_iou": sum(c["iou_sum"] for c in pairs) / n_sides if n_sides else None,
        "discovery": sum(c["discovered"] for c in pairs) / n_sides if n_sides else None,
        "discovery_cc": mean([c["cc_found"] / c["cc_total"] for c in with_gt if c["cc_total"]]),
        "recall": mean([c["inter_voxels"] / c["truth_voxels"] for c in with_gt if c["truth_voxels"]]),
        "precision": mean([c["inter_voxels"] / c["pred_voxels"] if c["pred_voxels"] else 0.0 for c in with_gt]),
        "accuracy": mean([a for c in pairs for a in c["accuracy"]]),
        "completeness": mean([a for c in pairs for a in c["completeness"]]),
        "type_accuracy": (sum(c["type_correct"] for c in pairs) / sum(c["objects"] for c in pairs)
                          if with_gt else None),
        "transform_moved": n_moved, "transform_recovered": len(errs),
    }
    for t, r in TRANSFORM_THRESHOLDS:
        ok = sum(1 for te, re in errs if te <= t and re <= r)
        out[f"transform_recall_{int(t * 100)}cm_{int(r)}deg"] = ok / n_moved if n_moved else None
    out["median_translation_error_m"] = _median([e[0] for e in errs])
    out["median_rotation_error_deg"] = _median([e[1] for e in errs])
    out["fp_objects"] = mean([len(c["false_volumes"]) for c in pairs])
    out["fp_volume_m3"] = mean([sum(c["false_volumes"]) for c in pairs])
    if nochange:
        out["nochange_false_objects"] = mean([len(c["false_volumes"]) for c in nochange])
        out["nochange_false_volume_m3"] = mean([sum(c["false_volumes"]) for c in nochange])
        out["nochange_clean_share"] = mean([float(all(v <= false_volume_limit for v in c["false_volumes"]))
                                            for c in nochange])
    else:
        out["nochange_false_objects"] = out["nochange_false_volume_m3"] = out["nochange_clean_share"] = None
    n_struct = sum(c["structure_points"] for c in structure)
    out["structure_pairs"] = len(structure)
    out["structure_share"] = sum(c["structure_inside"] for c in structure) / n_struct if n_struct else None
    return out


def aggregate(pair_results: list[dict]) -> dict:
    """Suite metrics over the :func:`evaluate_pair` results of several pairs."""
    return _metrics_from_counts([p["counts"] for p in pair_results])


def evaluate_against(pred: list[EvalObject], truth_dir: str | Path, voxel: float = 0.1,
                     point_tolerance: float = 0.01) -> dict:
    """Predicted objects against a ground-truth folder: on structure
    (:func:`evaluate_structure_pair`) when the folder holds ``structure_reference.ply`` and
    ``structure_rescan.ply`` (a real revisit without change labels), else :func:`evaluate_pair`."""
    truth_dir = Path(truth_dir)
    if (truth_dir / "structure_reference.ply").is_file():
        return evaluate_structure_pair(pred, read_points_ply(truth_dir / "structure_reference.ply"),
                                       read_points_ply(truth_dir / "structure_rescan.ply"))
    return evaluate_pair(pred, load_objects(truth_dir), voxel, point_tolerance)


def evaluate(result_dir: str | Path, truth_dir: str | Path, voxel: float = 0.1,
             point_tolerance: float = 0.01) -> dict:
    """The evaluation of a result folder against a ground-truth folder (:func:`evaluate_against`)."""
    return evaluate_against(load_objects(result_dir), truth_dir, voxel, point_tolerance)


METRIC_NAMES = {
    "mean_iou": "mean IoU (per ground-truth object side)",
    "discovery": "discovery rate (object sides with IoU > 0.2)",
    "discovery_cc": "discovery_cc (paper protocol; its code prints it as 'Mean IoU')",
    "recall": "voxel recall",
    "precision": "voxel precision",
    "accuracy": "point accuracy (1 cm)",
    "completeness": "point completeness (1 cm)",
    "transform_recall_10cm_10deg": "transform recall (10 cm, 10 deg)",
    "transform_recall_20cm_20deg": "transform recall (20 cm, 20 deg)",
    "median_translation_error_m": "median translation error (m)",
    "median_rotation_error_deg": "median rotation error (deg)",
    "type_accuracy": "change-type accuracy",
    "fp_objects": "false objects per pair",
    "fp_volume_m3": "false volume per pair (m^3)",
    "nochange_false_objects": "no-change pairs: false objects per pair",
    "nochange_false_volume_m3": "no-change pairs: false volume per pair (m^3)",
    "nochange_clean_share": "no-change pairs: share with no false object > 0.02 m^3",
    "structure_share": "revisits: share of structure points within 2 cm of an object",
}
