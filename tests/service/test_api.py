"""The API over real HTTP (uvicorn subprocess), on SQLite and on PostgreSQL, without a worker:
auth and tenants, errors as problem+json, uploads (413/415), config (422), idempotency,
listing, cancel and delete of queued jobs, SSE, health, metrics, retention."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import httpx
import pytest

from svc_harness import Deployment, submit, wait_for

PROBLEM = "application/problem+json"
MAX_UPLOAD = 1 << 20
QUOTA = 30
METRICS_TOKEN = "metrics-" + "x" * 24


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def svc(request, deployment_factory) -> Deployment:
    d = deployment_factory(request.param, OCM_MAX_UPLOAD_BYTES=MAX_UPLOAD, OCM_MAX_QUEUED_PER_TENANT=QUOTA,
                           OCM_METRICS_TOKEN=METRICS_TOKEN)
    d.start_api()
    d.keys = {t: d.new_key(t) for t in ("alice", "bob", "flood")}
    return d


@pytest.fixture()
def alice(svc):
    with svc.client(svc.keys["alice"]) as c:
        yield c


@pytest.fixture()
def bob(svc):
    with svc.client(svc.keys["bob"]) as c:
        yield c


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"]
    if code:
        assert body["code"] == code, body
    return body


def test_health_ready_metrics(svc):
    with svc.client(None) as c:
        assert c.get("/healthz").json()["status"] == "ok"
        ready = c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["checks"] == {"database": "ok", "broker": "ok", "storage": "ok"}
        assert_problem(c.get("/metrics"), 401, "unauthorized")  # operators only
        assert_problem(c.get("/metrics", headers={"Authorization": "Bearer wrong"}), 401)
        assert_problem(c.get("/metrics", headers={"Authorization": f"Bearer {svc.keys['alice']}"}), 401)  # a tenant key
        m = c.get("/metrics", headers={"Authorization": f"Bearer {METRICS_TOKEN}"})
        assert m.status_code == 200 and "ocm_http_requests_total" in m.text and 'ocm_jobs{status="queued"}' in m.text
        assert "ocm_jobs_orphaned" in m.text


def test_metrics_are_off_without_an_operator_token(tmp_path, svc):
    d = Deployment(tmp_path, svc.db_url)
    try:
        d.start_api()
        with d.client(None) as c:
            assert_problem(c.get("/metrics"), 403, "metrics_disabled")
    finally:
        d.stop()


def test_missing_wrong_and_revoked_keys_are_401(svc, pair):
    with svc.client(None) as c:
        r = assert_problem(c.get("/v1/jobs"), 401, "unauthorized")
        assert c.get("/v1/jobs").headers["www-authenticate"].startswith("Bearer")
        assert_problem(submit(c, pair), 401)
    with svc.client("ocm_not-a-key") as c:
        assert_problem(c.get("/v1/jobs"), 401)
    key = svc.new_key("carol")
    with svc.client(key) as c:
        assert c.get("/v1/jobs").status_code == 200
        listing = svc.cli("keys", "list").stdout
        assert "carol" in listing and key not in listing  # only hashes and prefixes are kept
        svc.cli("keys", "revoke", key)
        assert_problem(c.get("/v1/jobs"), 401)
    assert svc.cli("keys", "revoke", key, check=False).returncode == 1  # already revoked


def test_unknown_job_is_404(alice):
    jid = "0" * 32
    for r in (alice.get(f"/v1/jobs/{jid}"), alice.post(f"/v1/jobs/{jid}/cancel"), alice.delete(f"/v1/jobs/{jid}"),
              alice.get(f"/v1/jobs/{jid}/result"), alice.get(f"/v1/jobs/{jid}/files/changes.ply"),
              alice.get(f"/v1/jobs/{jid}/archive"), alice.get(f"/v1/jobs/{jid}/events")):
        assert_problem(r, 404, "not_found")


def test_submit_answers_202_with_location_and_job(svc, alice, pair):
    r = submit(alice, pair, label="site-a/room-1")
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["status"] == "queued" and job["label"] == "site-a/room-1" and job["attempts"] == 0
    assert job["progress"] == {"stage": None, "fraction": 0.0} and job["error"] is None and job["summary"] is None
    assert set(job["inputs"]) == {"reference", "rescan", "poses"} and job["inputs"]["reference"]["kind"] == "ply"
    assert job["inputs"]["reference"]["size"] == os.path.getsize(pair["reference"])
    # stored, under the job's folder, byte for byte
    stored = svc.data_dir / "jobs" / job["id"] / "inputs" / "reference.ply"
    assert stored.read_bytes() == Path(pair["reference"]).read_bytes()
    assert alice.get(r.headers["location"]).json()["id"] == job["id"]
    assert_problem(alice.get(f"/v1/jobs/{job['id']}/result"), 409, "not_succeeded")
    assert not list((svc.data_dir / "uploads").iterdir())  # staging emptied


def test_tenant_isolation(svc, alice, bob, pair):
    job = submit(alice, pair, label="iso").json()
    jid = job["id"]
    for r in (bob.get(f"/v1/jobs/{jid}"), bob.post(f"/v1/jobs/{jid}/cancel"), bob.delete(f"/v1/jobs/{jid}"),
              bob.get(f"/v1/jobs/{jid}/result"), bob.get(f"/v1/jobs/{jid}/events")):
        assert_problem(r, 404)  # never 403: the job's existence is not confirmed
    assert jid not in [j["id"] for j in bob.get("/v1/jobs").json()["items"]]
    assert jid in [j["id"] for j in alice.get("/v1/jobs").json()["items"]]
    assert alice.get(f"/v1/jobs/{jid}").json()["status"] == "queued"  # bob's cancel did nothing


def test_oversized_upload_is_413_and_leaves_nothing(svc, alice, pair, tmp_path):
    big = tmp_path / "big.ply"
    with open(pair["reference"], "rb") as src:
        head = src.read()
    with open(big, "wb") as fh:
        while fh.tell() <= MAX_UPLOAD:
            fh.write(head)
    before = {j["id"] for j in alice.get("/v1/jobs", params={"limit": 100}).json()["items"]}
    body = assert_problem(submit(alice, {**pair, "reference": big}), 413, "file_too_large")
    assert body["max_bytes"] == MAX_UPLOAD
    assert {j["id"] for j in alice.get("/v1/jobs", params={"limit": 100}).json()["items"]} == before
    assert not list((svc.data_dir / "uploads").iterdir())
    assert submit(alice, pair).status_code == 202  # still serving


def test_not_geometry_is_415(svc, alice, pair, tmp_path):
    for content in (b"\x89PNG\r\n\x1a\n" + b"\0" * 100, b"hello, I am text\n", b""):
        p = tmp_path / "x.ply"
        p.write_bytes(content)
        assert_problem(submit(alice, {**pair, "rescan": p}), 415, "unsupported_media_type")
    bad_poses = tmp_path / "poses.json"
    bad_poses.write_bytes(b"ply\nformat ascii 1.0\n")
    assert_problem(submit(alice, {**pair, "poses": bad_poses}), 415)
    r = alice.post("/v1/jobs", json={"reference": "x"})
    assert_problem(r, 415)
    assert not list((svc.data_dir / "uploads").iterdir())


def test_other_geometry_formats_are_sniffed(alice, pair, tmp_path):
    obj = tmp_path / "a.bin"
    obj.write_text("# made by hand\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    xyz = tmp_path / "b.bin"
    xyz.write_text("0.1 0.2 0.3\n1 2 3\n-1e-3 4 5\n")
    r = submit(alice, {"reference": obj, "rescan": xyz})
    assert r.status_code == 202, r.text
    assert r.json()["inputs"]["reference"]["kind"] == "obj" and r.json()["inputs"]["rescan"]["kind"] == "xyz"


def test_bad_config_and_form_are_422(alice, pair):
    b = assert_problem(submit(alice, pair, config={"detection": {"no_such_key": 1}}), 422, "bad_config")
    assert "no_such_key" in b["detail"]
    assert_problem(submit(alice, pair, config={"input": {"sample_spacing": -1}}), 422, "bad_config")
    r = alice.post("/v1/jobs", files={"reference": open(pair["reference"], "rb"), "rescan": open(pair["rescan"], "rb")},
                   data={"config": "{not json"})
    assert_problem(r, 422, "bad_config")
    assert_problem(submit(alice, {"reference": pair["reference"]}), 422, "missing_field")
    assert_problem(submit(alice, pair, callback_url="ftp://example"), 422, "bad_callback_url")
    r = alice.post("/v1/jobs", files={"reference": open(pair["reference"], "rb"), "rescan": open(pair["rescan"], "rb"),
                                      "surprise": ("s.txt", b"x")})
    assert_problem(r, 422, "unknown_field")


def test_idempotency_key(alice, pair, tmp_path):
    k = {"Idempotency-Key": f"idem-{time.time()}"}
    a = submit(alice, pair, headers=k, label="same")
    b = submit(alice, pair, headers=k, label="same")
    assert a.status_code == b.status_code == 202
    assert a.json()["id"] == b.json()["id"] and b.headers.get("idempotent-replayed") == "true"
    assert_problem(submit(alice, pair, headers=k, label="other"), 422, "idempotency_mismatch")
    other = tmp_path / "r.ply"
    other.write_bytes(Path(pair["rescan"]).read_bytes().replace(b"ply\n", b"ply\n", 1) + b"\n")
    assert_problem(submit(alice, {**pair, "rescan": other}, headers=k, label="same"), 422, "idempotency_mismatch")
    c = submit(alice, pair, headers={"Idempotency-Key": k["Idempotency-Key"] + "-2"}, label="same")
    assert c.json()["id"] != a.json()["id"]


def test_one_idempotency_key_sent_at_once_makes_one_job(svc, pair):
    """Requests with one key racing each other: whichever insert wins, every one answers that job
    (the losers' inserts hit the unique key and replay the winner)."""
    from concurrent.futures import ThreadPoolExecutor

    k = {"Idempotency-Key": f"race-{time.time()}"}

    def one(_):
        with svc.client(svc.keys["alice"]) as c:
            return submit(c, pair, headers=k, label="race")

    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(one, range(6)))
    assert [r.status_code for r in answers] == [202] * 6, [r.text for r in answers]
    assert len({r.json()["id"] for r in answers}) == 1
    assert sum(r.headers.get("idempotent-replayed") == "true" for r in answers) == 5


def test_list_filters_and_cursor(alice, pair):
    label = f"page-{time.time()}"
    ids = [submit(alice, pair, label=label).json()["id"] for _ in range(3)]
    alice.post(f"/v1/jobs/{ids[0]}/cancel")
    seen, cursor = [], None
    while True:
        page = alice.get("/v1/jobs", params={"label": label, "limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        seen += [j["id"] for j in page["items"]]
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert seen == ids[::-1]  # newest first, every job once
    cancelled = alice.get("/v1/jobs", params={"label": label, "status": "cancelled"}).json()["items"]
    assert [j["id"] for j in cancelled] == [ids[0]]
    # the query's pattern admits exactly the cursors that decode (so a schema-valid one is never refused)
    assert_problem(alice.get("/v1/jobs", params={"cursor": "AAAA"}), 422, "validation_error")
    assert_problem(alice.get("/v1/jobs", params={"cursor": "!!!"}), 422)
    assert_problem(alice.get("/v1/jobs", params={"status": "exploded"}), 422)
    assert_problem(alice.get("/v1/jobs", params={"limit": 0}), 422)


def test_cancel_and_delete_queued(svc, alice, pair):
    jid = submit(alice, pair).json()["id"]
    r = alice.post(f"/v1/jobs/{jid}/cancel")
    assert r.status_code == 202 and r.json()["status"] == "cancelled" and r.json()["finished_at"]
    assert_problem(alice.post(f"/v1/jobs/{jid}/cancel"), 409, "job_final")
    assert_problem(alice.get(f"/v1/jobs/{jid}/archive"), 409)
    # SSE: the current (final) state, then the stream ends
    with alice.stream("GET", f"/v1/jobs/{jid}/events") as s:
        assert s.status_code == 200 and s.headers["content-type"].startswith("text/event-stream")
        text = "".join(s.iter_text())
    events = [json.loads(line[5:]) for line in text.splitlines() if line.startswith("data:")]
    assert events[-1]["status"] == "cancelled"
    assert (svc.data_dir / "jobs" / jid).exists()
    assert alice.delete(f"/v1/jobs/{jid}").status_code == 204
    assert not (svc.data_dir / "jobs" / jid).exists()
    assert_problem(alice.get(f"/v1/jobs/{jid}"), 404)
    queued = submit(alice, pair).json()["id"]
    assert alice.delete(f"/v1/jobs/{queued}").status_code == 204  # queued (not running): may go


def test_too_many_unfinished_jobs_is_429(svc, tmp_path):
    tiny = tmp_path / "tiny.xyz"
    tiny.write_text("0 0 0\n1 0 0\n0 1 0\n")
    pair = {"reference": tiny, "rescan": tiny}
    with svc.client(svc.keys["flood"]) as c:
        for _ in range(QUOTA):
            assert submit(c, pair, config=None).status_code == 202
        r = submit(c, pair)
        assert_problem(r, 429, "too_many_jobs")
        assert r.headers["retry-after"]


def test_broker_down_is_503_on_ready_and_submit(tmp_path, pair, svc):
    d = Deployment(tmp_path, svc.db_url, OCM_BROKER_URL="redis://127.0.0.1:1/0")
    try:
        d.start_api()
        with d.client(svc.keys["alice"]) as c:
            body = assert_problem(c.get("/readyz"), 503, "not_ready")
            assert body["checks"]["broker"].startswith("error") and body["checks"]["database"] == "ok"
            before = len(c.get("/v1/jobs", params={"limit": 100}).json()["items"])
            assert_problem(submit(c, pair), 503, "broker_unavailable")
            assert len(c.get("/v1/jobs", params={"limit": 100}).json()["items"]) == before  # nothing queued
    finally:
        d.stop()


def test_retention_cleanup_removes_old_files_and_stale_uploads(svc, alice, pair):
    from sqlalchemy import update

    from service.db import Job, session_scope, utcnow
    from service.maintenance import cleanup
    from datetime import timedelta

    jid = submit(alice, pair).json()["id"]
    alice.post(f"/v1/jobs/{jid}/cancel")
    settings = svc.settings()
    with session_scope(settings.db_url) as s:
        s.execute(update(Job).where(Job.id == jid).values(finished_at=utcnow() - timedelta(days=30)))
    stale = svc.data_dir / "uploads" / "deadbeef"
    stale.mkdir()
    (stale / ".reference.part").write_bytes(b"ply\n")
    old = time.time() - 7 * 3600
    os.utime(stale, (old, old))
    orphan = svc.data_dir / "jobs" / ("f" * 32)
    (orphan / "inputs").mkdir(parents=True)
    os.utime(orphan, (old, old))
    fresh = svc.data_dir / "uploads" / "inflight"
    fresh.mkdir()

    report = cleanup(settings)
    assert report["expired_jobs"] >= 1 and report["stale_uploads"] == 1 and report["orphan_dirs"] == 1
    assert not (svc.data_dir / "jobs" / jid).exists() and not stale.exists() and not orphan.exists()
    assert fresh.exists()  # an upload in flight is left alone
    fresh.rmdir()
    assert alice.get(f"/v1/jobs/{jid}").json()["status"] == "cancelled"  # the record stays


def test_reaper_requeues_a_job_whose_worker_vanished(svc, alice, pair):
    """A job 'running' for longer than the hard time limit has lost its worker: cleanup re-queues it."""
    from datetime import timedelta

    import redis
    from sqlalchemy import update

    from service.db import Job, session_scope, utcnow
    from service.maintenance import cleanup
    from svc_harness import REDIS_URL

    jid = submit(alice, pair).json()["id"]
    settings = svc.settings()
    with session_scope(settings.db_url) as s:
        s.execute(update(Job).where(Job.id == jid).values(
            status="running", attempts=1, attempt_started_at=utcnow() - timedelta(seconds=settings.time_limit_s + 120)))
    r = redis.Redis.from_url(REDIS_URL)
    depth = r.llen(svc.queue)
    assert cleanup(settings)["requeued"] == 1
    job = alice.get(f"/v1/jobs/{jid}").json()
    assert job["status"] == "queued" and job["attempts"] == 1
    assert r.llen(svc.queue) == depth + 1  # handed to the workers again
    alice.post(f"/v1/jobs/{jid}/cancel")


def test_service_never_imports_open3d_or_torch(svc):
    import subprocess

    from svc_harness import PY, ROOT

    code = ("import sys; from service.app import create_app; from service.cli import main; import service.maintenance;"
            "bad = [m for m in ('open3d', 'torch', 'pipeline.pipeline', 'worker.tasks') if m in sys.modules];"
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, env=svc.env, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_auth_off_only_when_the_operator_says_so(tmp_path, svc, pair):
    d = Deployment(tmp_path, svc.db_url, OCM_AUTH="off")
    try:
        d.start_api()
        with d.client(None) as c:
            r = submit(c, pair, label="dev")
            assert r.status_code == 202
            assert c.get(f"/v1/jobs/{r.json()['id']}").json()["label"] == "dev"
            c.post(f"/v1/jobs/{r.json()['id']}/cancel")
    finally:
        d.stop()
    with svc.client(None) as c:  # the default deployment (no OCM_AUTH) refuses
        assert_problem(c.get("/v1/jobs"), 401)


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))


def test_uploads_stream_to_disk_not_memory(tmp_path, svc, pair):
    """A 96 MB upload leaves the API's resident memory about where it was."""
    import threading

    size = 96 << 20
    d = Deployment(tmp_path, svc.db_url, OCM_MAX_UPLOAD_BYTES=size * 2)
    big = tmp_path / "big.ply"
    with open(big, "wb") as fh:
        fh.write(b"ply\nformat binary_little_endian 1.0\nelement vertex 8388608\nproperty float x\n"
                 b"property float y\nproperty float z\nend_header\n")
        chunk = os.urandom(1 << 20)
        for _ in range(size >> 20):
            fh.write(chunk)
    try:
        d.start_api()
        pid = d.api.p.pid
        with d.client(svc.keys["alice"]) as c:
            submit(c, pair).raise_for_status()  # warm up: imports, first-request allocations
            before = _rss_kb(pid)
            peak = [before]
            stop = threading.Event()

            def watch():
                while not stop.is_set():
                    peak[0] = max(peak[0], _rss_kb(pid))
                    time.sleep(0.05)

            t = threading.Thread(target=watch)
            t.start()
            try:
                r = submit(c, {**pair, "reference": big})
            finally:
                stop.set()
                t.join()
            assert r.status_code == 202, r.text
            assert r.json()["inputs"]["reference"]["size"] == big.stat().st_size
            assert (peak[0] - before) < 24 * 1024, f"RSS grew {peak[0] - before} kB during a {size >> 20} MB upload"
            c.post(f"/v1/jobs/{r.json()['id']}/cancel")
    finally:
        d.stop()
