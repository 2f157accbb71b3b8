"""Speed benchmark (``make bench-speed``): a point-cloud pair of about 100k points per scan,
120 views rendered at 320 x 240, end to end on this machine; prints each stage's seconds.

Target: at most 30 s end to end on the 2-core development machine.

The pair's scans agree, so the pipeline's alignment stage keeps them as they are; the global
search (issue 11: at most 1.5 s for a 100k-point pair) is timed on its own too, on the same two
loaded scans with the rescan turned and shifted by three seeded random offsets (any yaw, up to
3 m, up to 2 deg tilt): its seconds, the stage's seconds and the error against the truth.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import detect_changes  # noqa: E402
from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair  # noqa: E402


def main() -> int:
    target_s = 30.0
    with tempfile.TemporaryDirectory() as tmp:
        pair = make_pair(3, SynthConfig(point_cloud=True, sample_spacing=0.024, num_views=120))
        write_pair(pair, tmp)
        cfg = {"views": {"render_scale": 0.5}}  # the synthetic poses are 640 x 480: rendered at 320 x 240
        t0 = time.perf_counter()
        result = detect_changes(Path(tmp) / "reference.ply", Path(tmp) / "rescan.ply",
                                poses=Path(tmp) / "poses.json", config=cfg)
        wall = time.perf_counter() - t0
        search = alignment_search(Path(tmp))
    inputs = result.inputs
    row = {"bench": "speed", "points_reference": inputs["reference"]["points"],
           "points_rescan": inputs["rescan"]["points"], "views": inputs["views"], "view_size": "320x240",
           "seconds": round(wall, 2), "timings_s": {k: round(v, 2) for k, v in result.timings_s.items()},
           "objects": result.summary(), "cpus": os.cpu_count(), "machine": platform.machine(),
           "target_s": target_s, "within_target": wall <= target_s, "alignment_turned": search}
    print(json.dumps(row))
    stages = ", ".join(f"{k} {v:.1f}" for k, v in result.timings_s.items() if k != "total")
    print(f"{row['points_reference']} + {row['points_rescan']} points, {row['views']} views of 320x240: "
          f"{wall:.1f} s end to end on {os.cpu_count()} cores (target {target_s:.0f} s) - {stages}")
    print(f"alignment with the rescan turned at random ({search['trials']} offsets): stage max "
          f"{search['max_s']:.2f} s, global search max {search['search_max_s']:.2f} s (target "
          f"{search['target_s']:.1f} s), error max {100 * search['max_t_err_m']:.1f} cm / {search['max_r_err_deg']:.2f} deg")
    return 0


def alignment_search(folder: Path, trials: int = 3, seed: int = 0) -> dict:
    """The alignment stage alone on the pair in ``folder`` with its rescan moved away by ``trials``
    seeded random offsets, so that the global search runs: {trials, seconds, search_s (lists),
    max_s, search_max_s, max_t_err_m, max_r_err_deg (against the pose found unmoved), target_s}."""
    import numpy as np

    from pipeline.alignment import align_scans
    from pipeline.config import PipelineConfig
    from pipeline.evaluation.alignbench import random_offset, transform_error
    from pipeline.io import load_scan, transform_points
    cfg = PipelineConfig().alignment
    ref, res = load_scan(folder / "reference.ply"), load_scan(folder / "rescan.ply")
    base = align_scans(ref.points, res.points, cfg, ref.spacing, res.spacing).matrix
    rng = np.random.default_rng(seed)
    secs, search, t_err, r_err = [], [], [], []
    for _ in range(trials):
        off = random_offset(rng)
        moved = transform_points(np.linalg.inv(off), res.points)
        al = align_scans(ref.points, moved, cfg, ref.spacing, res.spacing)
        t, r = transform_error(al.matrix, base @ off, moved)
        secs.append(round(al.seconds, 3))
        search.append(round(al.search_seconds or 0.0, 3))
        t_err.append(t)
        r_err.append(r)
    return {"trials": trials, "points": [len(ref.points), len(res.points)], "seconds": secs, "search_s": search,
            "max_s": max(secs), "search_max_s": max(search), "max_t_err_m": round(max(t_err), 4),
            "max_r_err_deg": round(max(r_err), 3), "target_s": 1.5}


if __name__ == "__main__":
    sys.exit(main())
