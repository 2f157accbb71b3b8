"""Throughput of the service: N jobs submitted at once from N parallel clients.

    python scripts/bench_service.py [--jobs 20] [--concurrency 2] [--sample DIR]

Without --sample, a small synthetic pair (pipeline.evaluation.synth: 3x3 m room, one object moved and
one added, point clouds, six views) and the tests' fast config are used. Starts Redis if none answers, one
worker with --concurrency pool processes and the API; prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_stack import Stack  # noqa: E402

FAST_CONFIG = {"input": {"sample_spacing": 0.03}, "descriptor": {"voxel_size": 0.06}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--jobs", type=int, default=20)
    p.add_argument("--concurrency", type=int, default=2)
    p.add_argument("--sample")
    args = p.parse_args(argv)
    import httpx

    with tempfile.TemporaryDirectory() as tmp:
        if args.sample:
            sample, config = Path(args.sample), None
        else:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
            from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair

            sample, config = Path(tmp) / "pair", FAST_CONFIG
            write_pair(make_pair(1, SynthConfig(room_size=(3.0, 3.0), num_objects=2, num_moved=1, num_added=1,
                                                num_removed=0, holes=0, point_cloud=True, sample_spacing=0.03,
                                                num_views=6)), sample)
        with Stack(concurrency=args.concurrency) as stack:
            key = stack.new_key("bench")

            def one(i):
                with httpx.Client(base_url=stack.base_url, headers={"Authorization": f"Bearer {key}"},
                                  timeout=60) as c:
                    files = {n: open(sample / f, "rb") for n, f in
                             (("reference", "reference.ply"), ("rescan", "rescan.ply"), ("poses", "poses.json"))}
                    t = time.time()
                    r = c.post("/v1/jobs", files=files, data={"config": json.dumps(config)} if config else {})
                    for fh in files.values():
                        fh.close()
                    r.raise_for_status()
                    submit_s = time.time() - t
                    jid = r.json()["id"]
                    while True:
                        j = c.get(f"/v1/jobs/{jid}").json()
                        if j["status"] in ("succeeded", "failed", "cancelled"):
                            return j, submit_s, time.time()
                        time.sleep(0.25)

            t0 = time.time()
            with ThreadPoolExecutor(args.jobs) as pool:
                out = list(pool.map(one, range(args.jobs)))
            wall = max(t for _, _, t in out) - t0
            jobs = [j for j, _, _ in out]
            run_s = sorted(j["timings_s"].get("total", 0) for j in jobs)
            print(json.dumps({
                "jobs": args.jobs, "concurrency": args.concurrency, "cpus": os.cpu_count(),
                "succeeded": sum(j["status"] == "succeeded" for j in jobs), "wall_s": round(wall, 1),
                "jobs_per_min": round(60 * args.jobs / wall, 2),
                "submit_s_max": round(max(s for _, s, _ in out), 3),
                "job_run_s_median": run_s[len(run_s) // 2], "job_run_s_max": run_s[-1],
                "load_avg_1m": round(os.getloadavg()[0], 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
