"""3RScan evaluation: ``ocm eval-3rscan ROOT --split validation [--rescans LIST]``.

ROOT holds ``3RScan.json`` and one folder per scan id with ``mesh.refined.v2.obj``,
``labels.instances.annotated.v2.ply`` (vertex ``objectId``) and ``sequence/`` (poses).
``3RScan.json`` lists per reference scan (``reference``, ``type``: train / validation / test)
its rescans: ``scans[]`` with ``reference`` (the rescan id), ``transform`` (16 numbers,
COLUMN-major, rescan -> reference), ``rigid[]`` (``instance_reference``,
``instance_rescan``, ``transform``: 16 numbers column-major), ``nonrigid[]`` and
``removed[]`` (instance ids).

Ground truth per rescan, in the reference frame (the rescan's labelled vertices are carried
there by its ``transform``):
- ``moved``: each ``rigid[]`` entry; reference side = the reference's vertices of
  ``instance_reference``, rescan side = the rescan's of ``instance_rescan``. The transform:
  the entry's matrix or its inverse, whichever carries the reference side closer onto the
  rescan side (the conventions of that field are not documented; the points decide).
- ``removed``: ``removed[]`` ids, reference vertices only.
- ``changed``: ``nonrigid[]`` ids, both sides.
- ``added`` (3RScan lists none): instance ids present in the rescan's labels and absent
  from the reference's (3RScan keeps instance ids across the scans of one reference), not
  0 (unlabelled) and not the rescan side of a rigid entry.
The scene is rendered from the reference's own poses (``sequence/``), the rescan aligned
with its ``transform``; every method runs (``pipeline.pipeline.run_methods``) and is scored
with ``pipeline.evaluation.metrics``; the table is the one of ``ocm bench``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from .metrics import EvalObject, evaluate_pair, load_objects

MESH = "mesh.refined.v2.obj"
LABELS = "labels.instances.annotated.v2.ply"
SPLITS = {"validation": "validation", "val": "validation", "train": "train", "test": "test"}
MIN_POINTS = 20


def column_major(values) -> np.ndarray:
    """A 4x4 matrix from 3RScan's 16 numbers (column-major)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size != 16 or not np.isfinite(v).all():
        raise InputError("3RScan: a transform must be 16 finite numbers", "bad_transform")
    return v.reshape(4, 4, order="F")


def read_instances(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3), objectId (N,)) of a labels.instances.annotated.v2.ply."""
    from plyfile import PlyData
    if not path.is_file():
        raise InputError(f"3RScan: missing {path}", "missing_file")
    v = PlyData.read(str(path))["vertex"].data
    pts = np.stack([np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
    return pts, np.asarray(v["objectId"], dtype=np.int64)


def load_meta(root: Path) -> list[dict]:
    p = root / "3RScan.json"
    if not p.is_file():
        raise InputError(f"3RScan: no 3RScan.json in {root}", "missing_file")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"3RScan: 3RScan.json is not valid JSON ({exc})", "bad_config") from None


def select_rescans(meta: list[dict], split: str, rescans: list[str] | None = None) -> list[tuple[dict, dict]]:
    """(reference entry, rescan entry) pairs of ``split`` (or ``all``), restricted to ``rescans``."""
    want = None if split == "all" else SPLITS.get(split, split)
    keep = set(rescans) if rescans else None
    out = []
    for ref in meta:
        if want is not None and ref.get("type") != want:
            continue
        for scan in ref.get("scans", []):
            if keep is None or scan["reference"] in keep:
                out.append((ref, scan))
    return out


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def build_ground_truth(root: Path, ref: dict, scan: dict) -> tuple[list[EvalObject], np.ndarray]:
    """Ground-truth objects (reference frame) of one rescan and its rescan -> reference matrix."""
    s2r = column_major(scan["transform"])
    ref_pts, ref_id = read_instances(root / ref["reference"] / LABELS)
    res_pts, res_id = read_instances(root / scan["reference"] / LABELS)
    res_pts = _apply(s2r, res_pts)
    objs: list[EvalObject] = []
    rigid_rescan = set()
    for r in scan.get("rigid", []):
        a = ref_pts[ref_id == int(r["instance_reference"])]
        b = res_pts[res_id == int(r["instance_rescan"])]
        rigid_rescan.add(int(r["instance_rescan"]))
        if len(a) < MIN_POINTS or len(b) < MIN_POINTS:
            continue
        m = column_major(r["transform"]) if r.get("transform") is not None else np.eye(4)
        tree = cKDTree(b)
        cands = [m, np.linalg.inv(m)]
        err = [tree.query(_apply(c, a))[0].mean() for c in cands]
        objs.append(EvalObject("moved", cands[int(np.argmin(err))], a, b, len(objs)))
    for i in scan.get("removed", []):
        a = ref_pts[ref_id == int(i)]
        if len(a) >= MIN_POINTS:
            objs.append(EvalObject("removed", None, a, None, len(objs)))
    for i in scan.get("nonrigid", []):
        a, b = ref_pts[ref_id == int(i)], res_pts[res_id == int(i)]
        if len(a) >= MIN_POINTS or len(b) >= MIN_POINTS:
            objs.append(EvalObject("changed", None, a if len(a) else None, b if len(b) else None, len(objs)))
    for i in sorted(set(np.unique(res_id).tolist()) - set(np.unique(ref_id).tolist()) - rigid_rescan - {0}):
        b = res_pts[res_id == i]
        if len(b) >= MIN_POINTS:
            objs.append(EvalObject("added", None, None, b, len(objs)))
    return objs, s2r


def write_ground_truth(objs: list[EvalObject], folder: Path) -> Path:
    """The ground truth as a result folder (result.json + objects/*.ply), for ``ocm eval``."""
    from ..io import write_points_ply
    entries = []
    for k, o in enumerate(objs):
        e = {"id": k, "change": o.change, "score": 1.0,
             "transform": None if o.transform is None else o.transform.tolist()}
        for side in ("reference", "rescan"):
            pts = o.side(side)
            if pts is None:
                e[side] = None
                continue
            write_points_ply(folder / "objects" / f"{k}_{side}.ply", pts)
            e[side] = {"points": f"objects/{k}_{side}.ply", "num_points": int(len(pts)),
                       "centroid": pts.mean(0).tolist(), "bbox_min": pts.min(0).tolist(),
                       "bbox_max": pts.max(0).tolist()}
        entries.append(e)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "result.json").write_text(json.dumps({
        "schema_version": 1, "method": "ground_truth", "frame": "reference", "objects": entries,
        "transforms": [{"matrix": e["transform"], "inliers": 0} for e in entries if e["transform"]]}, indent=1))
    return folder


def eval_3rscan(root: str | Path, split: str = "validation", rescans: list[str] | None = None,
                methods: list[str] | None = None, out: str | Path | None = None, config=None,
                log: Callable[[str], None] | None = None) -> dict:
    """Run and score every selected rescan; returns {"cases": [...], "rows": [...], "skipped": [...]}."""
    from .bench import summary_rows
    from ..pipeline import METHODS, run_methods
    root = Path(root)
    methods = list(methods or METHODS)
    pairs = select_rescans(load_meta(root), split, rescans)
    if not pairs:
        raise InputError(f"3RScan: no rescan of split {split!r} in {root / '3RScan.json'}"
                         + (" among the given rescans" if rescans else ""), "bad_config")
    out = Path(out) if out else None
    cases, skipped = [], []
    for ref, scan in pairs:
        rid = scan["reference"]
        missing = [p for p in (root / ref["reference"] / MESH, root / rid / MESH,
                               root / ref["reference"] / LABELS, root / rid / LABELS) if not p.is_file()]
        if missing:
            skipped.append(f"{rid}: missing {missing[0]}")
            continue
        truth, s2r = build_ground_truth(root, ref, scan)
        gt_dir = None
        if out is not None:
            gt_dir = write_ground_truth(truth, out / rid / "ground_truth")
        gt_mats = [o.transform for o in truth if o.change == "moved"]
        results = run_methods(root / ref["reference"] / MESH, root / rid / MESH, methods,
                              poses=root / ref["reference"], config=config, rescan_to_reference=s2r,
                              gt_transforms=gt_mats)
        res = {}
        for m, r in results.items():
            if out is not None:
                r.write(out / rid / m)
                pred = load_objects(out / rid / m)
            else:
                import tempfile
                with tempfile.TemporaryDirectory() as tmp:
                    r.write(tmp)
                    pred = load_objects(tmp)
            res[m] = {"eval": evaluate_pair(pred, truth), "seconds": float(r.timings_s["total"])}
        cases.append({"case": rid, "scenario": "3rscan", "kind": "3rscan", "reference": ref["reference"],
                      "results": res, "ground_truth": str(gt_dir) if gt_dir else None})
        if log:
            log(f"{rid}: " + ", ".join(f"{m} disc {r['eval']['discovery']}" for m, r in res.items()))
    rows = summary_rows(cases, methods, f"3rscan-{split}") if cases else []
    return {"suite": f"3rscan-{split}", "methods": methods, "cases": cases, "rows": rows, "skipped": skipped}
