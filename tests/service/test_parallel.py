"""20 jobs submitted at once from parallel clients (small scenes): all succeed, each with the
result `ocm detect` gives. (Throughput is measured by scripts/bench_service.py, not here.)"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import pytest

from svc_harness import comparable, submit, wait_final

N_JOBS = 20


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_twenty_parallel_jobs_all_succeed_with_correct_results(deployment_factory, pair, cli_result):
    d = deployment_factory("sqlite", OCM_METRICS_TOKEN="parallel-metrics-token")
    d.start_api()
    d.start_worker(concurrency=2)
    key = d.new_key("parallel")
    expected = comparable(json.loads((cli_result / "result.json").read_text()))

    def one(i: int) -> tuple[str, dict]:
        with d.client(key) as c:  # one client per caller
            r = submit(c, pair, label=f"p{i}", headers={"Idempotency-Key": f"parallel-{i}"})
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            job = wait_final(c, jid, 840)
            return jid, job

    with ThreadPoolExecutor(N_JOBS) as pool:
        done = list(pool.map(one, range(N_JOBS)))
    assert len({jid for jid, _ in done}) == N_JOBS
    with d.client(key) as c:
        for jid, job in done:
            assert job["status"] == "succeeded" and job["attempts"] == 1, job
            assert comparable(c.get(f"/v1/jobs/{jid}/result").json()) == expected
        listed = c.get("/v1/jobs", params={"status": "succeeded", "limit": 100}).json()["items"]
        assert len(listed) == N_JOBS
        metrics = c.get("/metrics", headers={"Authorization": "Bearer parallel-metrics-token"}).text
        assert 'ocm_jobs{status="succeeded"} 20.0' in metrics
