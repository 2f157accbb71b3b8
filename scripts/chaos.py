"""Chaos and fuzz against real processes: ``python scripts/chaos.py [--only NAME ...] [--json FILE]``.

Starts everything it uses (a private redis-server on a free port without persistence, a SQLite
job store in a temporary folder, the API and Celery workers as subprocesses) and stops it all.
Connects only to listeners on 127.0.0.1 that it started itself. Scenarios:

* ``worker-kill``   whole worker (main process and pool, SIGKILL) killed mid-job, --kills times:
                    jobs lost, seconds from the kill to the job running again (default settings:
                    heartbeat timeout 60 s, reconcile interval 15 s).
* ``redis-restart`` Redis killed and restarted empty with 5 queued jobs and 1 running: jobs lost.
* ``api-kill``      the API SIGKILLed during a (throttled) upload, --api-kills times, restarted each
                    time: jobs left queued/running (stuck) once the reconciler has had its turn,
                    staged uploads left behind.
* ``fuzz``          --fuzz bounded random requests (headers, multipart, JSON, paths, PLY/PCD/OBJ/GLB
                    headers): 5xx answers, dropped connections, worker deaths.
* ``ssrf``          the issue's callback_url list at submit, and the delivery-time check with a
                    stubbed resolver: URLs accepted, connections made to the test's own listener.
* ``hang``          Redis SIGSTOPped: seconds until POST /v1/jobs answers (503 expected).
* ``stall``         --stalls uploads that stop sending: the API's file descriptors, /healthz latency,
                    what each stalled client is answered (408 after the idle timeout, or 503 at once
                    above the concurrent-upload bound).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "service"))
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import redis  # noqa: E402

from svc_harness import FAST_CONFIG, SYNTH, Deployment, Proc, free_port, submit, wait_for  # noqa: E402

SLOW_CONFIG = {"input": {"sample_spacing": 0.03}, "registration": {"ransac_iterations": 1500}}
FINAL = ("succeeded", "failed", "cancelled")


def log(msg: str) -> None:
    print(f"[chaos {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


class PrivateRedis:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc = None
        self.n = 0
        self.start()

    def start(self):
        self.n += 1
        self.proc = Proc([shutil.which("redis-server"), "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                          "--appendonly", "no"], dict(os.environ), self.tmp / f"redis-{self.n}.log")
        wait_for(self.ping, 15, what="redis-server")

    def ping(self) -> bool:
        try:
            return redis.Redis(port=self.port, socket_connect_timeout=0.5, socket_timeout=0.5).ping()
        except redis.RedisError:
            return False

    def stop(self):
        if self.proc:
            self.proc.kill_group(signal.SIGCONT)
            self.proc.stop()


class Env:
    """One deployment on the private Redis; every scenario gets a fresh one."""

    def __init__(self, root: Path, rds: PrivateRedis, pair: dict, **env):
        self.root, self.rds, self.pair = root, rds, pair
        tmp = root / f"dep-{uuid.uuid4().hex[:6]}"
        tmp.mkdir()
        self.d = Deployment(tmp, f"sqlite:///{tmp / 'ocm.sqlite3'}", OCM_BROKER_URL=rds.url, **env)

    def __enter__(self):
        return self.d

    def __exit__(self, *exc):
        self.d.stop()


def job_of(d: Deployment, jid: str) -> dict:
    from service import jobstore

    j = jobstore.get(d.db_url, jid)
    return {"status": j.status, "attempts": j.attempts, "stage": j.stage, "worker": j.worker} if j else {}


def wait_mid_run(d: Deployment, jid: str, attempt: int, timeout: float = 300) -> None:
    def ready():
        j = job_of(d, jid)
        if j["status"] in FINAL:
            raise RuntimeError(f"job ended before the kill: {j}")
        return j["status"] == "running" and j["attempts"] == attempt and j["stage"] not in (None, "load", "views")

    wait_for(ready, timeout, 0.1, "a job mid-run")


def wait_final(d: Deployment, jid: str, timeout: float) -> dict:
    return wait_for(lambda: (j := job_of(d, jid)) and j["status"] in FINAL and j, timeout, 0.5, f"job {jid} to end")


# --- scenarios --------------------------------------------------------------------------------------

def worker_kill(root, rds, pair, kills: int) -> dict:
    out = {"kills": kills, "lost": 0, "recovery_s": [], "statuses": []}
    with Env(root, rds, pair) as d:  # default heartbeat/reconcile settings
        d.start_api()
        key = d.new_key("chaos")
        workers = [d.start_worker(concurrency=1), d.start_worker(concurrency=1)]
        with d.client(key) as c:
            for i in range(kills):
                jid = submit(c, pair, config=SLOW_CONFIG).json()["id"]
                wait_mid_run(d, jid, 1)
                node = job_of(d, jid)["worker"].rsplit(":", 1)[0]
                owner = next(w for w in workers if _node(w) == node)
                owner.kill_group(signal.SIGKILL)
                t0 = time.time()
                workers.remove(owner)
                workers.append(d.start_worker(concurrency=1))  # capacity back (a restarted machine)
                try:
                    wait_for(lambda: job_of(d, jid)["attempts"] >= 2 and job_of(d, jid)["status"] != "queued",
                             300, 0.5, "the job to run again")
                    out["recovery_s"].append(round(time.time() - t0, 1))
                except TimeoutError:
                    out["recovery_s"].append(None)
                j = wait_final(d, jid, 600)
                out["statuses"].append(j["status"])
                out["lost"] += j["status"] != "succeeded"
                log(f"worker-kill {i + 1}/{kills}: running again after {out['recovery_s'][-1]} s, {j['status']}"
                    f" (attempts {j['attempts']})")
    rec = [r for r in out["recovery_s"] if r is not None]
    out["max_recovery_s"] = max(rec) if rec else None
    out["within_90_s"] = sum(1 for r in rec if r <= 90)
    return out


def _node(w: Proc) -> str:
    """The Celery node name a worker process was started with (-n)."""
    args = list(w.p.args)
    return args[args.index("-n") + 1]


def redis_restart(root, rds, pair) -> dict:
    out = {}
    with Env(root, rds, pair) as d:
        d.start_api()
        key = d.new_key("chaos")
        d.start_worker(concurrency=1)
        with d.client(key) as c:
            running = submit(c, pair, config=SLOW_CONFIG).json()["id"]
            queued = [submit(c, pair).json()["id"] for _ in range(5)]
            wait_mid_run(d, running, 1)
            rds.proc.kill_group(signal.SIGKILL)
            rds.proc.stop()
            t0 = time.time()
            rds.start()  # empty: no persistence
            out["messages_after_restart"] = redis.Redis(port=rds.port).llen(d.queue)
            final = [wait_final(d, j, 900) for j in [running] + queued]
            out["seconds_to_all_final"] = round(time.time() - t0, 1)
            out["statuses"] = [j["status"] for j in final]
            out["lost"] = sum(j["status"] != "succeeded" for j in final)
            log(f"redis-restart: {out}")
    return out


def _slow_body(pair: dict, boundary: str, chunk: int = 16384, pause: float = 0.01):
    parts = []
    for name in ("reference", "rescan", "poses"):
        data = Path(pair[name]).read_bytes()
        parts.append(f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\n"
                     f"Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    parts.append(f"--{boundary}\r\nContent-Disposition: form-data; name=\"config\"\r\n\r\n"
                 f"{json.dumps(FAST_CONFIG)}\r\n--{boundary}--\r\n".encode())
    body = b"".join(parts)

    def gen():
        for i in range(0, len(body), chunk):
            yield body[i:i + chunk]
            time.sleep(pause)

    return gen, len(body)


def api_kill(root, rds, pair, kills: int) -> dict:
    out = {"kills": kills, "answers": [], "stuck": 0, "staged_left": 0}
    with Env(root, rds, pair) as d:  # default settings (grace 30 s, reconcile every 15 s)
        d.start_worker(concurrency=1)
        d.start_api()
        key = d.new_key("chaos")
        # how long one throttled submit takes, to kill at fractions of it (mid-upload .. around the commit)
        boundary = uuid.uuid4().hex
        gen, size = _slow_body(pair, boundary)
        t0 = time.monotonic()
        with httpx.Client(base_url=d.base_url, timeout=60) as c:
            r = c.post("/v1/jobs", content=gen(), headers={"Authorization": f"Bearer {key}", "Content-Length": str(size),
                                                           "Content-Type": f"multipart/form-data; boundary={boundary}"})
        assert r.status_code == 202, r.text
        upload_s = time.monotonic() - t0
        out["upload_s"] = round(upload_s, 2)
        fractions = [0.3, 0.8, 0.95, 0.99, 1.0, 1.02, 1.05][:kills] + [0.5] * max(0, kills - 7)
        out["kill_at_fraction"] = fractions
        for i in range(kills):
            boundary = uuid.uuid4().hex
            gen, size = _slow_body(pair, boundary)
            result = {}

            def send():
                try:
                    with httpx.Client(base_url=d.base_url, timeout=60) as c:
                        r = c.post("/v1/jobs", content=gen(), headers={
                            "Authorization": f"Bearer {key}", "Content-Length": str(size),
                            "Content-Type": f"multipart/form-data; boundary={boundary}",
                            "Idempotency-Key": f"chaos-api-{i}"})
                        result["status"] = r.status_code
                except httpx.HTTPError as e:
                    result["status"] = type(e).__name__

            t = threading.Thread(target=send)
            t.start()
            time.sleep(fractions[i] * upload_s)  # mid-upload, at the end of it, or around the commit
            d.api.kill_group(signal.SIGKILL)
            t.join(60)
            out["answers"].append(result.get("status"))
            d.procs.remove(d.api)
            d.api.stop()
            d.start_api()
            log(f"api-kill {i + 1}/{kills}: client saw {result.get('status')}")
        # one more: the row written, the enqueue never made (what a kill between the two leaves)
        from service.db import QUEUED, Job, new_id, session_scope

        jid = new_id()
        inputs_dir = d.data_dir / "jobs" / jid / "inputs"
        inputs_dir.mkdir(parents=True)
        inputs = {}
        for name in ("reference", "rescan", "poses"):
            ext = "json" if name == "poses" else "ply"
            shutil.copy(pair[name], inputs_dir / f"{name}.{ext}")
            inputs[name] = {"file": f"{name}.{ext}", "kind": ext, "size": 0, "sha256": ""}
        with session_scope(d.db_url) as s:
            s.add(Job(id=jid, tenant="default", status=QUEUED, inputs=inputs, config=FAST_CONFIG))
        from service import jobstore

        def settled():
            with session_scope(d.db_url) as s:
                rows = s.query(Job).all()
            return rows if all(r.status in FINAL for r in rows) else None

        try:
            rows = wait_for(settled, 600, 1.0, "every job to end")
        except TimeoutError:
            with session_scope(d.db_url) as s:
                rows = s.query(Job).all()
        out["jobs"] = len(rows)
        out["stuck"] = sum(r.status not in FINAL for r in rows)
        out["statuses"] = sorted(r.status for r in rows)
        out["row_without_enqueue"] = jobstore.get(d.db_url, jid).status
        out["staged_left"] = len(list((d.data_dir / "uploads").iterdir()))
        log(f"api-kill: {out}")
    return out


def _fuzz_requests(rnd: random.Random, pair: dict, jid: str | None):
    ref = Path(pair["reference"]).read_bytes()[:20000]
    heads = [b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n",
             b"ply\nformat ascii 1.0\n", b"ply\n" + b"\xff" * 50, b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nDATA binary\n",
             b"VERSION .7\nFIELDS x\nDATA binary_compressed\n" + b"\x00" * 30, b"v 0 0 0\nv 1 1 1\nf 1 2 3\n",
             b"glTF\x02\x00\x00\x00\xff\xff\xff\xff", b"glTF" + b"\x00" * 4, b"\x93NUMPY\x01\x00" + b"{" * 80,
             b"OFF\n", b"OFF BINARY\n\x00", b"{" * 5000, b"[" * 100000, b"\x00" * 4096, b"", ref,
             ref[:100] + os.urandom(200)]
    paths = ["/v1/jobs", "/v1/jobs/" + "0" * 32, f"/v1/jobs/{jid}/files/" + "a" * rnd.randint(200, 6000),
             f"/v1/jobs/{jid}/files/../../etc/passwd", f"/v1/jobs/{jid}/files/%00", f"/v1/jobs/{jid}/archive",
             f"/v1/jobs/{jid}/result", "/v1/jobs?cursor=" + "A" * rnd.randint(1, 600), "/v1/jobs?limit=-1",
             "/v1/jobs?status=" + "x" * 300, "/" + "x" * 9000, "/v1/jobs/" + "Z" * 32 + "/events", "/readyz",
             "/metrics", "/openapi.json", f"/v1/jobs/{jid}/files/changes.ply"]
    kind = rnd.choice(["path", "headers", "multipart", "json", "geometry", "boundary"])
    headers = {}
    if kind == "path" or kind == "headers":
        method = rnd.choice(["GET", "GET", "HEAD", "POST", "DELETE", "PUT", "PATCH", "OPTIONS"])
        path = rnd.choice(paths)
        if kind == "headers":
            headers = rnd.choice([{"Range": rnd.choice(["bytes=abc", "bytes=999999999-", "bytes=5-1", "bytes=" + ",".join(
                ["0-1"] * 200), "lines=1-2", "bytes=0-0"])}, {"If-None-Match": rnd.choice(["*", 'W/"x"', '"a", W/"b"', ","])},
                {"If-Modified-Since": rnd.choice(["garbage", "Thu, 01 Jan 1970 00:00:00 GMT", "x" * 500])},
                {"Idempotency-Key": "k" * rnd.randint(1, 400)}, {"Content-Type": "multipart/form-data; boundary=" +
                                                                   "b" * rnd.randint(1, 400)},
                {"Authorization": rnd.choice(["Bearer", "Basic x", "Bearer " + "x" * 5000, "bearer ocm_x"])},
                {"Accept": "*/*" * 300}])
        return method, path, headers, None
    boundary = "b" * (rnd.randint(71, 400) if kind == "boundary" else 16)
    headers["Content-Type"] = f"multipart/form-data; boundary={boundary}"
    parts = []
    fields = ["reference", "rescan", "poses", "rescan_to_reference", "config", "callback_url", "label", "x" * 300]
    for _ in range(rnd.randint(0, 5)):
        name = rnd.choice(fields)
        if kind == "json" or name == "config":
            value = rnd.choice([b'{"registration": {"ransac_iterations": 3000000}}', b"[" * 2000, b'{"a":' * 3000,
                                b"{not json", json.dumps({"input": {"sample_spacing": rnd.choice([-1, 0, 1e-9, 1e9])}}).encode(),
                                b'"\\ud800"', b"\xff\xfe", b"1e999999", b'{"views": {"pitch_deg": [' + b"1," * 500 + b"1]}}"])
        elif kind == "geometry" or name in ("reference", "rescan"):
            value = rnd.choice(heads)
        else:
            value = rnd.choice([b"http://127.0.0.1:1/", b"http://[::1]/\r\nX: y", b"x" * 3000, os.urandom(64)])
        disp = rnd.choice([f'form-data; name="{name}"; filename="f"', f'form-data; name="{name}"',
                           "form-data", f'form-data; name="{name}"; filename="' + "n" * 400 + '"', "attachment"])
        parts.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode() + value + b"\r\n")
    tail = rnd.choice([f"--{boundary}--\r\n".encode(), b"", b"--" + boundary.encode(), os.urandom(30)])
    return "POST", "/v1/jobs", headers, b"".join(parts) + tail


def fuzz(root, rds, pair, n: int, seconds: float) -> dict:
    out = {"requests": 0, "status_5xx": 0, "dropped": 0, "by_status": {}, "worker_deaths": 0, "examples_5xx": []}
    with Env(root, rds, pair, OCM_MAX_UPLOAD_BYTES=1 << 20, OCM_METRICS_TOKEN="chaos-token") as d:
        d.start_api()
        w = d.start_worker(concurrency=1)
        before = set(w.group_pids())
        key = d.new_key("fuzz")
        rnd = random.Random(2024)
        with d.client(key) as c:
            ok = submit(c, pair)
            jid = ok.json()["id"]
            out["first_job"] = wait_final(d, jid, 600)["status"]  # its files are fuzzed too
            t_end = time.time() + seconds
            while out["requests"] < n and time.time() < t_end:
                method, path, headers, body = _fuzz_requests(rnd, pair, jid)
                try:
                    r = c.request(method, path, headers=headers, content=body, timeout=30)
                    code = r.status_code
                    if code >= 500:
                        out["status_5xx"] += 1
                        if len(out["examples_5xx"]) < 5:
                            out["examples_5xx"].append([method, path[:80], code, r.text[:200]])
                    if code == 202 and method == "POST" and path == "/v1/jobs":
                        c.post(f"/v1/jobs/{r.json()['id']}/cancel")  # keep the worker free
                    out["by_status"][str(code)] = out["by_status"].get(str(code), 0) + 1
                except httpx.HTTPError as e:
                    out["dropped"] += 1
                    out["by_status"][type(e).__name__] = out["by_status"].get(type(e).__name__, 0) + 1
                out["requests"] += 1
            time.sleep(2)
        out["worker_alive"] = w.alive()
        out["worker_deaths"] = 0 if w.alive() else 1
        after = set(w.group_pids())
        out["pool_processes_replaced"] = len(before - after)
        log(f"fuzz: {out['requests']} requests, {out['status_5xx']} 5xx, {out['dropped']} dropped, "
            f"by status {out['by_status']}")
    return out


def ssrf(root, rds, pair) -> dict:
    sys.path.insert(0, str(ROOT / "tests" / "service"))
    from test_ssrf import Listener, refused_urls

    out = {}
    ln = Listener()
    try:
        with Env(root, rds, pair) as d:
            d.start_api()
            key = d.new_key("ssrf")
            urls = refused_urls(ln.port) + [f"http://{socket.gethostname()}:{ln.port}/hook"]
            accepted = []
            with d.client(key) as c:
                for u in urls:
                    r = submit(c, pair, config=None, callback_url=u)
                    if r.status_code != 422:
                        accepted.append([u, r.status_code])
            out["urls"] = len(urls)
            out["accepted"] = accepted
            # delivery time: a name that now resolves to loopback (DNS rebinding), stubbed resolver
            from service.db import SUCCEEDED, Job, new_id, session_scope
            from service import jobstore
            from worker.tasks import _deliver

            s = d.settings().model_copy(update={"webhook_max_attempts": 1})
            rebinding = 0
            for addr in ("127.0.0.1", "::1", "169.254.169.254", "10.0.0.1", "::ffff:127.0.0.1", "0.0.0.0"):
                jid = new_id()
                with session_scope(s.db_url) as sess:
                    sess.add(Job(id=jid, tenant="t", status=SUCCEEDED, inputs={},
                                 callback_url=f"http://rebind.example:{ln.port}/hook"))
                _deliver(s, jid, "m", 1, resolver=lambda h, p, a=addr: [a])
                rebinding += jobstore.get(s.db_url, jid).webhook_status == "refused"
            out["rebinding_refused"] = f"{rebinding}/6"
        time.sleep(0.5)
        out["connections"] = ln.accepted
    finally:
        ln.close()
    log(f"ssrf: {out}")
    return out


def hang(root, rds, pair) -> dict:
    out = {}
    with Env(root, rds, pair) as d:
        d.start_api()
        key = d.new_key("hang")
        with d.client(key) as c:
            assert submit(c, pair, config=None).status_code == 202
            os.kill(rds.proc.p.pid, signal.SIGSTOP)
            try:
                times, codes = [], []
                for _ in range(3):
                    t0 = time.monotonic()
                    r = submit(c, pair, config=None)
                    times.append(round(time.monotonic() - t0, 2))
                    codes.append(r.status_code)
                out["submit_s"], out["codes"] = times, codes
            finally:
                os.kill(rds.proc.p.pid, signal.SIGCONT)
    log(f"hang: {out}")
    return out


def stall(root, rds, pair, n: int) -> dict:
    """n stalled uploads at once: what they hold in the API, and how /healthz answers meanwhile."""
    sys.path.insert(0, str(ROOT / "tests" / "service"))
    from test_hardening import _read_status, _stalled_upload

    out = {"stalled": n}
    with Env(root, rds, pair, OCM_BODY_TIMEOUT_S=10) as d:
        d.start_api()
        key = d.new_key("stall")
        pid = d.api.p.pid
        fds = lambda: len(os.listdir(f"/proc/{pid}/fd"))  # noqa: E731
        out["api_fds_idle"] = fds()
        socks = []
        for _ in range(n):
            try:
                socks.append(_stalled_upload(d.base_url, key))
            except OSError:
                break
        time.sleep(2)
        out["api_fds_with_stalls"] = fds()
        t0 = time.monotonic()
        out["healthz_status"] = httpx.get(d.base_url + "/healthz", timeout=30).status_code
        out["healthz_s"] = round(time.monotonic() - t0, 3)
        codes = {}
        for s in socks:
            s.settimeout(20)
            try:
                code, _ = _read_status(s)
            except (OSError, ValueError, IndexError):
                code = "none"
            codes[str(code)] = codes.get(str(code), 0) + 1
        out["answers"] = codes
        for s in socks:
            s.close()
        time.sleep(1)
        out["api_fds_after"] = fds()
    log(f"stall: {out}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", default=None,
                   choices=["worker-kill", "redis-restart", "api-kill", "fuzz", "ssrf", "hang", "stall"])
    p.add_argument("--stalls", type=int, default=500)
    p.add_argument("--kills", type=int, default=10)
    p.add_argument("--api-kills", type=int, default=5)
    p.add_argument("--fuzz", type=int, default=1000)
    p.add_argument("--fuzz-seconds", type=float, default=900)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    only = args.only or ["ssrf", "hang", "stall", "fuzz", "api-kill", "redis-restart", "worker-kill"]
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair

    root = Path(tempfile.mkdtemp(prefix="ocm-chaos-"))
    rds = PrivateRedis(root)
    figures = {}
    t0 = time.time()
    try:
        paths = write_pair(make_pair(1, SynthConfig(**SYNTH)), root / "pair")
        pair = {k: str(paths[k]) for k in ("reference", "rescan", "poses")}
        for name in only:
            t = time.time()
            if name == "worker-kill":
                figures[name] = worker_kill(root, rds, pair, args.kills)
            elif name == "redis-restart":
                figures[name] = redis_restart(root, rds, pair)
            elif name == "api-kill":
                figures[name] = api_kill(root, rds, pair, args.api_kills)
            elif name == "fuzz":
                figures[name] = fuzz(root, rds, pair, args.fuzz, args.fuzz_seconds)
            elif name == "ssrf":
                figures[name] = ssrf(root, rds, pair)
            elif name == "hang":
                figures[name] = hang(root, rds, pair)
            elif name == "stall":
                figures[name] = stall(root, rds, pair, args.stalls)
            figures[name]["seconds"] = round(time.time() - t, 1)
    finally:
        rds.stop()
        shutil.rmtree(root, ignore_errors=True)
    figures["total_seconds"] = round(time.time() - t0, 1)
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
