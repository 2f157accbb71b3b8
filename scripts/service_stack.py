"""Start and stop a one-machine service stack: Redis (only if none answers), the API, workers.

Used by ``scripts/demo_service.py`` and ``scripts/bench_service.py`` (and ``make serve`` via
``scripts/serve.sh``). Everything it starts runs in its own process group and is stopped,
group and all, by :meth:`Stack.stop` (also on Ctrl-C and on errors).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def redis_answers(url: str) -> bool:
    import redis

    try:
        return bool(redis.Redis.from_url(url, socket_connect_timeout=1).ping())
    except Exception:
        return False


class Stack:
    def __init__(self, data_dir: str | None = None, port: int | None = None, concurrency: int = 1,
                 broker_url: str | None = None, log_dir: str | None = None, quiet: bool = True):
        self.own_data = data_dir is None and not os.environ.get("OCM_DATA_DIR")
        self.data_dir = Path(data_dir or os.environ.get("OCM_DATA_DIR") or tempfile.mkdtemp(prefix="ocm-stack-"))
        self.port = port or _free_port()
        self.concurrency = concurrency
        self.broker_url = broker_url or os.environ.get("OCM_BROKER_URL", "redis://127.0.0.1:6379/0")
        self.log_dir = Path(log_dir or self.data_dir / "logs")
        self.quiet = quiet
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.env = {**os.environ, "OCM_DATA_DIR": str(self.data_dir), "OCM_BROKER_URL": self.broker_url,
                    "PYTHONUNBUFFERED": "1"}
        self.base_url = f"http://127.0.0.1:{self.port}"

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.log_dir / f"{name}.log", "ab") if self.quiet else None
        p = subprocess.Popen(args, cwd=ROOT, env=self.env, stdout=out, stderr=subprocess.STDOUT if out else None,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        self.procs.append((name, p))
        return p

    def _wait(self, what: str, pred, timeout: float, proc: subprocess.Popen | None = None) -> None:
        deadline = time.time() + timeout
        while time.time() < deadline:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{what} exited (see {self.log_dir})")
            if pred():
                return
            time.sleep(0.2)
        raise TimeoutError(f"{what} did not come up in {timeout}s (see {self.log_dir})")

    def start(self) -> "Stack":
        if not redis_answers(self.broker_url):
            if not self.broker_url.startswith("redis://127.0.0.1") and not self.broker_url.startswith("redis://localhost"):
                raise RuntimeError(f"no broker answers at {self.broker_url}")
            exe = shutil.which("redis-server")
            if not exe:
                raise RuntimeError("no Redis answers and redis-server is not installed (apt-get install redis-server)")
            port = self.broker_url.split(":")[2].split("/")[0] if self.broker_url.count(":") >= 2 else "6379"
            p = self._spawn("redis", [exe, "--port", port, "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no", "--maxmemory-policy", "noeviction"])
            self._wait("redis", lambda: redis_answers(self.broker_url), 20, p)
            print(f"started Redis on port {port}", file=sys.stderr)
        subprocess.run([PY, "-m", "service.cli", "db", "upgrade"], cwd=ROOT, env=self.env, check=True,
                       capture_output=True)
        w = self._spawn("worker", [PY, "-m", "service.cli", "worker", "--concurrency", str(self.concurrency),
                                   "--beat"])
        api = self._spawn("api", [PY, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port)])
        import httpx

        def up():
            try:
                return httpx.get(self.base_url + "/readyz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        self._wait("the API", up, 60, api)
        log = self.log_dir / "worker.log"
        self._wait("the worker", lambda: log.exists() and " ready." in log.read_text(errors="replace"), 120, w)
        return self

    def new_key(self, tenant: str) -> str:
        r = subprocess.run([PY, "-m", "service.cli", "keys", "create", "--tenant", tenant], cwd=ROOT, env=self.env,
                           check=True, capture_output=True, text=True)
        return r.stdout.strip().splitlines()[-1]

    def stop(self) -> None:
        for name, p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for name, p in reversed(self.procs):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)  # whatever is left of the group
            except ProcessLookupError:
                pass
            p.wait()
        self.procs.clear()
        if self.own_data:
            shutil.rmtree(self.data_dir, ignore_errors=True)

    def __enter__(self):
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc):
        self.stop()
