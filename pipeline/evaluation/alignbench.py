"""The alignment benchmark: ``ocm bench --suite align``.

Three groups of trials, each scored on the alignment stage alone (:func:`pipeline.alignment.align_scans`,
default config), and, with ``detect=True``, on the detection that follows:

``revisits``
    every pair of real ScanNet scans of one room in ``../shared/data/scannet_votenet_instances/``
    (real revisits, not registered to each other, furniture really moved), as stored. There is
    no ground-truth transform: a pair succeeds when the structure (NYU40 wall, floor, ceiling) of
    both scans agrees after alignment: point-to-plane RMS <= 3 cm over the rescan's structure
    points that have reference structure within 10 cm, and at least half of its wall points have
    (a wrong turn of a room keeps its floor in place). With ``detect``: the share of structure
    points inside reported objects (target <= 1 %).
``offset-real`` / ``offset-synthetic``
    the same real pairs, each first aligned (the found alignment is the reference) and then
    moved by ``offsets`` random rigid offsets (any yaw, up to 3 m, up to 2 deg tilt), and the
    synthetic pairs of the ``full`` suite moved by one each: success when the found transform is
    within 5 cm (largest displacement over the rescan's bounding box) and 2 deg of the truth.
``residual``
    the synthetic pairs moved by a residual offset (0.2-1 deg, 0.5-2 cm): the error left by
    ``refine`` against the offset itself (what ``off`` keeps); success: at most 5 mm / 0.1 deg
    left. With ``detect``, the first
    ``detect_pairs`` synthetic pairs are also run end to end with the exact transform, with
    ``refine`` and with ``off`` (and the large offset with ``auto`` against the pre-aligned pair).
"""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..alignment import align_scans, max_motion, rotation_angle_deg
from ..config import AlignmentConfig, PipelineConfig
from ..errors import InputError
from ..io import scan_from_arrays, transform_points
from .semireal import default_data_root

STRUCTURE = (1, 2, 22)      # NYU40 wall, floor, ceiling
RMS_MAX, REACH, WALL_MIN = 0.03, 0.10, 0.5
OFFSET_T, OFFSET_R = 0.05, 2.0


def revisit_pairs(root: Path) -> list[tuple[str, str]]:
    """Every pair of scans of one room (``sceneXXXX_YY``) in the votenet folder, sorted."""
    folder = root / "scannet_votenet_instances"
    scenes = sorted(p.name[:12] for p in folder.glob("scene*_vert.npy"))
    rooms: dict[str, list[str]] = {}
    for s in scenes:
        rooms.setdefault(s[:9], []).append(s)
    return [pair for r in sorted(rooms) for pair in itertools.combinations(rooms[r], 2)]


def load_labelled(root: Path, scene: str):
    """(points (N, 3) m, colours (N, 3) in [0, 1], NYU40 labels (N,)) of one votenet scan."""
    folder = root / "scannet_votenet_instances"
    v = np.load(folder / f"{scene}_vert.npy").astype(np.float64)
    return v[:, :3], v[:, 3:6] / 255.0, np.load(folder / f"{scene}_sem_label.npy")


def structure_agreement(ref_pts, ref_sem, res_pts, res_sem, m) -> tuple[float, float]:
    """(point-to-plane RMS m of the rescan's structure points, moved by ``m``, that have reference
    structure within 10 cm; share of its wall points that have). Normals of the reference
    structure by PCA over 10 cm."""
    import open3d as o3d
    a = ref_pts[np.isin(ref_sem, STRUCTURE)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    nrm = np.asarray(pcd.normals)
    sel = np.isin(res_sem, STRUCTURE)
    q = transform_points(m, res_pts[sel])
    d, j = cKDTree(a).query(q, distance_upper_bound=REACH)
    hit = np.isfinite(d)
    if not hit.any():
        return float("inf"), 0.0
    p2p = np.abs(np.einsum("ij,ij->i", q[hit] - a[j[hit]], nrm[j[hit]]))
    walls = res_sem[sel] == 1
    return float(np.sqrt(np.mean(p2p ** 2))), float(hit[walls].mean()) if walls.any() else 0.0


def random_offset(rng: np.random.Generator, max_t: float = 3.0, max_tilt: float = 2.0) -> np.ndarray:
    """A 4x4 rigid offset: any yaw, a tilt up to ``max_tilt`` deg about a random horizontal axis,
    a translation of random direction and length up to ``max_t`` m."""
    axis = np.r_[rng.normal(size=2), 0.0]
    tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, max_tilt)))
    r = tilt * Rotation.from_euler("z", rng.uniform(0, 360), degrees=True)
    t = rng.normal(size=3)
    m = np.eye(4)
    m[:3, :3] = r.as_matrix()
    m[:3, 3] = t / np.linalg.norm(t) * rng.uniform(0, max_t)
    return m


def residual_offset(rng: np.random.Generator) -> np.ndarray:
    """A 4x4 residual misalignment: 0.2-1 deg about a random axis, 0.5-2 cm in a random direction."""
    axis = rng.normal(size=3)
    r = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0.2, 1.0)))
    t = rng.normal(size=3)
    m = np.eye(4)
    m[:3, :3] = r.as_matrix()
    m[:3, 3] = t / np.linalg.norm(t) * rng.uniform(0.005, 0.02)
    return m


def transform_error(found: np.ndarray, true: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """(largest displacement m over the bounding box of ``points`` (N, 3), rotation deg) of
    ``found`` against ``true`` (both rescan -> reference)."""
    d = found @ np.linalg.inv(true)
    return max_motion(d, points), rotation_angle_deg(d)


def _trial(ref_pts, res_pts, cfg, true=None) -> dict:
    t0 = time.perf_counter()
    try:
        al = align_scans(ref_pts, res_pts, cfg)
    except InputError as exc:
        return {"error": exc.code, "seconds": time.perf_counter() - t0, "ok": False}
    out = {"method": al.method, "overlap": al.overlap, "confidence": al.confidence, "seconds": al.seconds,
           "matrix": al.matrix}
    if true is not None:
        t_err, r_err = transform_error(al.matrix, true, res_pts)
        out.update(t_err=t_err, r_err=r_err, ok=bool(t_err <= OFFSET_T and r_err <= OFFSET_R))
    return out


def _structure_inside(result, ref_pts, ref_sem, res_pts, res_sem, m) -> float:
    """Share of the structure points (both scans' working points, labelled by their nearest
    labelled point) inside reported objects."""
    inside = {0: np.zeros(len(result.reference_points), bool), 1: np.zeros(len(result.rescan_points), bool)}
    for o in result.objects:
        if o.reference is not None:
            inside[0][o.reference.index] = True
        if o.rescan is not None:
            inside[1][o.rescan.index] = True
    total = hit = 0
    for k, (work, pts, sem) in enumerate(((result.reference_points, ref_pts, ref_sem),
                                          (result.rescan_points, transform_points(m, res_pts), res_sem))):
        _, j = cKDTree(pts).query(work)
        st = np.isin(sem[j], STRUCTURE)
        total += int(st.sum())
        hit += int((st & inside[k]).sum())
    return hit / max(total, 1)


def run_align_suite(data_root: str | Path | None = None, offsets: int = 2, seed: int = 0, detect: bool = False,
                    detect_pairs: int = 2, synthetic: bool = True,
                    log: Callable[[str], None] | None = None) -> dict:
    """All trials; returns {"rows": [summary per group], "trials": {group: [per-trial dicts]}}."""
    root = Path(data_root) if data_root else default_data_root()
    rng = np.random.default_rng(seed)
    cfg = AlignmentConfig()
    trials: dict[str, list[dict]] = {"revisits": [], "offset-real": [], "offset-synthetic": [], "residual": [],
                                     "detection": []}
    pairs = revisit_pairs(root) if (root / "scannet_votenet_instances").is_dir() else []
    for a, b in pairs:
        ref_pts, ref_col, ref_sem = load_labelled(root, a)
        res_pts, res_col, res_sem = load_labelled(root, b)
        t = _trial(ref_pts, res_pts, cfg)
        t["pair"] = f"{a}/{b}"
        if "matrix" in t:
            rms, walls = structure_agreement(ref_pts, ref_sem, res_pts, res_sem, t["matrix"])
            t.update(structure_rms_m=rms, wall_share=walls, ok=bool(rms <= RMS_MAX and walls >= WALL_MIN))
            if detect:
                from ..pipeline import detect_changes
                r = detect_changes(scan_from_arrays(ref_pts, ref_col, None), scan_from_arrays(res_pts, res_col, None))
                t["structure_inside"] = _structure_inside(r, ref_pts, ref_sem, res_pts, res_sem,
                                                          np.array(r.inputs["alignment"]["matrix"]))
                t["objects"] = len(r.objects)
            for _ in range(offsets):    # the found alignment as the truth, the rescan moved away from it
                off = random_offset(rng)
                moved = transform_points(np.linalg.inv(off), res_pts)
                o = _trial(ref_pts, moved, cfg, t["matrix"] @ off)
                o["pair"] = t["pair"]
                trials["offset-real"].append(o)
                if log:
                    log(f"  offset {t['pair']}: {_brief(o)}")
        trials["revisits"].append(t)
        if log:
            log(f"revisit {t['pair']}: {_brief(t)}")
    if synthetic:
        from .bench import full_suite
        from .synth import SynthConfig, make_pair
        for i, case in enumerate(full_suite()):
            pair = make_pair(case.seed, SynthConfig(**{"num_views": 8, **case.synth}))
            r, s = pair.reference, pair.rescan
            ref = scan_from_arrays(r.points, r.colors, r.triangles)
            res = scan_from_arrays(s.points, s.colors, s.triangles)
            base = np.linalg.inv(pair.misalignment)           # the rescan file -> reference
            off = random_offset(rng)
            o = _trial(ref.points, transform_points(np.linalg.inv(off), res.points), cfg, base @ off)
            o["pair"] = case.name
            trials["offset-synthetic"].append(o)
            res_off = residual_offset(rng)
            moved = transform_points(np.linalg.inv(res_off), res.points)
            q = _trial(ref.points, moved, AlignmentConfig(mode="refine"), base @ res_off)
            q["pair"] = case.name
            q["off_t_err"], q["off_r_err"] = transform_error(np.eye(4), base @ res_off, moved)
            if "t_err" in q:   # a residual is removed when at most 5 mm / 0.1 deg are left
                q["ok"] = bool(q["t_err"] <= 0.005 and q["r_err"] <= 0.1)
            trials["residual"].append(q)
            if log:
                log(f"synthetic {case.name}: offset {_brief(o)}; residual refine {_brief(q)} "
                    f"(off {100 * q['off_t_err']:.1f} cm / {q['off_r_err']:.2f} deg)")
            if detect and i < detect_pairs:
                trials["detection"].append(_detect_synthetic(case, off, res_off, log))
    return {"rows": summary(trials), "trials": trials}


def _brief(t: dict) -> str:
    if "error" in t:
        return f"refused ({t['error']}), {t['seconds']:.2f} s"
    parts = [t["method"], f"overlap {t['overlap']:.2f}", f"{t['seconds']:.2f} s"]
    if "t_err" in t:
        parts.append(f"err {100 * t['t_err']:.1f} cm / {t['r_err']:.2f} deg")
    if "structure_rms_m" in t:
        parts.append(f"structure {100 * t['structure_rms_m']:.1f} cm, walls {t['wall_share']:.2f}")
    if "structure_inside" in t:
        parts.append(f"structure in objects {100 * t['structure_inside']:.2f} %")
    return ", ".join(parts) + (" ok" if t.get("ok") else " FAILED")


def _detect_synthetic(case, off: np.ndarray, res_off: np.ndarray, log) -> dict:
    """One synthetic pair end to end: pre-aligned (auto), large offset (auto), residual offset
    with the exact transform (off), with refine, with off: {variant: evaluate_pair figures}."""
    import tempfile

    from .bench import prepare_case
    from ..io import load_scan
    from .metrics import evaluate_pair, load_objects
    from ..pipeline import detect_changes, transform_scan
    cache = Path(os.environ.get("OCM_BENCH_CACHE", "var/bench-cache"))
    cache.mkdir(parents=True, exist_ok=True)
    folder = prepare_case(case, cache)
    truth = load_objects(folder / "ground_truth")
    ref = load_scan(folder / "reference.ply")
    res = load_scan(folder / "rescan.ply")
    away = transform_scan(res, np.linalg.inv(off))
    variants = {"pre-aligned": (res, "auto", None), "offset+auto": (away, "auto", None),
                "residual+exact": (transform_scan(res, np.linalg.inv(res_off)), "off", res_off),
                "residual+refine": (transform_scan(res, np.linalg.inv(res_off)), "refine", None),
                "residual+off": (transform_scan(res, np.linalg.inv(res_off)), "off", None)}
    out = {"pair": case.name}
    for name, (scan, mode, given) in variants.items():
        cfg = PipelineConfig.model_validate({"alignment": {"mode": mode}})
        r = detect_changes(ref, scan, poses=folder / "poses.json", config=cfg, rescan_to_reference=given)
        with tempfile.TemporaryDirectory() as tmp:
            r.write(tmp)
            ev = evaluate_pair(load_objects(tmp), truth)
        out[name] = {k: ev.get(k) for k in ("mean_iou", "discovery", "precision", "recall", "fp_objects")}
        if log:
            log(f"  detect {case.name} {name}: " + ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}"
                                                         for k, v in out[name].items()))
    return out


def summary(trials: dict) -> list[dict]:
    """One row per group: trials, success rate, median / max errors and seconds."""
    rows = []
    for group in ("revisits", "offset-real", "offset-synthetic", "residual"):
        ts = trials.get(group) or []
        if not ts:
            continue
        ok = [t for t in ts if t.get("ok")]
        secs = [t["seconds"] for t in ts]
        row = {"group": group, "trials": len(ts), "success": len(ok) / len(ts),
               "refused": sum("error" in t for t in ts), "median_s": float(np.median(secs)),
               "max_s": float(np.max(secs))}
        errs = [t for t in ts if "t_err" in t]
        if errs:
            row["median_t_err_m"] = float(np.median([t["t_err"] for t in errs]))
            row["max_t_err_m"] = float(np.max([t["t_err"] for t in errs]))
            row["median_r_err_deg"] = float(np.median([t["r_err"] for t in errs]))
        if group == "residual":
            row["median_off_t_err_m"] = float(np.median([t["off_t_err"] for t in ts]))
        if group == "revisits":
            st = [t for t in ts if "structure_rms_m" in t]
            row["median_structure_rms_m"] = float(np.median([t["structure_rms_m"] for t in st])) if st else None
            ins = [t["structure_inside"] for t in ts if "structure_inside" in t]
            if ins:
                row["structure_inside_mean"] = float(np.mean(ins))
                row["structure_inside_max"] = float(np.max(ins))
                row["structure_inside_ok"] = sum(v <= 0.01 for v in ins) / len(ins)
        rows.append(row)
    return rows


def format_align(report: dict, fmt: str = "table") -> str:
    """The summary rows (and the detection comparisons) as a text or markdown table, or JSON."""
    import json
    if fmt == "json":
        return json.dumps({"rows": report["rows"], "detection": report["trials"].get("detection", [])}, indent=2,
                          default=float)
    cols = [("group", "group"), ("trials", "n"), ("success", "success"), ("refused", "refused"),
            ("median_t_err_m", "t_err med m"), ("max_t_err_m", "t_err max m"), ("median_r_err_deg", "r_err med deg"),
            ("median_off_t_err_m", "off t_err m"), ("median_structure_rms_m", "struct rms m"),
            ("structure_inside_mean", "struct in obj"), ("structure_inside_ok", "<=1% share"),
            ("median_s", "s med"), ("max_s", "s max")]

    def cell(v):
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))
    rows = [[cell(r.get(k)) for k, _ in cols] for r in report["rows"]]
    heads = [h for _, h in cols]
    det = report["trials"].get("detection", [])
    if fmt == "markdown":
        lines = ["| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
        lines = ["  ".join(h.ljust(x) for h, x in zip(heads, w))] + ["  ".join(c.ljust(x) for c, x in zip(r, w))
                                                                     for r in rows]
    for d in det:
        lines.append("")
        lines.append(f"detection {d['pair']}: " + "; ".join(
            f"{k} mIoU {_n(v['mean_iou'])} disc {_n(v['discovery'])} prec {_n(v['precision'])}"
            for k, v in d.items() if k != "pair"))
    return "\n".join(lines)


def _n(v) -> str:
    return "-" if v is None else f"{v:.2f}"
