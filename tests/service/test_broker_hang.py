"""A hung broker (a private redis-server this test starts, then SIGSTOPs) is answered 503 in time,
nothing is queued, and the API serves again once it resumes. And /metrics summed across
`ocm serve --workers 2`."""

from __future__ import annotations

import os
import re
import shutil
import signal
import time

import httpx
import pytest
import redis

from svc_harness import PY, Proc, free_port, submit, wait_for

PROBLEM = "application/problem+json"


def _ping(port: int) -> bool:
    try:
        return redis.Redis(port=port, socket_connect_timeout=0.5).ping()
    except redis.RedisError:
        return False


@pytest.fixture()
def private_redis(tmp_path):
    exe = shutil.which("redis-server")
    assert exe, "redis-server is needed for this test"
    port = free_port()
    p = Proc([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
             dict(os.environ), tmp_path / "redis.log")
    wait_for(lambda: _ping(port), 10, what="the private redis-server")
    p.port = port
    yield p
    p.kill_group(signal.SIGCONT)
    p.stop()


def test_a_hung_redis_is_503_within_5_s_and_nothing_is_queued(deployment_factory, private_redis, pair):
    d = deployment_factory("sqlite", OCM_BROKER_URL=f"redis://127.0.0.1:{private_redis.port}/0")
    d.start_api()
    key = d.new_key("hang")
    with d.client(key) as c:
        first = submit(c, pair, config=None)
        assert first.status_code == 202, first.text  # the connection pool is warm
        os.kill(private_redis.p.pid, signal.SIGSTOP)
        try:
            for _ in range(3):
                t0 = time.monotonic()
                r = submit(c, pair, config=None)
                took = time.monotonic() - t0
                assert r.status_code == 503 and r.headers["content-type"].startswith(PROBLEM), r.text
                assert r.json()["code"] == "broker_unavailable" and r.headers["retry-after"]
                assert took < 5.0, took
            t0 = time.monotonic()
            ready = c.get("/readyz")
            assert ready.status_code == 503 and time.monotonic() - t0 < 5.0
            assert c.get("/healthz").status_code == 200
            ids = [j["id"] for j in c.get("/v1/jobs", params={"limit": 100}).json()["items"]]
            assert ids == [first.json()["id"]]  # the refused ones were withdrawn
            assert not list((d.data_dir / "uploads").iterdir())
        finally:
            os.kill(private_redis.p.pid, signal.SIGCONT)
        again = wait_for(lambda: (r := submit(c, pair, config=None)).status_code == 202 and r, 30, 0.5,
                         "submits to work again")
        assert again.json()["status"] == "queued"


def test_metrics_are_summed_across_api_processes(tmp_path, deployment_factory):
    d = deployment_factory("sqlite", OCM_METRICS_TOKEN="tok-" + "m" * 20)
    port = free_port()
    api = Proc([PY, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port), "--workers", "2"],
               d.env, tmp_path / "serve.log")
    d.procs.append(api)
    base = f"http://127.0.0.1:{port}"

    def up():
        try:
            return httpx.get(base + "/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(up, 60, what="ocm serve --workers 2")
    n = 40
    for _ in range(n):
        with httpx.Client(base_url=base) as c:  # a new connection each: spread over both processes
            assert c.get("/healthz").status_code == 200
    pattern = re.compile(r'^ocm_http_requests_total\{method="GET",route="/healthz",status="200"\} (\S+)$', re.M)
    seen = set()
    for _ in range(6):
        with httpx.Client(base_url=base) as c:
            m = c.get("/metrics", headers={"Authorization": "Bearer tok-" + "m" * 20})
        assert m.status_code == 200, m.text
        values = [float(v) for v in pattern.findall(m.text)]
        seen.add(sum(values))
    assert seen == {float(n + 1)}, seen  # every scrape, whichever process answers, counts all (+1: the wait)
    assert len(api.children()) >= 2
