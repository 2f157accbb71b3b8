"""/v1/scenes with real parts (uvicorn, Celery worker, Redis, SQLite and PostgreSQL): a scene with
three revisits of a real ScanNet room (tests/scene_visits.py: an object moved twice, another
removed then back), its history and tracked objects, the reference cache, a promote, webhooks,
idempotency, tenancy and problem+json."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from scene_visits import build_visits, carried, data_root, near, track_near  # noqa: E402
from svc_harness import WebhookReceiver, wait_final  # noqa: E402

ROOT = data_root()
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def svc(request, deployment_factory):
    d = deployment_factory(request.param)
    d.start_api()
    return d


def _create(c, path, **fields):
    with open(path, "rb") as fh:
        return c.post("/v1/scenes", files={"reference": ("reference.ply", fh)}, data=fields)


def _revisit(c, scene_id, path, **fields):
    with open(path, "rb") as fh:
        return c.post(f"/v1/scenes/{scene_id}/revisits", files={"rescan": ("rescan.ply", fh)}, data=fields)


def test_scene_resource_tenancy_idempotency_and_problems(svc, pair):
    a, b = svc.client(svc.new_key("tenant-a")), svc.client(svc.new_key("tenant-b"))
    r = _create(a, pair["reference"], label="site-a/room-1", metadata=json.dumps({"floor": 2}))
    assert r.status_code == 201, r.text
    scene = r.json()
    assert r.headers["location"] == f"/v1/scenes/{scene['id']}"
    assert scene["metadata"] == {"floor": 2} and scene["reference"]["visit"] == 0 and scene["revisits"] == 0
    assert _create(a, pair["reference"], label="site-b/room-1").status_code == 201
    assert [s["label"] for s in a.get("/v1/scenes", params={"label_prefix": "site-a/"}).json()["items"]] == \
        ["site-a/room-1"]
    assert len(a.get("/v1/scenes", params={"label": "site-b/room-1"}).json()["items"]) == 1
    page = a.get("/v1/scenes", params={"limit": 1}).json()
    assert len(page["items"]) == 1 and page["next_cursor"]
    assert len(a.get("/v1/scenes", params={"limit": 1, "cursor": page["next_cursor"]}).json()["items"]) == 1
    # idempotency: same key + payload -> the same scene; other payload -> 422
    with open(pair["reference"], "rb") as fh:
        body = fh.read()
    k = {"Idempotency-Key": "scene-1"}
    r1 = a.post("/v1/scenes", files={"reference": ("r.ply", body)}, data={"label": "x"}, headers=k)
    r2 = a.post("/v1/scenes", files={"reference": ("r.ply", body)}, data={"label": "x"}, headers=k)
    assert r1.status_code == r2.status_code == 201 and r1.json()["id"] == r2.json()["id"]
    assert r2.headers["idempotent-replayed"] == "true"
    r3 = a.post("/v1/scenes", files={"reference": ("r.ply", body)}, data={"label": "y"}, headers=k)
    assert r3.status_code == 422 and r3.json()["code"] == "idempotency_mismatch"
    # tenancy: another tenant sees none of it
    sid = scene["id"]
    assert b.get("/v1/scenes").json()["items"] == []
    for method, path in (("GET", ""), ("GET", "/history"), ("GET", "/objects"), ("GET", "/objects/0"),
                         ("DELETE", "")):
        r = b.request(method, f"/v1/scenes/{sid}{path}")
        assert r.status_code == 404 and r.headers["content-type"].startswith(PROBLEM), (method, path)
    assert _revisit(b, sid, pair["rescan"]).status_code == 404
    assert b.post(f"/v1/scenes/{sid}/reference", json={"revisit_id": "0" * 32}).status_code == 404
    # bad input: problem+json
    bad = [a.post("/v1/scenes", files={"label": (None, "no file")}),
           a.post("/v1/scenes", files={"reference": ("r.ply", b"not geometry at all")}),
           a.post("/v1/scenes", files={"reference": ("r.ply", body)}, data={"metadata": "[1]"}),
           _revisit(a, sid, pair["rescan"], compare_to="yesterday"),
           _revisit(a, sid, pair["rescan"], compare_to="previous"),   # no revisit yet
           a.post(f"/v1/scenes/{sid}/reference", json={"revisit_id": "0" * 32}),
           a.post(f"/v1/scenes/{sid}/reference", json={"revisit_id": "nope"}),
           a.get(f"/v1/scenes/{sid}/objects/7"),
           a.post("/v1/scenes", files={"reference": ("r.ply", body)}, data={"metadata": "{not json"}),
           _revisit(a, sid, pair["rescan"], callback_url="ftp://example")]
    assert [r.status_code for r in bad] == [422, 415, 422, 422, 409, 404, 422, 404, 422, 422]
    assert all(r.headers["content-type"].startswith(PROBLEM) for r in bad)
    assert [r.json()["code"] for r in bad[2:5]] == ["bad_metadata", "bad_compare_to", "no_previous_visit"]
    assert bad[2].json()["detail"] == "metadata must be a JSON object."
    assert bad[8].json()["code"] == "bad_metadata" and bad[8].json()["detail"].startswith("metadata is not JSON: ")
    assert bad[9].json()["code"] == "bad_callback_url"
    assert not list((svc.data_dir / "uploads").iterdir())   # every refused upload's staging removed
    # a revisit is a job: idempotent per tenant, listed in the history, cancelled like any job
    with open(pair["rescan"], "rb") as fh:
        rescan = fh.read()
    k = {"Idempotency-Key": "visit-1"}
    v1 = a.post(f"/v1/scenes/{sid}/revisits", files={"rescan": ("r.ply", rescan)}, headers=k)
    v2 = a.post(f"/v1/scenes/{sid}/revisits", files={"rescan": ("r.ply", rescan)}, headers=k)
    assert v1.status_code == v2.status_code == 202 and v1.json()["id"] == v2.json()["id"]
    assert v2.headers["idempotent-replayed"] == "true"
    other = a.post("/v1/scenes", files={"reference": ("r.ply", body)}).json()["id"]
    v3 = a.post(f"/v1/scenes/{other}/revisits", files={"rescan": ("r.ply", rescan)}, headers=k)
    assert v3.status_code == 422 and v3.json()["code"] == "idempotency_mismatch"   # same key, other scene
    job = v1.json()
    assert job["status"] == "queued" and job["scene"]["visit"] == 1 and job["label"] == "site-a/room-1"
    assert b.get(f"/v1/jobs/{job['id']}").status_code == 404
    hist = a.get(f"/v1/scenes/{sid}/history").json()
    assert [(e["visit"], e["status"], e["job"]["id"]) for e in hist["items"]] == [(1, "queued", job["id"])]
    assert a.get(f"/v1/scenes/{sid}").json()["revisits"] == 1
    assert a.get(f"/v1/scenes/{sid}/objects").json() == {"visits": [], "items": []}
    busy = a.delete(f"/v1/scenes/{sid}")
    assert busy.status_code == 409 and busy.json()["code"] == "scene_busy"
    assert a.post(f"/v1/jobs/{job['id']}/cancel").json()["status"] == "cancelled"
    r = a.post(f"/v1/scenes/{sid}/reference", json={"revisit_id": job["id"]})
    assert r.status_code == 409 and r.json()["code"] == "not_succeeded"
    assert a.delete(f"/v1/scenes/{sid}").status_code == 204
    assert a.get(f"/v1/scenes/{sid}").status_code == 404
    assert a.get(f"/v1/jobs/{job['id']}").status_code == 404   # its revisits went with it


def test_cleanup_removes_orphan_scene_folders_only(svc, pair):
    import os
    import time

    from service.maintenance import cleanup
    from service.scenestore import scene_dir
    from service.storage import Storage

    c = svc.client(svc.new_key("cleanup"))
    kept = _create(c, pair["reference"]).json()["id"]
    storage = Storage(svc.data_dir)
    orphan = scene_dir(storage, "ab" * 16)   # a reference moved in, its row never written (a crash)
    (orphan / "reference" / "v0").mkdir(parents=True)
    (orphan / "reference" / "v0" / "reference.ply").write_bytes(b"ply")
    young = scene_dir(storage, "cd" * 16)
    young.mkdir(parents=True)                 # a scene being created right now
    old = time.time() - 7 * 3600
    for d in (orphan, scene_dir(storage, kept)):
        os.utime(d, (old, old))
    report = cleanup(svc.settings())
    assert report["orphan_dirs"] >= 1
    assert not orphan.exists() and young.exists() and scene_dir(storage, kept).is_dir()
    assert c.get(f"/v1/scenes/{kept}").status_code == 200


@pytest.fixture(scope="module")
def pg_svc(deployment_factory):
    """The revisits' pipeline runs on PostgreSQL (the resource tests above run on both databases)."""
    d = deployment_factory("postgresql", OCM_WEBHOOK_ALLOW_PRIVATE="true")
    d.start_api()
    return d


@pytest.mark.skipif(ROOT is None, reason="the shared ScanNet rooms (../shared/data/scannet_votenet_instances) "
                    "are absent")
def test_three_revisits_history_tracks_cache_and_promote(pg_svc, tmp_path_factory):
    svc = pg_svc
    folder = tmp_path_factory.mktemp("visits")
    truth = build_visits(ROOT, folder)
    svc.start_worker()
    c = svc.client(svc.new_key("rooms"))
    hook = WebhookReceiver()
    try:
        scene = _create(c, folder / "reference.ply", label="room-5").json()
        sid = scene["id"]
        jobs = []
        for k in (1, 2, 3):
            fields = {"callback_url": hook.url} if k == 1 else {}
            r = _revisit(c, sid, folder / f"visit{k}.ply", **fields)
            assert r.status_code == 202, r.text
            job = r.json()
            assert job["scene"] == {"id": sid, "visit": k, "compare_to": "reference", "baseline_visit": 0}
            assert r.headers["location"] == f"/v1/jobs/{job['id']}"
            jobs.append(job["id"])
        done = [wait_final(c, j, 300) for j in jobs]
        assert [j["status"] for j in done] == ["succeeded"] * 3, [j.get("error") for j in done]
        hist = c.get(f"/v1/scenes/{sid}/history").json()
        assert [e["visit"] for e in hist["items"]] == [1, 2, 3]
        assert [e["job"]["id"] for e in hist["items"]] == jobs
        s1, s2, s3 = (e["summary"] for e in hist["items"])
        assert (s1["moved"], s1["removed"]) == (1, 0)
        assert (s2["moved"], s2["removed"]) == (1, 1)
        assert (s3["moved"], s3["removed"]) == (1, 0)
        # the reference's own work: stored by the first revisit, reused by the others
        caches = [c.get(f"/v1/jobs/{j}/result").json()["inputs"]["reference_cache"] for j in jobs]
        assert caches[0]["reused"] == [] and "depths" in caches[0]["stored"]
        assert caches[1]["reused"] == caches[2]["reused"] == ["alignment", "coverage", "depths", "geometry", "scan",
                                                              "supervoxels", "thinned", "tree", "up", "views"]
        # the webhook of a revisit: the job resource, with its scene
        hook_calls = [json.loads(x["body"]) for x in hook.calls]
        assert hook_calls and hook_calls[-1]["type"] == "job.succeeded"
        assert hook_calls[-1]["data"]["scene"]["id"] == sid
        # tracked objects: X moved twice, Y removed then back
        objs = c.get(f"/v1/scenes/{sid}/objects").json()
        assert objs["visits"] == [1, 2, 3]
        x = track_near(objs["items"], truth["x_reference"])
        y = track_near(objs["items"], truth["y_reference"])
        assert x["moves"] == 2 and [s["event"] for s in x["states"]] == ["seen", "moved", "moved", "unchanged"]
        assert [s["event"] for s in y["states"]] == ["seen", "unchanged", "removed", "added"]
        one = c.get(f"/v1/scenes/{sid}/objects/{x['id']}").json()
        assert one == x
        t1, t2 = np.array(truth["t1"]), np.array(truth["t2"])
        st = {s["visit"]: s for s in one["states"]}
        assert near(carried(st[2]["transform"], truth["x_reference"]), carried(t2 @ t1, truth["x_reference"]))
        assert [o["id"] for o in c.get(f"/v1/scenes/{sid}/objects", params={"min_moves": 2}).json()["items"]] \
            == [x["id"]]
        # compare_to=previous: against visit 3's aligned rescan
        r = _revisit(c, sid, folder / "visit3.ply", compare_to="previous")
        assert r.json()["scene"]["baseline_visit"] == 3
        prev = wait_final(c, r.json()["id"], 300)
        assert prev["status"] == "succeeded" and prev["summary"]["moved"] == 0, prev
        # promote visit 1: the next revisit compares to it (X moved by t2 alone), the history is kept
        r = c.post(f"/v1/scenes/{sid}/reference", json={"revisit_id": jobs[0]})
        assert r.status_code == 200 and r.json()["reference"]["visit"] == 1
        assert [p["visit"] for p in r.json()["references"]] == [0, 1]
        r = _revisit(c, sid, folder / "visit3.ply")
        job = r.json()
        assert job["scene"]["baseline_visit"] == 1 and job["scene"]["visit"] == 5
        after = wait_final(c, job["id"], 300)
        assert after["status"] == "succeeded", after
        res = c.get(f"/v1/jobs/{job['id']}/result").json()
        assert res["inputs"]["reference_cache"]["reused"] == []   # the promote dropped the old products
        moved = [o for o in res["objects"] if o["change"] == "moved"]
        assert len(moved) == 1
        c1 = carried(t1, truth["x_reference"])
        assert near(carried(moved[0]["transform"], c1), carried(t2, c1))
        assert [e["visit"] for e in c.get(f"/v1/scenes/{sid}/history").json()["items"]] == [1, 2, 3, 4, 5]
        # busy scenes are not deleted; a finished one goes with its revisits
        assert c.delete(f"/v1/scenes/{sid}").status_code == 204
        assert c.get(f"/v1/jobs/{jobs[0]}").status_code == 404
    finally:
        hook.close()
