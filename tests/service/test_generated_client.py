"""A client generated from openapi/openapi.json (openapi-python-client, as an integrator would: no
config, no workaround) drives a real service (uvicorn, a Celery worker, Redis, SQLite) through
submit -> events -> job -> list -> result -> files -> file -> archive -> cancel -> delete, and a scene
through create -> get -> list -> delete."""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import httpx
import pytest

from service.result_schema import ResultV1
from svc_harness import FAST_CONFIG, ROOT

SPEC = ROOT / "openapi" / "openapi.json"
GENERATOR = Path(sys.executable).parent / "openapi-python-client"


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    """The generated package ``ocm_client`` (imported from a temporary folder)."""
    out = tmp_path_factory.mktemp("generated")
    assert GENERATOR.exists(), f"{GENERATOR} is missing: `make install` installs the test extra"
    env = {**os.environ, "PATH": f"{GENERATOR.parent}{os.pathsep}{os.environ.get('PATH', '')}"}  # its ruff
    r = subprocess.run([str(GENERATOR), "generate", "--path", str(SPEC), "--meta", "none",
                        "--output-path", str(out / "ocm_client")], capture_output=True, text=True, env=env,
                       timeout=300, cwd=out)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log
    # every operation and response made it into the client (the generator warns about what it drops)
    assert "Warning" not in log and "will be omitted" not in log, log
    sys.path.insert(0, str(out))
    try:
        pkg = importlib.import_module("ocm_client")
        mods = {name: importlib.import_module(f"ocm_client.api.jobs.{name}") for name in (
            "submit_job", "job_events", "get_job", "list_jobs", "get_result", "list_files", "get_file",
            "get_archive", "cancel_job", "delete_job")}
        mods.update({name: importlib.import_module(f"ocm_client.api.scenes.{name}") for name in (
            "create_scene", "get_scene", "list_scenes", "delete_scene")})
        models = importlib.import_module("ocm_client.models")
        types = importlib.import_module("ocm_client.types")
    finally:
        sys.path.remove(str(out))
    return pkg, mods, models, types


@pytest.fixture(scope="module")
def svc(deployment_factory):
    d = deployment_factory("sqlite")
    d.start_api()
    d.start_worker(concurrency=1)
    d.key = d.new_key("generated")
    return d


def _events(raw: bytes) -> list[dict]:
    """Server-Sent Events parsed per the WHATWG rules we use (event, id, data lines; comments skipped)."""
    out = []
    for block in raw.decode().replace("\r\n", "\n").split("\n\n"):
        ev = {}
        for line in block.split("\n"):
            if not line or line.startswith(":"):
                continue
            field, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            ev[field] = ev[field] + "\n" + value if field == "data" and "data" in ev else value
        if ev:
            out.append(ev)
    return out


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_generated_client_runs_the_whole_path(gen, svc, pair):
    pkg, api, models, types = gen
    client = pkg.AuthenticatedClient(base_url=svc.base_url, token=svc.key, timeout=httpx.Timeout(300),
                                     raise_on_unexpected_status=True)
    files = {}
    handles = []
    for name in ("reference", "rescan", "poses"):
        fh = open(pair[name], "rb")
        handles.append(fh)
        files[name] = types.File(payload=fh, file_name=Path(pair[name]).name)
    try:
        body = models.SubmitJobBody(**files, config=json.dumps(FAST_CONFIG), label="generated/room-1")
        r = api["submit_job"].sync_detailed(client=client, body=body)
    finally:
        for fh in handles:
            fh.close()
    assert r.status_code == 202, r.content
    job = r.parsed
    assert isinstance(job, models.Job) and job.status in ("queued", "running")
    assert r.headers["location"] == f"/v1/jobs/{job.id}"

    # events: the stream ends after the final state; each event's data is a Job
    ev = api["job_events"].sync_detailed(client=client, job_id=job.id)
    assert ev.status_code == 200 and ev.headers["content-type"].startswith("text/event-stream")
    events = _events(ev.content)
    assert events and all(e["event"] == "job" for e in events), events
    states = [models.Job.from_dict(json.loads(e["data"])) for e in events]
    assert [int(e["id"]) for e in events] == list(range(1, len(events) + 1))
    assert states[-1].status == "succeeded" and states[-1].progress.fraction == 1.0

    got = api["get_job"].sync(client=client, job_id=job.id)
    assert isinstance(got, models.Job) and got.status == "succeeded" and got.summary.objects >= 1
    assert got.links.files == f"/v1/jobs/{job.id}/files"
    listed = api["list_jobs"].sync(client=client, label="generated/room-1", limit=100)
    assert [j.id for j in listed.items] == [job.id]

    # result: the typed model (result.json schema v1), the same content as the file
    result = api["get_result"].sync(client=client, job_id=job.id)
    assert isinstance(result, models.Result), result
    raw = httpx.get(f"{svc.base_url}/v1/jobs/{job.id}/result", headers={"Authorization": f"Bearer {svc.key}"}).json()
    assert result.to_dict() == raw
    ResultV1.model_validate(raw)  # the service's own model of result.json v1 (the spec's Result)
    assert result.schema_version == 1 and result.frame == "reference"
    assert len(result.objects) == got.summary.objects
    moved = [o for o in result.objects if o.change == "moved"]
    assert moved and len(moved[0].transform) == 4 and moved[0].reference.num_points > 0

    # the file listing (links.files) and each file through the client
    listing = api["list_files"].sync(client=client, job_id=job.id)
    assert isinstance(listing, models.ResultFileList), listing
    by_path = {f.path: f for f in listing.items}
    assert {"result.json", "changes.ply"} <= set(by_path)
    for o in result.objects:
        for side in (o.reference, o.rescan):
            if side:
                assert side.points in by_path
    contents = {}
    for f in listing.items:
        resp = api["get_file"].sync_detailed(client=client, job_id=job.id, path=f.path)
        assert resp.status_code == 200, (f.path, resp.content[:200])
        data = resp.parsed.payload.read()
        assert len(data) == f.size and hashlib.sha256(data).hexdigest() == f.sha256, f.path
        assert resp.headers["content-type"].startswith(f.content_type), (f.path, resp.headers["content-type"])
        assert f.href == f"/v1/jobs/{job.id}/files/{f.path}"
        contents[f.path] = data
    assert json.loads(contents["result.json"]) == raw

    # the archive: a zip of exactly the listed files
    arch = api["get_archive"].sync_detailed(client=client, job_id=job.id)
    assert arch.status_code == 200 and arch.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(arch.parsed.payload.read())) as z:
        assert sorted(z.namelist()) == sorted(by_path)
        assert all(z.read(p) == contents[p] for p in by_path)
    octet = httpx.get(f"{svc.base_url}/v1/jobs/{job.id}/archive", headers={
        "Authorization": f"Bearer {svc.key}", "Accept": "application/octet-stream"})
    assert octet.headers["content-type"] == "application/octet-stream" and octet.content == arch.content

    # errors come back typed: ProblemDetail with its code
    c = api["cancel_job"].sync_detailed(client=client, job_id=job.id)
    assert c.status_code == 409 and isinstance(c.parsed, models.ProblemDetail) and c.parsed.code == "job_final"
    d = api["delete_job"].sync_detailed(client=client, job_id=job.id)
    assert d.status_code == 204
    gone = api["get_job"].sync_detailed(client=client, job_id=job.id)
    assert gone.status_code == 404 and isinstance(gone.parsed, models.ProblemDetail)
    assert gone.parsed.code == "not_found" and gone.parsed.type_.endswith("/not_found")


def test_generated_client_creates_lists_and_deletes_a_scene(gen, svc, pair):
    pkg, api, models, types = gen
    client = pkg.AuthenticatedClient(base_url=svc.base_url, token=svc.key, timeout=httpx.Timeout(60),
                                     raise_on_unexpected_status=True)
    with open(pair["reference"], "rb") as ref, open(pair["poses"], "rb") as poses:
        body = models.CreateSceneBody(reference=types.File(payload=ref, file_name="reference.ply"),
                                      poses=types.File(payload=poses, file_name="poses.json"),
                                      label="generated/site-1", metadata=json.dumps({"floor": 2}))
        r = api["create_scene"].sync_detailed(client=client, body=body)
    assert r.status_code == 201, r.content
    scene = r.parsed
    assert isinstance(scene, models.Scene) and r.headers["location"] == f"/v1/scenes/{scene.id}"
    assert scene.reference.visit == 0 and scene.reference.has_poses and scene.revisits == 0
    assert scene.reference.size == Path(pair["reference"]).stat().st_size
    assert scene.metadata.to_dict() == {"floor": 2} and scene.links.revisits == f"/v1/scenes/{scene.id}/revisits"

    got = api["get_scene"].sync(client=client, scene_id=scene.id)
    assert isinstance(got, models.Scene) and got.to_dict() == scene.to_dict()
    listed = api["list_scenes"].sync(client=client, label="generated/site-1", limit=100)
    assert isinstance(listed, models.SceneList) and [s.id for s in listed.items] == [scene.id]

    d = api["delete_scene"].sync_detailed(client=client, scene_id=scene.id)
    assert d.status_code == 204
    gone = api["get_scene"].sync_detailed(client=client, scene_id=scene.id)
    assert gone.status_code == 404 and isinstance(gone.parsed, models.ProblemDetail)
    assert gone.parsed.code == "not_found"
    assert api["list_scenes"].sync(client=client, label="generated/site-1").items == []
