"""Speed benchmark (``make bench-speed``): a point-cloud pair of about 100k points per scan,
120 views rendered at 320 x 240, end to end on this machine; prints each stage's seconds.

Target: at most 30 s end to end on the 2-core development machine.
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
    inputs = result.inputs
    row = {"bench": "speed", "points_reference": inputs["reference"]["points"],
           "points_rescan": inputs["rescan"]["points"], "views": inputs["views"], "view_size": "320x240",
           "seconds": round(wall, 2), "timings_s": {k: round(v, 2) for k, v in result.timings_s.items()},
           "objects": result.summary(), "cpus": os.cpu_count(), "machine": platform.machine(),
           "target_s": target_s, "within_target": wall <= target_s}
    print(json.dumps(row))
    stages = ", ".join(f"{k} {v:.1f}" for k, v in result.timings_s.items() if k != "total")
    print(f"{row['points_reference']} + {row['points_rescan']} points, {row['views']} views of 320x240: "
          f"{wall:.1f} s end to end on {os.cpu_count()} cores (target {target_s:.0f} s) - {stages}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
