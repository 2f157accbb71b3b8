"""Real parts for the service tests: uvicorn and Celery workers in subprocesses, real Redis,
SQLite files and PostgreSQL databases, a webhook receiver over real HTTP.

Every process is started in its own session (process group) and killed as a group by the
fixture that started it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
REDIS_URL = os.environ.get("OCM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
PG_ADMIN_URL = os.environ.get("OCM_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test")

# Small, fast pipeline settings for the tiny synthetic scene of the tests (a few seconds a job; the
# scene has one moved and one added object, and this config finds objects in it).
FAST_CONFIG = {
    "input": {"sample_spacing": 0.03},
    "descriptor": {"voxel_size": 0.06},
}
SYNTH = dict(room_size=(3.0, 3.0), num_objects=2, num_moved=1, num_added=1, num_removed=0, holes=0,
             point_cloud=True, sample_spacing=0.03, num_views=6)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A subprocess in its own process group, output to a log file."""

    def __init__(self, args: list[str], env: dict, log: Path):
        self.log = log
        self.fh = open(log, "ab")
        self.p = subprocess.Popen(args, env=env, cwd=ROOT, stdout=self.fh, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, start_new_session=True)
        self.pgid = self.p.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def alive(self) -> bool:
        return self.p.poll() is None

    def group_pids(self) -> list[int]:
        self.p.poll()  # reap our own child if it died
        out = subprocess.run(["ps", "-eo", "pid=,pgid=,stat="], capture_output=True, text=True).stdout
        rows = (ln.split() for ln in out.splitlines() if ln.strip())
        return [int(a) for a, b, st in rows if int(b) == self.pgid and not st.startswith("Z")]

    def children(self) -> list[int]:
        out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(self.p.pid)], capture_output=True, text=True).stdout
        return [int(x) for x in out.split()]

    def kill_group(self, sig=signal.SIGKILL) -> None:
        try:
            os.killpg(self.pgid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 15) -> None:
        if self.alive():
            self.kill_group(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        self.kill_group(signal.SIGKILL)  # whatever is left of the group (pool children too)
        try:
            self.p.wait(5)
        except subprocess.TimeoutExpired:
            pass
        deadline = time.time() + 10
        while self.group_pids() and time.time() < deadline:
            time.sleep(0.1)
        self.fh.close()


def wait_for(pred, timeout: float, interval: float = 0.2, what: str = "condition"):
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout}s waiting for {what}")


class Deployment:
    """One service: settings (env), data folder, API and worker processes, keys."""

    def __init__(self, tmp: Path, db_url: str, **env):
        self.tmp = tmp
        self.data_dir = tmp / "data"
        self.queue = f"ocm-test-{uuid.uuid4().hex[:10]}"
        self.db_url = db_url
        inherited = {k: v for k, v in os.environ.items() if not k.startswith("OCM_")}  # auth: the default (on)
        self.env = {**inherited, "OCM_DATA_DIR": str(self.data_dir), "OCM_DATABASE_URL": db_url,
                    "OCM_BROKER_URL": REDIS_URL, "OCM_QUEUE": self.queue,
                    "OCM_LOG_JSON": "true", "OCM_PROGRESS_INTERVAL_S": "0.2", "OCM_SSE_POLL_S": "0.2",
                    "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        self.env.update({k: str(v) for k, v in env.items()})
        self.procs: list[Proc] = []
        self.api: Proc | None = None
        self.base_url = None
        self.workers: list[Proc] = []

    def settings(self):
        from service.settings import Settings

        return Settings(**{k[4:].lower(): v for k, v in self.env.items() if k.startswith("OCM_") and
                           k[4:].lower() in Settings.model_fields})

    def start_api(self) -> str:
        port = free_port()
        # `ocm serve`, as deployed (uvicorn with the service's HTTP protocol: problem+json 400s)
        self.api = Proc([PY, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)], self.env,
                        self.tmp / f"api-{port}.log")
        self.procs.append(self.api)
        self.base_url = f"http://127.0.0.1:{port}"

        def up():
            if not self.api.alive():
                raise RuntimeError("API exited:\n" + self.api.text()[-3000:])
            try:
                return httpx.get(self.base_url + "/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 60, what="the API")
        return self.base_url

    def start_worker(self, concurrency: int = 1, **env) -> Proc:
        n = len(self.workers)
        e = {**self.env, **{k: str(v) for k, v in env.items()}}
        w = Proc([PY, "-m", "service.cli", "worker", "--concurrency", str(concurrency), "-n",
                  f"w{n}-{uuid.uuid4().hex[:6]}@test"], e, self.tmp / f"worker-{n}.log")
        self.procs.append(w)
        self.workers.append(w)

        def ready():
            if not w.alive():
                raise RuntimeError("worker exited:\n" + w.text()[-3000:])
            return " ready." in w.text()

        wait_for(ready, 120, what="the worker")
        return w

    def cli(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        r = subprocess.run([PY, "-m", "service.cli", *args], env=self.env, cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        if check and r.returncode != 0:
            raise RuntimeError(f"ocm {' '.join(args)} failed: {r.stderr}")
        return r

    def new_key(self, tenant: str) -> str:
        return self.cli("keys", "create", "--tenant", tenant).stdout.strip().splitlines()[-1]

    def client(self, key: str | None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=30)

    def stop(self) -> None:
        for p in reversed(self.procs):
            p.stop()
        import redis

        r = redis.Redis.from_url(REDIS_URL)
        # unacknowledged messages of this deployment's queues (a killed worker's job) would be
        # restored by any other worker on this Redis after the visibility timeout: drop them first
        mine = {self.queue, self.queue + ".webhooks"}
        for tag, raw in r.hscan_iter("unacked"):
            try:
                routing_key = json.loads(raw)[2]
            except (ValueError, IndexError, TypeError):
                continue
            if routing_key in mine:
                r.hdel("unacked", tag)
                r.zrem("unacked_index", tag)
        r.delete(*mine)
        for k in r.scan_iter(f"*{self.queue}*"):
            r.delete(k)


def wait_mid_run(client, jid: str, attempt: int, timeout: float = 180.0, interval: float = 0.1):
    """The job once its attempt ``attempt`` is running past load/views (to kill its worker then);
    fails when the job ends first."""
    def ready():
        j = client.get(f"/v1/jobs/{jid}").json()
        assert j["status"] not in ("succeeded", "failed", "cancelled"), f"job ended before it was killed: {j}"
        return j if (j["status"] == "running" and j["attempts"] == attempt
                     and j["progress"]["stage"] not in (None, "load", "views")) else None

    return wait_for(ready, timeout, interval, f"attempt {attempt} to be mid-run")

def submit(client: httpx.Client, pair: dict, config: dict | None = FAST_CONFIG, headers: dict | None = None,
           **fields) -> httpx.Response:
    files = {}
    handles = []
    for name in ("reference", "rescan", "poses", "rescan_to_reference"):
        if pair.get(name):
            fh = open(pair[name], "rb")
            handles.append(fh)
            files[name] = (Path(pair[name]).name, fh, "application/octet-stream")
    data = {k: v for k, v in fields.items() if v is not None}
    if config is not None:
        data["config"] = json.dumps(config)
    try:
        return client.post("/v1/jobs", files=files, data=data, headers=headers or {})
    finally:
        for fh in handles:
            fh.close()


def wait_final(client: httpx.Client, job_id: str, timeout: float = 180) -> dict:
    def final():
        j = client.get(f"/v1/jobs/{job_id}").json()
        return j if j["status"] in ("succeeded", "failed", "cancelled") else None

    return wait_for(final, timeout, 0.25, f"job {job_id} to end")


def comparable(result: dict) -> dict:
    """result.json without what differs run to run (timings)."""
    r = json.loads(json.dumps(result))
    r.pop("timings_s", None)
    return r


class WebhookReceiver:
    """A real HTTP endpoint on 127.0.0.1 that records deliveries; the first `fail_first` answer 500."""

    def __init__(self, fail_first: int = 0):
        self.calls: list[dict] = []
        self.fail_first = fail_first
        outer = self

        class H(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("content-length", 0)))
                outer.calls.append({"headers": {k.lower(): v for k, v in self.headers.items()}, "body": body,
                                    "t": time.time()})
                code = 500 if len(outer.calls) <= outer.fail_first else 204
                self.send_response(code)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()
