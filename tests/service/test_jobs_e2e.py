"""The whole path with real parts: HTTP upload -> Redis -> a real Celery worker process running
the real pipeline -> result files served back, compared with what `ocm detect` writes.
Also: SSE, cancel (queued and running), delete, bad inputs failing their job (the worker goes
on), signed webhooks with retries."""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path

import pytest

from svc_harness import WebhookReceiver, comparable, submit, wait_final, wait_for

SECRET = "whsec_" + "MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"


@pytest.fixture(scope="module")
def svc(deployment_factory):
    # the webhook receiver is on 127.0.0.1: allowed only by the operator setting for private targets
    d = deployment_factory("sqlite", OCM_WEBHOOK_SECRET=SECRET, OCM_WEBHOOK_BACKOFF_S=0.5,
                           OCM_WEBHOOK_ALLOW_PRIVATE="true")
    d.start_api()
    d.start_worker(concurrency=1)
    d.key = d.new_key("e2e")
    return d


@pytest.fixture()
def client(svc):
    with svc.client(svc.key) as c:
        yield c


def sse_events(client, job_id: str, timeout: float = 180) -> list[dict]:
    events = []
    with client.stream("GET", f"/v1/jobs/{job_id}/events", timeout=timeout) as s:
        assert s.status_code == 200
        for line in s.iter_lines():
            if line.startswith("data:"):
                events.append(json.loads(line[5:]))
    return events


def check_whole_path(client, pair, cli_result: Path):
    r = submit(client, pair, label="whole-path")
    assert r.status_code == 202, r.text
    jid = r.json()["id"]
    events = sse_events(client, jid)
    assert events[0]["status"] in ("queued", "running") and events[-1]["status"] == "succeeded"
    stages = [e["progress"]["stage"] for e in events if e["progress"]["stage"]]
    assert len(set(stages)) >= 3, stages  # processing progress, stage by stage (SSE samples it)
    fractions = [e["progress"]["fraction"] for e in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    job = client.get(f"/v1/jobs/{jid}").json()
    assert job["attempts"] == 1 and job["error"] is None and job["started_at"] and job["finished_at"]
    assert job["timings_s"]["total"] > 0 and "render" in job["timings_s"]

    expected = json.loads((cli_result / "result.json").read_text())
    result = client.get(f"/v1/jobs/{jid}/result")
    assert result.status_code == 200 and result.headers["content-type"].startswith("application/json")
    assert job["timings_s"] == result.json()["timings_s"] and "done" not in job["timings_s"]   # the same run's
    assert comparable(result.json()) == comparable(expected)
    s = job["summary"]
    assert s["objects"] == len(expected["objects"]) >= 1
    assert sum(s[k] for k in ("moved", "added", "removed", "changed")) == s["objects"]

    files = sorted(p.relative_to(cli_result).as_posix() for p in cli_result.rglob("*.ply"))
    assert "changes.ply" in files and any(f.startswith("objects/") for f in files)
    for rel in files:
        got = client.get(f"/v1/jobs/{jid}/files/{rel}")
        assert got.status_code == 200, rel
        assert got.content == (cli_result / rel).read_bytes(), rel
    # Range and ETag
    rel = files[0]
    full = (cli_result / rel).read_bytes()
    part = client.get(f"/v1/jobs/{jid}/files/{rel}", headers={"Range": "bytes=10-99"})
    assert part.status_code == 206 and part.content == full[10:100]
    etag = client.get(f"/v1/jobs/{jid}/files/{rel}").headers["etag"]
    assert client.get(f"/v1/jobs/{jid}/files/{rel}", headers={"If-None-Match": etag}).status_code == 304
    assert client.get(f"/v1/jobs/{jid}/files/../inputs/reference.ply").status_code == 404
    assert client.get(f"/v1/jobs/{jid}/files/no/such.ply").status_code == 404
    # the archive holds the same folder
    z = zipfile.ZipFile(io.BytesIO(client.get(f"/v1/jobs/{jid}/archive").content))
    assert sorted(n for n in z.namelist() if n.endswith(".ply")) == files
    assert json.loads(z.read("result.json"))["objects"] == expected["objects"]
    return jid


def test_whole_path_matches_ocm_detect(svc, client, pair, cli_result):
    jid = check_whole_path(client, pair, cli_result)
    # delete removes the job and its files
    assert (svc.data_dir / "jobs" / jid).exists()
    assert client.delete(f"/v1/jobs/{jid}").status_code == 204
    assert not (svc.data_dir / "jobs" / jid).exists()
    assert client.get(f"/v1/jobs/{jid}").status_code == 404


def test_whole_path_on_postgresql(deployment_factory, pair, cli_result):
    d = deployment_factory("postgresql")
    d.start_api()
    d.start_worker(concurrency=1)
    with d.client(d.new_key("pg")) as c:
        check_whole_path(c, pair, cli_result)


def test_cancel_running_and_queued_then_delete(svc, client, pair):
    running = submit(client, pair).json()["id"]
    queued = submit(client, pair).json()["id"]  # behind it: the worker runs one job at a time
    wait_for(lambda: client.get(f"/v1/jobs/{running}").json()["progress"]["stage"] not in (None, "load"), 120,
             0.1, "the job to get past loading")
    # deleting a running job is refused
    r = client.delete(f"/v1/jobs/{running}")
    assert r.status_code == 409 and r.headers["content-type"].startswith("application/problem+json")
    c1 = client.post(f"/v1/jobs/{queued}/cancel")
    assert c1.status_code == 202 and c1.json()["status"] == "cancelled"
    c2 = client.post(f"/v1/jobs/{running}/cancel")
    assert c2.status_code == 202 and c2.json()["status"] == "running" and c2.json()["cancel_requested"]
    job = wait_final(client, running, 120)
    assert job["status"] == "cancelled" and job["summary"] is None
    assert not (svc.data_dir / "jobs" / running / "result").exists()
    q = client.get(f"/v1/jobs/{queued}").json()
    assert q["status"] == "cancelled" and q["attempts"] == 0  # never started
    assert client.get(f"/v1/jobs/{running}/result").status_code == 409
    assert client.delete(f"/v1/jobs/{running}").status_code == 204
    # the worker goes on with the next job
    nxt = submit(client, pair).json()["id"]
    assert wait_final(client, nxt)["status"] == "succeeded"


def test_bad_inputs_fail_their_job_and_the_worker_goes_on(client, pair, tmp_path):
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n"
                       b"property float y\nproperty float z\nend_header\n" + b"\0" * 100)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                      b"property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"frames": "nope"}))
    cases = {"unreadable_file": {**pair, "reference": broken}, "empty_geometry": {**pair, "rescan": empty},
             "bad_poses": {**pair, "poses": poses}}
    ids = {code: submit(client, files).json()["id"] for code, files in cases.items()}
    good = submit(client, pair).json()["id"]
    for code, jid in ids.items():
        job = wait_final(client, jid)
        assert job["status"] == "failed" and job["error"]["code"] == code, job
        assert job["error"]["message"] and job["attempts"] == 1
        assert client.get(f"/v1/jobs/{jid}/result").status_code == 409
    assert wait_final(client, good)["status"] == "succeeded"


def test_webhook_signed_and_retried(svc, client, pair):
    from standardwebhooks.webhooks import Webhook

    hook = WebhookReceiver(fail_first=1)
    try:
        jid = submit(client, pair, callback_url=hook.url).json()["id"]
        assert wait_final(client, jid)["status"] == "succeeded"
        wait_for(lambda: len(hook.calls) >= 2, 60, what="the retried webhook")
        first, second = hook.calls[:2]
        assert second["t"] - first["t"] >= 0.4  # backoff
        for call in (first, second):
            h = call["headers"]
            assert h["webhook-id"] and h["webhook-timestamp"] and h["webhook-signature"].startswith("v1,")
            payload = Webhook(SECRET).verify(call["body"], h)  # HMAC-SHA256 over id.timestamp.body
            assert payload["type"] == "job.succeeded" and payload["data"]["id"] == jid
            assert payload["data"]["summary"]["objects"] >= 1
        assert first["headers"]["webhook-id"] == second["headers"]["webhook-id"]  # same message, retried
        tampered = second["body"].replace(b"succeeded", b"failed")
        with pytest.raises(Exception):
            Webhook(SECRET).verify(tampered, second["headers"])
        time.sleep(1.0)
        assert len(hook.calls) == 2  # delivered: no more attempts
    finally:
        hook.close()


def test_binary_pcd_inputs_run_to_the_end(client, pair, tmp_path):
    """Binary and binary_compressed PCD (documented inputs, once refused with 415) are accepted and run."""
    import open3d as o3d

    out = {}
    for name, compressed in (("reference", False), ("rescan", True)):
        cloud = o3d.io.read_point_cloud(pair[name])
        path = tmp_path / f"{name}.pcd"
        assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=compressed)
        head = path.read_bytes()[:400]
        assert (b"DATA binary_compressed" if compressed else b"DATA binary\n") in head
        out[name] = path
    r = submit(client, {**pair, **out})
    assert r.status_code == 202, r.text
    assert {r.json()["inputs"][k]["kind"] for k in ("reference", "rescan")} == {"pcd"}
    job = wait_final(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    assert job["summary"]["objects"] >= 1
