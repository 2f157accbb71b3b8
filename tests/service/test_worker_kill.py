"""Workers killed with SIGKILL in the middle of a job (real Celery processes, real Redis):
the job still ends, succeeded after redelivery or failed with 'attempts_exhausted' after the
attempt cap, and nothing is left running."""

from __future__ import annotations

import os
import signal
import time

import pytest

from svc_harness import submit, wait_final, wait_for, wait_mid_run

# slower than the other tests' config, so that there is time to kill a worker mid-job
SLOW_CONFIG = {"input": {"sample_spacing": 0.03}, "registration": {"ransac_iterations": 1500}}
LIMITS = dict(OCM_SOFT_TIME_LIMIT_S=25, OCM_TIME_LIMIT_S=30, OCM_VISIBILITY_TIMEOUT_S=35, OCM_RESTORE_INTERVAL_S=2)


def worker_pid_of(svc, jid: str) -> int:
    from service import jobstore

    job = jobstore.get(svc.db_url, jid)
    return int(job.worker.rsplit(":", 1)[1])


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie is not running
        return fh.read().split(")")[-1].split()[0] != "Z"


@pytest.fixture(scope="module")
def svc(deployment_factory):
    d = deployment_factory("sqlite", OCM_MAX_ATTEMPTS=2, **LIMITS)
    d.start_api()
    d.worker = d.start_worker(concurrency=1)
    d.key = d.new_key("kill")
    return d


def test_pool_child_killed_mid_job_is_redelivered_and_succeeds(svc, pair):
    with svc.client(svc.key) as c:
        jid = submit(c, pair, config=SLOW_CONFIG).json()["id"]
        wait_mid_run(c, jid, 1, timeout=120, interval=0.05)
        pid = worker_pid_of(svc, jid)
        assert pid in svc.worker.children()
        os.kill(pid, signal.SIGKILL)
        job = wait_final(c, jid, 180)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job
        assert job["summary"]["objects"] >= 1
        assert c.get(f"/v1/jobs/{jid}/result").json()["objects"]
        assert not list((svc.data_dir / "jobs" / jid).glob(".result-*"))  # the dead attempt's leftovers are gone
        assert not pid_alive(pid)
        wait_for(lambda: len(svc.worker.children()) == 1, 30, what="the pool to replace its child")


def test_attempt_cap_fails_the_job_with_a_clear_code(svc, pair):
    with svc.client(svc.key) as c:
        jid = submit(c, pair, config=SLOW_CONFIG).json()["id"]
        for attempt in (1, 2):
            wait_mid_run(c, jid, attempt, timeout=120, interval=0.05)
            os.kill(worker_pid_of(svc, jid), signal.SIGKILL)
        job = wait_final(c, jid, 180)
        assert job["status"] == "failed" and job["error"]["code"] == "attempts_exhausted", job
        assert job["attempts"] == 2 and "2" in job["error"]["message"]
        # the worker serves the next job
        nxt = submit(c, pair).json()["id"]
        assert wait_final(c, nxt)["status"] == "succeeded"


@pytest.mark.slow
def test_whole_worker_killed_job_redelivered_to_another_worker(deployment_factory, pair):
    d = deployment_factory("sqlite", **LIMITS)
    d.start_api()
    w1 = d.start_worker(concurrency=1)
    with d.client(d.new_key("kill2")) as c:
        jid = submit(c, pair, config=SLOW_CONFIG).json()["id"]
        wait_mid_run(c, jid, 1, timeout=120, interval=0.05)
        group = w1.group_pids()
        w1.kill_group(signal.SIGKILL)  # the machine is gone: main process and pool children
        wait_for(lambda: not w1.group_pids(), 10, what="the killed worker's processes to go")
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "running"  # nobody told the database
        t0 = time.time()
        d.start_worker(concurrency=1)  # another worker; Redis hands the unacked job over after the visibility timeout
        job = wait_final(c, jid, LIMITS["OCM_VISIBILITY_TIMEOUT_S"] + 90)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job
        assert time.time() - t0 < LIMITS["OCM_VISIBILITY_TIMEOUT_S"] + 40
        assert not any(pid_alive(p) for p in group)
