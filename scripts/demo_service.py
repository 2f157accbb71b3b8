"""The demo through the service: ``python scripts/demo_service.py SAMPLE_DIR``.

SAMPLE_DIR holds reference.ply, rescan.ply and poses.json (e.g. what ``ocm synth`` writes).
Starts Redis if none answers, a worker and the API; submits the pair over HTTP; follows the
job's events; fetches the result and the object files; prints the objects; stops all it
started. Options: --config FILE (the pipeline's JSON config), --keep DIR (keep the result).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_stack import Stack  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sample_dir")
    p.add_argument("--config", help="pipeline config JSON file")
    p.add_argument("--keep", help="write the result folder (archive unpacked) here")
    p.add_argument("--timeout", type=float, default=900)
    args = p.parse_args(argv)
    sample = Path(args.sample_dir)
    for name in ("reference.ply", "rescan.ply"):
        if not (sample / name).is_file():
            print(f"demo: {sample / name} is missing", file=sys.stderr)
            return 2
    import httpx

    with Stack(concurrency=1) as stack:
        key = stack.new_key("demo")
        print(f"service at {stack.base_url} (data {stack.data_dir})", file=sys.stderr)
        with httpx.Client(base_url=stack.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=60) as c:
            files = {"reference": open(sample / "reference.ply", "rb"), "rescan": open(sample / "rescan.ply", "rb")}
            if (sample / "poses.json").is_file():
                files["poses"] = open(sample / "poses.json", "rb")
            data = {"label": f"demo:{sample.name}"}
            if args.config:
                data["config"] = Path(args.config).read_text()
            t0 = time.time()
            r = c.post("/v1/jobs", files=files, data=data)
            for fh in files.values():
                fh.close()
            if r.status_code != 202:
                print(f"demo: submit refused: {r.status_code} {r.text}", file=sys.stderr)
                return 1
            job = r.json()
            print(f"job {job['id']} queued", file=sys.stderr)
            last = None
            with c.stream("GET", f"/v1/jobs/{job['id']}/events", timeout=args.timeout) as s:
                for line in s.iter_lines():
                    if line.startswith("data:"):
                        job = json.loads(line[5:])
                        now = (job["status"], job["progress"]["stage"])
                        if now != last:
                            last = now
                            print(f"  {job['status']:<9} {job['progress']['stage'] or '':<13} "
                                  f"{100 * job['progress']['fraction']:5.1f}%", file=sys.stderr)
            if job["status"] != "succeeded":
                print(f"demo: job {job['status']}: {job['error']}", file=sys.stderr)
                return 1
            result = c.get(f"/v1/jobs/{job['id']}/result").json()
            for o in result["objects"]:  # fetch every object file, as a client would
                for side in ("reference", "rescan"):
                    if o.get(side) and o[side].get("points"):
                        c.get(f"/v1/jobs/{job['id']}/files/{o[side]['points']}").raise_for_status()
            if args.keep:
                import io
                import zipfile

                zipfile.ZipFile(io.BytesIO(c.get(f"/v1/jobs/{job['id']}/archive").content)).extractall(args.keep)
            print(f"done in {time.time() - t0:.1f}s: {job['summary']}")
            print(f"{'id':>3}  {'change':<8} {'score':>6}  {'ref pts':>8} {'rescan pts':>10}")
            for o in result["objects"]:
                rp = (o.get("reference") or {}).get("num_points", "-")
                sp = (o.get("rescan") or {}).get("num_points", "-")
                print(f"{o['id']:>3}  {o['change']:<8} {o.get('score', 0):>6.3f}  {rp:>8} {sp:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
