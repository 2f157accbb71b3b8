"""Durable progress: heartbeats, the reconciler, and what the API does with jobs whose worker is
gone (real Redis, real database, real API process, real worker processes).

* the reconciler sends queued jobs the broker has lost again, and sets running jobs with a stale
  heartbeat back to queued (attempts kept, so the cap holds); a job sent twice runs once;
* cancel and DELETE of a running job whose worker is gone end it at once;
* an Idempotency-Key replay of a lost queued job sends it again;
* whole worker killed (main process and pool, SIGKILL) mid-job: another worker runs it again
  within the heartbeat timeout plus a reconcile interval, not the visibility timeout;
* Redis restarted empty (a private redis-server this test starts) with queued and running jobs:
  every job still succeeds.
"""

from __future__ import annotations

import json
import shutil
import signal
import time
from datetime import timedelta

import pytest
import redis
from sqlalchemy import update

from service import jobstore
from service.db import Job, session_scope, utcnow
from service.queue import job_ids_in_broker
from service.reconcile import reconcile
from svc_harness import REDIS_URL, Proc, free_port, submit, wait_final, wait_for, wait_mid_run

SLOW_CONFIG = {"input": {"sample_spacing": 0.03}, "registration": {"ransac_iterations": 1500}}
QUICK = dict(OCM_HEARTBEAT_INTERVAL_S=1, OCM_HEARTBEAT_TIMEOUT_S=6, OCM_RECONCILE_INTERVAL_S=1,
             OCM_QUEUED_GRACE_S=3)


def _set(db_url: str, jid: str, **values) -> None:
    with session_scope(db_url) as s:
        s.execute(update(Job).where(Job.id == jid).values(**values))


def _drop_messages(queue: str) -> None:
    redis.Redis.from_url(REDIS_URL).delete(queue)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def svc(request, deployment_factory):
    d = deployment_factory(request.param, **QUICK)
    d.start_api()
    d.key = d.new_key("rec")
    return d


@pytest.fixture()
def client(svc):
    with svc.client(svc.key) as c:
        yield c


def test_a_queued_job_the_broker_lost_is_sent_again_once(svc, client, pair):
    settings = svc.settings()
    jid = submit(client, pair, config=None).json()["id"]
    assert jid in job_ids_in_broker(REDIS_URL, svc.queue)
    _set(svc.db_url, jid, created_at=utcnow() - timedelta(seconds=60))
    assert reconcile(settings)["resent_queued"] == 0  # its message is there: nothing to do
    _drop_messages(svc.queue)  # Redis restarted without its data
    assert jid not in job_ids_in_broker(REDIS_URL, svc.queue)
    assert reconcile(settings)["resent_queued"] == 1
    assert jid in job_ids_in_broker(REDIS_URL, svc.queue)
    assert reconcile(settings)["resent_queued"] == 0  # not again while the message waits
    fresh = submit(client, pair, config=None).json()["id"]  # within the grace: never touched
    _drop_messages(svc.queue)
    assert reconcile(settings)["resent_queued"] == 0
    for j in (jid, fresh):
        client.post(f"/v1/jobs/{j}/cancel")


def test_a_running_job_with_a_stale_heartbeat_is_queued_again_with_its_attempts(svc, client, pair):
    settings = svc.settings()
    stale = submit(client, pair, config=None).json()["id"]
    live = submit(client, pair, config=None).json()["id"]
    _drop_messages(svc.queue)
    old = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s + 5)
    _set(svc.db_url, stale, status="running", attempts=1, attempt_started_at=old, heartbeat_at=old, worker="w:1")
    _set(svc.db_url, live, status="running", attempts=1, attempt_started_at=old, heartbeat_at=utcnow(), worker="w:2",
         created_at=old)
    report = reconcile(settings)
    assert report["requeued_running"] == 1, report
    job = client.get(f"/v1/jobs/{stale}").json()
    assert job["status"] == "queued" and job["attempts"] == 1
    assert client.get(f"/v1/jobs/{live}").json()["status"] == "running"
    assert job_ids_in_broker(REDIS_URL, svc.queue) == {stale}
    assert reconcile(settings)["requeued_running"] == 0
    for j in (stale, live):
        _set(svc.db_url, j, status="cancelled")


def test_claim_skips_duplicates_and_takes_over_only_lost_attempts(svc, client, pair):
    settings = svc.settings()
    jid = submit(client, pair, config=None).json()["id"]
    db = svc.db_url
    outcome, job = jobstore.claim(db, jid, 3, "a:1", settings.heartbeat_timeout_s)
    assert outcome == jobstore.Claim.RUN and job.attempts == 1
    outcome, job = jobstore.claim(db, jid, 3, "b:2", settings.heartbeat_timeout_s)  # a duplicate message
    assert outcome == jobstore.Claim.SKIP and job.attempts == 1 and job.worker == "a:1"
    outcome, job = jobstore.claim(db, jid, 3, "b:2", settings.heartbeat_timeout_s, worker_gone=lambda w: w == "a:1")
    assert outcome == jobstore.Claim.RUN and job.attempts == 2 and job.worker == "b:2"  # its process died
    assert not jobstore.heartbeat(db, jid, 1)  # the first attempt has lost the job
    assert not jobstore.finish(db, jid, "succeeded", attempt=1)  # and cannot end it
    assert jobstore.heartbeat(db, jid, 2)
    _set(db, jid, heartbeat_at=utcnow() - timedelta(seconds=settings.heartbeat_timeout_s + 1))
    outcome, job = jobstore.claim(db, jid, 3, "c:3", settings.heartbeat_timeout_s)
    assert outcome == jobstore.Claim.RUN and job.attempts == 3
    _set(db, jid, heartbeat_at=utcnow() - timedelta(seconds=settings.heartbeat_timeout_s + 1))
    outcome, job = jobstore.claim(db, jid, 3, "d:4", settings.heartbeat_timeout_s)
    assert outcome == jobstore.Claim.EXHAUSTED and job.status == "failed"  # the cap holds
    assert job.error_code == "attempts_exhausted"


def test_cancel_and_delete_of_a_job_whose_worker_is_gone(svc, client, pair):
    settings = svc.settings()
    old = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s + 5)
    a, b, c = (submit(client, pair, config=None).json()["id"] for _ in range(3))
    for j in (a, b):
        _set(svc.db_url, j, status="running", attempts=1, attempt_started_at=old, heartbeat_at=old)
    _set(svc.db_url, c, status="running", attempts=1, attempt_started_at=old, heartbeat_at=utcnow())
    _set(svc.db_url, a, callback_url="http://93.184.216.34/hook")  # never called here: no worker runs
    hooks = redis.Redis.from_url(REDIS_URL)
    hooks.delete(svc.queue + ".webhooks")
    r = client.post(f"/v1/jobs/{a}/cancel")
    assert r.status_code == 202 and r.json()["status"] == "cancelled" and r.json()["finished_at"]
    # no worker will end it, so its webhook is handed to the workers' webhook queue
    msgs = [json.loads(m) for m in hooks.lrange(svc.queue + ".webhooks", 0, -1)]
    assert [m["headers"]["task"] for m in msgs] == ["ocm.deliver_webhook"] and a in msgs[0]["headers"]["argsrepr"]
    hooks.delete(svc.queue + ".webhooks")
    assert client.delete(f"/v1/jobs/{b}").status_code == 204
    assert client.get(f"/v1/jobs/{b}").status_code == 404
    # a live one: cancel is a flag, DELETE waits
    assert client.delete(f"/v1/jobs/{c}").status_code == 409
    r = client.post(f"/v1/jobs/{c}/cancel")
    assert r.status_code == 202 and r.json()["status"] == "running" and r.json()["cancel_requested"]
    # its worker goes away after the flag: the reconciler ends it as cancelled (no re-run)
    _set(svc.db_url, c, heartbeat_at=old)
    assert reconcile(settings)["cancelled_orphans"] == 1
    assert client.get(f"/v1/jobs/{c}").json()["status"] == "cancelled"


def test_an_idempotent_replay_of_a_lost_queued_job_sends_it_again(svc, client, pair):
    key = {"Idempotency-Key": f"lost-{time.time()}"}
    jid = submit(client, pair, config=None, headers=key).json()["id"]
    _drop_messages(svc.queue)
    _set(svc.db_url, jid, created_at=utcnow() - timedelta(seconds=60))
    r = submit(client, pair, config=None, headers=key)
    assert r.status_code == 202 and r.json()["id"] == jid and r.headers["idempotent-replayed"] == "true"
    assert jid in job_ids_in_broker(REDIS_URL, svc.queue)
    client.post(f"/v1/jobs/{jid}/cancel")


def test_metrics_count_orphaned_running_jobs(svc, client, pair):
    settings = svc.settings()
    jid = submit(client, pair, config=None).json()["id"]
    old = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s + 5)
    _set(svc.db_url, jid, status="running", attempts=1, attempt_started_at=old, heartbeat_at=old)
    from service.metrics import orphaned_gauge_value

    assert orphaned_gauge_value(settings) >= 1
    client.post(f"/v1/jobs/{jid}/cancel")
    assert orphaned_gauge_value(settings) == 0


# --- real workers ----------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.timeout(600)
def test_whole_worker_killed_mid_job_runs_again_within_the_heartbeat_timeout(deployment_factory, pair):
    d = deployment_factory("sqlite", **QUICK)
    d.start_api()
    w1 = d.start_worker(concurrency=1)
    w2 = d.start_worker(concurrency=1)
    with d.client(d.new_key("kill")) as c:
        jid = submit(c, pair, config=SLOW_CONFIG).json()["id"]
        job = wait_mid_run(c, jid, 1)
        owner = w1 if jobstore.get(d.db_url, jid).worker.startswith("w0-") else w2
        owner.kill_group(signal.SIGKILL)  # main process and pool: the machine is gone
        t0 = time.time()
        wait_for(lambda: not owner.group_pids(), 10, what="the killed worker's processes to go")
        wait_for(lambda: c.get(f"/v1/jobs/{jid}").json()["attempts"] == 2, 60, 0.2, "the second attempt")
        took = time.time() - t0
        assert took < QUICK["OCM_HEARTBEAT_TIMEOUT_S"] + 3 * QUICK["OCM_RECONCILE_INTERVAL_S"] + 10, took
        job = wait_final(c, jid, 300)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_worker_main_process_killed_alone_its_pool_child_ends_too(deployment_factory, pair):
    d = deployment_factory("sqlite", **QUICK)
    d.start_api()
    w1 = d.start_worker(concurrency=1)
    with d.client(d.new_key("kill-main")) as c:
        jid = submit(c, pair, config=SLOW_CONFIG).json()["id"]
        wait_mid_run(c, jid, 1)
        child = int(jobstore.get(d.db_url, jid).worker.rsplit(":", 1)[1])
        import os

        os.kill(w1.p.pid, signal.SIGKILL)  # only the main process
        wait_for(lambda: not w1.group_pids(), 15, what="the orphaned pool process to end itself")
        d.start_worker(concurrency=1)
        job = wait_final(c, jid, 300)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job
        assert child not in [p for p in w1.group_pids()]


def _redis_server(port: int, log) -> Proc:
    exe = shutil.which("redis-server")
    assert exe, "redis-server is needed for this test"
    import os

    p = Proc([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
             dict(os.environ), log)
    wait_for(lambda: _ping(port), 10, what="the private redis-server")
    return p


def _ping(port: int) -> bool:
    try:
        return redis.Redis(port=port, socket_connect_timeout=0.5).ping()
    except redis.RedisError:
        return False


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_redis_restarted_empty_loses_no_job(deployment_factory, pair, tmp_path):
    port = free_port()
    server = _redis_server(port, tmp_path / "redis.log")
    url = f"redis://127.0.0.1:{port}/0"
    try:
        d = deployment_factory("sqlite", OCM_BROKER_URL=url, **QUICK)
        d.start_api()
        d.start_worker(concurrency=1)
        with d.client(d.new_key("restart")) as c:
            running = submit(c, pair, config=SLOW_CONFIG).json()["id"]
            queued = [submit(c, pair).json()["id"] for _ in range(5)]
            wait_mid_run(c, running, 1)
            server.stop()  # Redis goes away and comes back empty
            server = _redis_server(port, tmp_path / "redis2.log")
            assert not job_ids_in_broker(url, d.queue)
            jobs = [wait_final(c, j, 400) for j in [running] + queued]
            assert [j["status"] for j in jobs] == ["succeeded"] * 6, jobs
    finally:
        server.stop()
