"""Three semi-real revisits of one real ScanNet room (scene0005_00, 50k points) for the scene
tests and scripts/bench_scene.py, built with pipeline.evaluation.realscan's editing functions:

- visit 1: a piece of furniture (X) moved (``t1``);
- visit 2: X moved again (``t2``, from where visit 1 had it) and another piece (Y) removed; the
  capture's origin is elsewhere (turned 30 degrees, 1.5 m away: a device's new session);
- visit 3: Y back where it stood; X where visit 2 had it.

Each rescan is a simulated capture (realscan.simulate_rescan: resampled, noisy, slightly
misaligned; no holes or unscanned part, so what changes is the furniture alone).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

ROOM, SEED, Y_RANK = "scene0005_00", 1, 2


def data_root() -> Path | None:
    from pipeline.evaluation.semireal import default_data_root
    root = default_data_root()
    return root if (root / "scannet_votenet_instances" / f"{ROOM}_vert.npy").is_file() else None


def build_visits(root: Path, folder: Path) -> dict:
    """reference.ply, visit1-3.ply and truth.json in ``folder`` (built once); the truth."""
    folder = Path(folder)
    if (folder / "truth.json").is_file():
        return json.loads((folder / "truth.json").read_text())
    from pipeline.evaluation import realscan as rs
    from pipeline.io import transform_points, write_points_ply
    rng = np.random.default_rng(SEED)
    room = rs.load_scannet(Path(root), ROOM)
    ref = rs.Scene(room)
    cands = rs.candidates(room, ref.floor)
    ref.instance = room.instance.copy()
    x, y = cands[0], cands[Y_RANK]
    a1 = rs._scene_copy(ref)
    t1 = rs.place_moved(a1, a1.mask(x), "moved", rng)
    rs._move(a1, x, t1, 0)
    a2 = rs._scene_copy(a1)
    t2 = rs.place_moved(a2, a2.mask(x), "moved", rng)
    rs._move(a2, x, t2, 0)
    a3 = rs._scene_copy(a2)          # visit 3: as visit 2, with Y where it stood
    rs._remove(a2, y)
    params = rs.RescanParams(holes=(0, 0), unscanned=(0.0, 0.0))
    folder.mkdir(parents=True, exist_ok=True)
    write_points_ply(folder / "reference.ply", ref.points, ref.colors)
    truth = {"room": ROOM, "x": int(x), "y": int(y), "t1": t1.tolist(), "t2": t2.tolist(),
             "x_reference": ref.points[ref.mask(x)].mean(0).tolist(),
             "y_reference": ref.points[ref.mask(y)].mean(0).tolist(), "visits": []}
    for k, after in enumerate((a1, a2, a3), start=1):
        idx, sim = rs.simulate_rescan(after.points, after.colors, after.points[after.label >= 0], rng, params)
        mis = sim["misalignment"]
        if k == 2:   # a new session origin
            mis = rs._shift([1.2, -0.9, 0.0]) @ rs._rot_z(math.radians(30), after.points.mean(0)) @ mis
        write_points_ply(folder / f"visit{k}.ply", transform_points(mis, sim["points"]), after.colors[idx])
        truth["visits"].append({"file": f"visit{k}.ply", "misalignment": mis.tolist()})
    (folder / "truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def carried(t, p) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return t[:3, :3] @ np.asarray(p, dtype=float) + t[:3, 3]


def near(a, b, tol: float = 0.15) -> bool:
    return float(np.linalg.norm(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))) <= tol


def track_near(objects: list[dict], point, visit: int = 0) -> dict:
    """The tracked object whose state at ``visit`` stands nearest ``point``."""
    best, dist = None, math.inf
    for o in objects:
        for s in o["states"]:
            if s["visit"] == visit and s.get("centroid"):
                d = float(np.linalg.norm(np.asarray(s["centroid"]) - np.asarray(point)))
                if d < dist:
                    best, dist = o, d
    assert best is not None and dist < 0.3, f"no tracked object near {point} at visit {visit}: {objects}"
    return best
