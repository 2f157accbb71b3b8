"""The API contract in openapi/openapi.json says what the service does: readable operation ids,
documented stages, bounds and fields, the SSE stream's events (checked against real streams),
problem types; against a real API process (uvicorn, Redis, SQLite) where behaviour is checked."""

from __future__ import annotations

import json
import threading

import httpx
import pytest
from fastapi import APIRouter, FastAPI
from jsonschema import Draft202012Validator

from svc_harness import ROOT, submit

SPEC = json.loads((ROOT / "openapi" / "openapi.json").read_text())
PROBLEM_BASE = "https://objects-can-move.dev/problems/"
JOBS_OPERATIONS = {
    ("post", "/v1/jobs"): "submit_job", ("get", "/v1/jobs"): "list_jobs", ("get", "/v1/jobs/{job_id}"): "get_job",
    ("delete", "/v1/jobs/{job_id}"): "delete_job", ("post", "/v1/jobs/{job_id}/cancel"): "cancel_job",
    ("get", "/v1/jobs/{job_id}/events"): "job_events", ("get", "/v1/jobs/{job_id}/result"): "get_result",
    ("get", "/v1/jobs/{job_id}/files"): "list_files", ("get", "/v1/jobs/{job_id}/files/{path}"): "get_file",
    ("get", "/v1/jobs/{job_id}/archive"): "get_archive", ("get", "/healthz"): "get_health",
    ("get", "/readyz"): "get_readiness", ("get", "/metrics"): "get_metrics",
}


def op(method: str, path: str) -> dict:
    return SPEC["paths"][path][method]


def validator(schema: dict) -> Draft202012Validator:
    """A validator for a part of the spec, its $refs resolved against the spec's components."""
    return Draft202012Validator({**schema, "components": SPEC["components"]})


def test_operation_ids_are_readable_and_unique():
    for (method, path), oid in JOBS_OPERATIONS.items():
        assert op(method, path)["operationId"] == oid, (method, path)
    ids = [o["operationId"] for item in SPEC["paths"].values() for o in item.values()]
    assert len(ids) == len(set(ids))


def test_operation_id_helper_refuses_duplicates_and_unnamed_routes():
    from service.openapi import check_operation_ids, operation_id

    app = FastAPI(generate_unique_id_function=operation_id)
    a, b = APIRouter(prefix="/a"), APIRouter(prefix="/b")

    @a.get("/x")
    def list_things():
        return {}

    @b.get("/y", name="list_things")
    def other():
        return {}

    app.include_router(a)
    assert app.openapi()["paths"]["/a/x"]["get"]["operationId"] == "list_things"  # the function's name
    app.include_router(b)
    app.openapi_schema = None
    with pytest.raises(ValueError, match="list_things"), pytest.warns(UserWarning, match="Duplicate Operation ID"):
        check_operation_ids(app.openapi())
    with pytest.raises(ValueError, match="snake_case"):
        check_operation_ids({"paths": {"/z": {"get": {"operationId": "getThing-z"}}}})


def test_progress_stages_are_the_pipelines():
    from pipeline.pipeline import STAGES
    from service.schemas import PROGRESS_STAGES

    assert PROGRESS_STAGES == (*STAGES, "done")
    described = SPEC["components"]["schemas"]["Progress"]["properties"]["stage"]["description"]
    assert all(s in described for s in PROGRESS_STAGES) and '"done"' in described


def test_the_spec_documents_fields_bounds_and_types():
    params = {p["name"]: p for p in op("get", "/v1/jobs")["parameters"]}
    assert params["limit"]["schema"]["maximum"] == 100 and params["limit"]["schema"]["minimum"] == 1
    assert "100" in params["limit"]["description"]
    form = op("post", "/v1/jobs")["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    for name in ("reference", "rescan", "poses", "rescan_to_reference", "config", "callback_url", "label"):
        assert form[name].get("description"), name
    assert "metres" in form["reference"]["description"] and "PLY" in form["reference"]["description"]
    result = op("get", "/v1/jobs/{job_id}/result")["responses"]
    assert result["200"]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/Result"}
    assert {"206", "304", "400", "416"} <= set(result)
    files = op("get", "/v1/jobs/{job_id}/files/{path}")["responses"]
    assert list(files["200"]["content"]) == ["application/octet-stream", "application/json"]
    archive = op("get", "/v1/jobs/{job_id}/archive")["responses"]
    assert list(archive["200"]["content"]) == ["application/zip", "application/octet-stream"]
    listing = op("get", "/v1/jobs/{job_id}/files")["responses"]["200"]["content"]["application/json"]
    assert listing["schema"] == {"$ref": "#/components/schemas/ResultFileList"}
    events = op("get", "/v1/jobs/{job_id}/events")["responses"]["200"]["content"]
    assert list(events) == ["text/event-stream"]
    kinds = {e["properties"]["event"]["const"] for e in events["text/event-stream"]["itemSchema"]["oneOf"]}
    assert kinds == {"job", "deleted"}
    for path, item in SPEC["paths"].items():  # every error: problem+json ProblemDetail
        for method, o in item.items():
            for code, resp in o["responses"].items():
                if code[0] in "45":
                    assert resp["content"] == {"application/problem+json": {
                        "schema": {"$ref": "#/components/schemas/ProblemDetail"}}}, (method, path, code)


@pytest.fixture(scope="module")
def api(deployment_factory):
    d = deployment_factory("sqlite")  # no worker: a submitted job stays queued
    d.start_api()
    d.key = d.new_key("contract")
    return d


def test_problem_types_are_snake_case_codes_everywhere(api):
    with api.client(api.key) as c:
        answers = [c.get("/no/such/route"), c.get("/v1/jobs/" + "0" * 32), c.put("/healthz"),
                   c.get("/v1/jobs", params={"limit": 101}), c.get("/v1/jobs/" + "0" * 32 + "/files")]
    assert [r.status_code for r in answers] == [404, 404, 405, 422, 404]
    for r in answers:
        body = r.json()
        assert r.headers["content-type"].startswith("application/problem+json")
        assert body["type"] == PROBLEM_BASE + body["code"] and "-" not in body["code"], body
    assert [r.json()["code"] for r in answers] == ["not_found", "not_found", "method_not_allowed",
                                                   "validation_error", "not_found"]


def test_page_cursors_are_exactly_what_the_pattern_admits(api, pair):
    import re

    schema = next(p for p in op("get", "/v1/jobs")["parameters"] if p["name"] == "cursor")["schema"]
    pattern = next(s["pattern"] for s in schema["anyOf"] if s.get("type") == "string")
    with api.client(api.key) as c:
        ids = [submit(c, pair, label="paging").json()["id"] for _ in range(3)]
        page = c.get("/v1/jobs", params={"label": "paging", "limit": 2}).json()
        assert re.fullmatch(pattern, page["next_cursor"])
        rest = c.get("/v1/jobs", params={"label": "paging", "limit": 2, "cursor": page["next_cursor"]}).json()
        assert [j["id"] for j in page["items"] + rest["items"]] == ids[::-1] and rest["next_cursor"] is None
        # any cursor the pattern admits is valid (a page after that point), others are 422
        assert c.get("/v1/jobs", params={"cursor": "9" * 16 + "_" + "f" * 32}).status_code == 200
        assert c.get("/v1/jobs", params={"cursor": "eyJhIjoxfQ"}).status_code == 422
        for jid in ids:
            assert c.delete(f"/v1/jobs/{jid}").status_code == 204


def test_event_streams_match_the_item_schema_including_deleted(api, pair):
    """A queued job's stream: its `job` event, then `deleted` when the job is deleted; both as declared."""
    item = validator(op("get", "/v1/jobs/{job_id}/events")["responses"]["200"]["content"]["text/event-stream"]
                     ["itemSchema"])
    job_schema = validator({"$ref": "#/components/schemas/Job"})
    with api.client(api.key) as c:
        jid = submit(c, pair, label="sse").json()["id"]
    events, opened = [], threading.Event()

    def follow():
        with httpx.Client(base_url=api.base_url, headers={"Authorization": f"Bearer {api.key}"}, timeout=60) as c:
            with c.stream("GET", f"/v1/jobs/{jid}/events") as s:
                assert s.headers["content-type"].startswith("text/event-stream")
                ev = {}
                for line in s.iter_lines():
                    if not line:
                        if ev:
                            events.append(ev)
                            opened.set()
                        ev = {}
                    elif not line.startswith(":"):
                        field, _, value = line.partition(":")
                        ev[field] = value[1:] if value.startswith(" ") else value

    t = threading.Thread(target=follow, daemon=True)
    t.start()
    assert opened.wait(30), "no first event"
    with api.client(api.key) as c:
        assert c.delete(f"/v1/jobs/{jid}").status_code == 204
    t.join(30)
    assert not t.is_alive(), "the stream did not end after the job was deleted"
    assert [e["event"] for e in events] == ["job", "deleted"], events
    for e in events:
        item.validate(e)
    job_schema.validate(json.loads(events[0]["data"]))
    assert json.loads(events[0]["data"])["status"] == "queued" and json.loads(events[1]["data"]) == {"id": jid}
