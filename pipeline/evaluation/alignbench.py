"""The alignment benchmark: ``ocm bench --suite align``.

Three groups of trials, each scored on the alignment stage alone (:func:`pipeline.alignment.align_scans`,
default config), and, with ``detect=True``, on the detection that follows:

``revisits``
    every pair of real ScanNet scans of one room in ``../shared/data/scannet_votenet_instances/``
    (real revisits, not registered to each other, furniture really moved), as stored. There is
    no ground-truth transform: a pair succeeds when the structure (NYU40 wall, floor, ceiling) of
    both scans agrees after alignment: point-to-plane RMS <= 3 cm over the rescan's structure
    points that have reference structure within 10 cm, and at least half of its wall points have
    (a wrong turn of a room keeps its floor in place). Reported with it, to tell misalignment
    from scans that disagree: the distribution of the |residuals| (median, 90th percentile,
    share beyond 3 cm, RMS of the best 90 %) and the RMS of the best rigid fit of the labelled
    structure itself near the found pose (:func:`best_structure_fit`; the lowest the criterion's
    RMS can get, which the alignment, never seeing labels, can only approach). With ``detect``:
    the share of structure points inside reported objects (target <= 1 %).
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

Every group reports the stage's seconds and, over the trials where it ran, the global search's
(``Alignment.search_seconds``): how many trials searched, median and max.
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


def _reference_structure(ref_pts, ref_sem):
    """(points (S, 3), PCA normals over 10 cm (S, 3), cKDTree) of the reference's structure."""
    import open3d as o3d
    a = ref_pts[np.isin(ref_sem, STRUCTURE)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    return a, np.asarray(pcd.normals), cKDTree(a)


def _structure_residuals(ref_struct, res_struct, m):
    """Signed point-to-plane residuals (m) of the rescan's structure points (R, 3) moved by ``m``
    that have reference structure within 10 cm, and the (R,) mask of those that have."""
    a, nrm, tree = ref_struct
    q = transform_points(m, res_struct)
    d, j = tree.query(q, distance_upper_bound=REACH)
    hit = np.isfinite(d)
    return np.einsum("ij,ij->i", q[hit] - a[j[hit]], nrm[j[hit]]), hit


def structure_agreement(ref_pts, ref_sem, res_pts, res_sem, m) -> tuple[float, float]:
    """(point-to-plane RMS m of the rescan's structure points, moved by ``m``, that have reference
    structure within 10 cm; share of its wall points that have). Normals of the reference
    structure by PCA over 10 cm."""
    sel = np.isin(res_sem, STRUCTURE)
    r, hit = _structure_residuals(_reference_structure(ref_pts, ref_sem), res_pts[sel], m)
    if not hit.any():
        return float("inf"), 0.0
    walls = res_sem[sel] == 1
    return float(np.sqrt(np.mean(r ** 2))), float(hit[walls].mean()) if walls.any() else 0.0


def best_structure_fit(ref_struct, res_struct, m, iterations: int = 50) -> np.ndarray:
    """The rigid 4x4 nearest ``m`` that minimises the structure RMS itself: point-to-plane least
    squares of the rescan's labelled structure (R, 3) onto the reference's (``ref_struct`` from
    :func:`_reference_structure`), correspondences within 10 cm, iterated from ``m``. It uses the
    labels the alignment never sees: the lowest RMS a rigid alignment can reach near ``m``, the
    yardstick for how far two real reconstructions of one room disagree."""
    from scipy.spatial.transform import Rotation
    a, nrm, tree = ref_struct
    m = np.asarray(m, dtype=np.float64).copy()
    for _ in range(iterations):
        q = transform_points(m, res_struct)
        d, j = tree.query(q, distance_upper_bound=REACH)
        hit = np.isfinite(d)
        if hit.sum() < 6:
            break
        qh, p, n = q[hit], a[j[hit]], nrm[j[hit]]
        jac = np.c_[np.cross(qh, n), n]
        x = -np.linalg.lstsq(jac, np.einsum("ij,ij->i", qh - p, n), rcond=None)[0]
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        step[:3, 3] = x[3:]
        m = step @ m
        if np.abs(x).max() < 1e-6:
            break
    return m


def structure_report(ref_pts, ref_sem, res_pts, res_sem, m) -> dict:
    """The revisit figures of one found alignment ``m``: the structure RMS and wall share of
    :func:`structure_agreement` with the residuals' distribution (median and 90th percentile of
    |residual|, share beyond 3 cm, RMS of the best 90 %), and the same RMS and median after
    :func:`best_structure_fit` with how far that fit is from ``m`` (largest displacement m over
    the rescan's box, deg)."""
    ref_struct = _reference_structure(ref_pts, ref_sem)
    sel = np.isin(res_sem, STRUCTURE)
    r, hit = _structure_residuals(ref_struct, res_pts[sel], m)
    if not hit.any():
        return {"structure_rms_m": float("inf"), "wall_share": 0.0}
    walls = res_sem[sel] == 1
    ab = np.sort(np.abs(r))
    fit = best_structure_fit(ref_struct, res_pts[sel], m)
    rf, _ = _structure_residuals(ref_struct, res_pts[sel], fit)
    f_t, f_r = transform_error(fit, m, res_pts)
    _, hit_fit = _structure_residuals(ref_struct, res_pts[sel], fit)
    return {"structure_rms_m": float(np.sqrt(np.mean(r ** 2))),
            "wall_share": float(hit[walls].mean()) if walls.any() else 0.0,
            "structure_median_m": float(np.median(ab)), "structure_p90_m": float(np.percentile(ab, 90)),
            "structure_beyond_3cm": float((ab > RMS_MAX).mean()),
            "structure_trim90_rms_m": float(np.sqrt(np.mean(ab[: max(1, int(0.9 * len(ab)))] ** 2))),
            "best_fit_rms_m": float(np.sqrt(np.mean(rf ** 2))), "best_fit_median_m": float(np.median(np.abs(rf))),
            "best_fit_t_m": f_t, "best_fit_r_deg": f_r,
            "best_fit_wall_share": float(hit_fit[walls].mean()) if walls.any() else 0.0}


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
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        al = align_scans(ref_pts, res_pts, cfg)
    except InputError as exc:
        return {"error": exc.code, "seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                "ok": False}
    # cpu_s: the process's CPU seconds (all threads), less bent by other load than the wall seconds
    out = {"method": al.method, "overlap": al.overlap, "confidence": al.confidence, "seconds": al.seconds,
           "cpu_s": time.process_time() - c0, "search_s": al.search_seconds, "matrix": al.matrix}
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
            t.update(structure_report(ref_pts, ref_sem, res_pts, res_sem, t["matrix"]))
            t["ok"] = bool(t["structure_rms_m"] <= RMS_MAX and t["wall_share"] >= WALL_MIN)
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
    parts = [t["method"], f"overlap {t['overlap']:.2f}", f"{t['seconds']:.2f} s"
             + (f" (search {t['search_s']:.2f} s)" if t.get("search_s") is not None else "")
             + (f", cpu {t['cpu_s']:.2f} s" if "cpu_s" in t else "")]
    if "t_err" in t:
        parts.append(f"err {100 * t['t_err']:.1f} cm / {t['r_err']:.2f} deg")
    if "structure_rms_m" in t:
        parts.append(f"structure {100 * t['structure_rms_m']:.2f} cm, walls {t['wall_share']:.2f}")
    if "best_fit_rms_m" in t:
        parts.append(f"|res| median {100 * t['structure_median_m']:.1f} cm, p90 {100 * t['structure_p90_m']:.1f} cm, "
                     f"{100 * t['structure_beyond_3cm']:.0f} % > 3 cm, best-90 % RMS "
                     f"{100 * t['structure_trim90_rms_m']:.1f} cm; best rigid fit on the labels "
                     f"{100 * t['best_fit_rms_m']:.2f} cm ({100 * t['best_fit_t_m']:.1f} cm / "
                     f"{t['best_fit_r_deg']:.2f} deg away, walls {t['best_fit_wall_share']:.2f})")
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
        cpu = [t["cpu_s"] for t in ts if "cpu_s" in t]
        if cpu:
            row.update(cpu_median_s=float(np.median(cpu)), cpu_max_s=float(np.max(cpu)))
        search = [t["search_s"] for t in ts if t.get("search_s") is not None]
        if search:      # the global search, on the trials where it ran
            row.update(searched=len(search), search_median_s=float(np.median(search)),
                       search_max_s=float(np.max(search)))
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
            fits = [t["best_fit_rms_m"] for t in st if "best_fit_rms_m" in t]
            if fits:    # pairs whose best rigid fit on the labelled structure is within the bar
                row["best_fit_within"] = sum(v <= RMS_MAX for v in fits) / len(fits)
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
            ("best_fit_within", "best fit <=3cm"),
            ("structure_inside_mean", "struct in obj"), ("structure_inside_ok", "<=1% share"),
            ("median_s", "s med"), ("max_s", "s max"), ("cpu_median_s", "cpu s med"), ("cpu_max_s", "cpu s max"),
            ("searched", "searched"),
            ("search_median_s", "search s med"), ("search_max_s", "search s max")]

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
