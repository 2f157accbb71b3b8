"""A scene's revisit against a full pair job on the same scans, through the service.

    python scripts/bench_scene.py [--repeat 3] [--json FILE]

Builds the tests' semi-real visits of a real ScanNet room (tests/scene_visits.py; needs
../shared/data), starts Redis if none answers, one worker (concurrency 1) and the API
(scripts/service_stack.py), then, alternating, ``--repeat`` times: a pair job (reference.ply +
visit1.ply) and a revisit of a scene made from reference.ply (visit1.ply again), after one revisit
that fills the scene's reference cache. Job time: the worker's time on the job (started_at to
finished_at of the job resource: both scans loaded, every stage, the result written). Prints one
JSON line: per kind the job times, their median, and the revisit's median as a share of the pair's;
per kind the median seconds of each pipeline stage (result.json's ``timings_s``) and the median
time of the job outside the pipeline (job time - pipeline total: progress writes, result files,
previews, finishing).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))
from service_stack import Stack  # noqa: E402


def _wait(c, jid: str) -> dict:
    while True:
        j = c.get(f"/v1/jobs/{jid}").json()
        if j["status"] in ("succeeded", "failed", "cancelled"):
            if j["status"] != "succeeded":
                raise SystemExit(f"job {jid} {j['status']}: {j.get('error')}")
            return j
        time.sleep(0.2)


def _seconds(j: dict) -> float:
    return (datetime.fromisoformat(j["finished_at"]) - datetime.fromisoformat(j["started_at"])).total_seconds()


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json", help="also write the line to this file")
    args = p.parse_args(argv)
    import httpx
    from scene_visits import build_visits, data_root

    root = data_root()
    if root is None:
        raise SystemExit("the shared ScanNet rooms are absent (../shared/data/scannet_votenet_instances)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "visits"
        build_visits(root, folder)
        ref, res = folder / "reference.ply", folder / "visit1.ply"
        with Stack(concurrency=1) as stack:
            key = stack.new_key("bench")
            with httpx.Client(base_url=stack.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=60) as c:
                with open(ref, "rb") as fh:
                    sid = c.post("/v1/scenes", files={"reference": ("reference.ply", fh)}).json()["id"]

                def revisit():
                    with open(res, "rb") as fh:
                        r = c.post(f"/v1/scenes/{sid}/revisits", files={"rescan": ("rescan.ply", fh)})
                    return _wait(c, r.json()["id"])

                def pair():
                    with open(ref, "rb") as a, open(res, "rb") as b:
                        r = c.post("/v1/jobs", files={"reference": ("reference.ply", a), "rescan": ("rescan.ply", b)})
                    return _wait(c, r.json()["id"])

                first = revisit()   # fills the scene's reference cache
                times = {"pair": [], "revisit": []}
                stages = {"pair": [], "revisit": []}   # the pipeline's own seconds per stage (result.json)
                summaries = set()
                for _ in range(args.repeat):
                    for kind, fn in (("pair", pair), ("revisit", revisit)):
                        j = fn()
                        times[kind].append(round(_seconds(j), 2))
                        stages[kind].append(c.get(f"/v1/jobs/{j['id']}/result").json()["timings_s"])
                        summaries.add(json.dumps(j["summary"], sort_keys=True))
        med = {k: statistics.median(v) for k, v in times.items()}
        # per kind, the median of each stage's seconds, and the job's time outside the pipeline
        # (reading the job, progress writes, result and preview files, finishing): job - pipeline
        stage_med = {k: {s: round(statistics.median(t.get(s, 0.0) for t in v), 3) for s in v[0]}
                     for k, v in stages.items()}
        outside = {k: round(statistics.median(a - t["total"] for a, t in zip(times[k], stages[k])), 3)
                   for k in times}
        line = {"room": "scene0005_00 (tests/scene_visits.py)", "repeat": args.repeat,
                "first_revisit_s": round(_seconds(first), 2), "pair_s": times["pair"], "revisit_s": times["revisit"],
                "pair_median_s": med["pair"], "revisit_median_s": med["revisit"],
                "revisit_share_of_pair": round(med["revisit"] / med["pair"], 3),
                "pipeline_median_s": stage_med, "outside_pipeline_median_s": outside,
                "same_summary": len(summaries) == 1, "cpus": os.cpu_count(),
                "load_avg_1m": round(os.getloadavg()[0], 2)}
        print(json.dumps(line))
        if args.json:
            Path(args.json).write_text(json.dumps(line, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
