"""Viewer benchmark (``make bench-viewer``): how soon the browser viewer is interactive on a job
whose scans have about 1M points each.

A seeded synthetic point-cloud pair of ~1M points per scan is run through the service (Redis if
none answers, one worker, the API, on a private queue: scripts/service_stack.py) with the default
configuration; the worker writes the decimated previews (at most ``OCM_PREVIEW_POINTS``, 200000,
per side). The job's page is then opened --runs times in headless Chromium (tests/browser.py,
WebGL by SwiftShader), each time in a fresh context (cold cache, the key already in session
storage), and the bench reports the milliseconds from navigation to the first complete picture
(the page's ``data-ready-ms``; marks per step), the points drawn, the mean time of an
animation frame while orbiting (each frame drawn and read back; as the page does while
dragging: the scan drawn from 50000 of its points at 1 px, the objects at 2 px) and of a full
redraw (every point). Requests not to the service are refused (and reported). The machine's
load average is printed with the figures (SwiftShader renders on the CPU).

Target: ready within 2000 ms on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT / "tests"))

TARGET_MS = 2000


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--spacing", type=float, default=0.0088, help="synthetic sampling (m): 0.0088 gives ~1M points")
    p.add_argument("--config", default=None, help="pipeline config JSON (default: the defaults)")
    args = p.parse_args(argv)
    os.environ.setdefault("OCM_QUEUE", f"ocm-bench-viewer-{uuid.uuid4().hex[:8]}")
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair
    from playwright.sync_api import sync_playwright
    from service_stack import Stack
    from viewer_screenshots import open_browser, submit_and_wait

    with tempfile.TemporaryDirectory(prefix="ocm-bench-viewer-") as tmp:
        pair = make_pair(0, SynthConfig(point_cloud=True, sample_spacing=args.spacing))
        write_pair(pair, tmp)
        n_ref, n_res = len(pair.reference.points), len(pair.rescan.points)
        print(f"pair: {n_ref} / {n_res} points", file=sys.stderr)
        with Stack(concurrency=1) as stack:
            key = stack.new_key("bench")
            t0 = time.time()
            job = submit_and_wait(stack.base_url, key, Path(tmp), "bench/viewer-1M", args.config)
            job_s = time.time() - t0
            if job["status"] != "succeeded":
                print(f"bench-viewer: the job {job['status']}: {job.get('error')}", file=sys.stderr)
                return 1
            preview = json.loads((stack.data_dir / "jobs" / job["id"] / "preview" / "preview.json").read_text())
            print(f"job {job['id']} in {job_s:.0f} s; preview {preview['sides']}", file=sys.stderr)
            runs = []
            with sync_playwright() as pw:
                for _ in range(args.runs):
                    b, ctx, refused = open_browser(pw, stack.base_url, key, viewport=(1280, 800))
                    try:
                        page = ctx.new_page()
                        errors: list[str] = []
                        page.on("console", lambda m, errors=errors: m.type == "error" and errors.append(m.text))
                        t = time.perf_counter()
                        page.goto(f"{stack.base_url}/v1/jobs/{job['id']}/view")
                        page.wait_for_selector("body[data-state=ready]", timeout=120_000)
                        wall_ms = (time.perf_counter() - t) * 1000
                        runs.append({"ready_ms": int(page.locator("body").get_attribute("data-ready-ms")),
                                     "wall_ms": round(wall_ms), "marks": page.evaluate("ocmViewer.marks()"),
                                     "frame_ms": round(page.evaluate("ocmViewer.frameMs(20)"), 1),
                                     "frame_ms_full": round(page.evaluate("ocmViewer.frameMs(10, true, false)"), 1),
                                     "points": page.evaluate("ocmViewer.points()"),
                                     "console_errors": errors, "refused": list(refused)})
                        print(f"  ready {runs[-1]['ready_ms']} ms, frame {runs[-1]['frame_ms']} ms orbiting, "
                              f"{runs[-1]['frame_ms_full']} ms full, "
                              f"marks {runs[-1]['marks']}", file=sys.stderr)
                    finally:
                        ctx.close()
                        b.close()
    ready = [r["ready_ms"] for r in runs]
    row = {"bench": "viewer", "points_reference": n_ref, "points_rescan": n_res,
           "preview_points": {k: v["points"] for k, v in preview["sides"].items()},
           "working_points": {k: v["working_points"] for k, v in preview["sides"].items()},
           "job_s": round(job_s, 1), "runs": runs, "ready_ms_median": statistics.median(ready),
           "ready_ms_max": max(ready), "frame_ms_median": statistics.median(r["frame_ms"] for r in runs),
           "frame_ms_full_median": statistics.median(r["frame_ms_full"] for r in runs),
           "cpus": os.cpu_count(), "machine": platform.machine(),
           "load_avg": [round(x, 1) for x in os.getloadavg()], "target_ms": TARGET_MS,
           "within_target": statistics.median(ready) <= TARGET_MS,
           "clean": all(not r["console_errors"] and not r["refused"] for r in runs)}
    print(json.dumps(row))
    print(f"viewer on a {n_ref}-point scan: ready in {row['ready_ms_median']:.0f} ms (median of {len(runs)}; "
          f"max {row['ready_ms_max']}), {row['frame_ms_median']} ms a frame orbiting ("
          f"{row['frame_ms_full_median']} ms a full redraw), "
          f"{runs[0]['points']} points drawn; "
          f"target {TARGET_MS} ms: {'met' if row['within_target'] else 'NOT met'} (load average "
          f"{row['load_avg'][0]} on {row['cpus']} CPUs)", file=sys.stderr)
    return 0 if row["clean"] else 1


if __name__ == "__main__":
    sys.exit(main())
