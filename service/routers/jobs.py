"""/v1/jobs: submit, list, read, follow (SSE), cancel, delete, and the result's files."""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import shutil
from contextlib import asynccontextmanager
from datetime import timedelta
from email.utils import parsedate_to_datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, Path as PathParam, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response
from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable
from pydantic import ValidationError
from sqlalchemy import and_, delete, func, or_
from sqlalchemy.exc import IntegrityError
from sse_starlette.sse import EventSourceResponse

from pipeline.config import PipelineConfig  # pydantic only: the service imports no other pipeline module
from service import archives, jobstore, limits, netguard, paging, reconcile, scanfiles
from service.jsondepth import TooDeep, check_depth
from service.auth import Caller, current_caller
from service.db import (FINAL_STATES, QUEUED, RUNNING, SUCCEEDED, Job, by_idempotency_key, insert_row, new_id,
                        session_scope, utcnow)
from service.problems import PROBLEM_JSON, Problem
from service.queue import enqueue_job, enqueue_webhook
from service.result_schema import ResultV1
from service.schemas import Job as JobOut, JobForm, JobList, ProblemDetail, ResultFile, ResultFileList
from service.uploads import parse_job_upload

log = logging.getLogger("ocm.service")
MAX_PAGE = 100
router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

JobId = Annotated[str, PathParam(pattern=r"^[0-9a-f]{32}$", description="Job id (32 hex digits).")]


_PROBLEM_HEADERS = {
    401: {"WWW-Authenticate": {"description": "Bearer (the API key).", "schema": {"type": "string"}}},
    416: {"Content-Range": {"description": "bytes */SIZE", "schema": {"type": "string"}}},
    429: {"Retry-After": {"description": "Seconds.", "schema": {"type": "string"}}},
    503: {"Retry-After": {"description": "Seconds.", "schema": {"type": "string"}}},
}


def _problems(*codes: int) -> dict:
    """Error responses: application/problem+json ProblemDetail (with the headers they carry)."""
    out = {}
    for c in codes:
        out[c] = {"model": ProblemDetail, "content": {PROBLEM_JSON: {}}}
        if c in _PROBLEM_HEADERS:
            out[c]["headers"] = _PROBLEM_HEADERS[c]
    return out


def _form_schema(model=JobForm) -> dict:
    """openapi_extra for a multipart upload route: ``model``'s fields as the form's schema."""
    schema = model.model_json_schema()
    for prop in schema["properties"].values():
        if "anyOf" in prop:  # Optional[...] -> the plain type, optional by not being required
            inner = [p for p in prop.pop("anyOf") if p.get("type") != "null"][0]
            prop.update(inner)
        prop.pop("default", None)
        if prop.get("format") == "binary" or prop.get("contentMediaType"):
            described = {k: prop[k] for k in ("title", "description") if k in prop}
            prop.clear()
            prop.update({"type": "string", "format": "binary", **described})
    schema["additionalProperties"] = False
    schema.pop("title", None)
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": schema}}}}


def _not_found(job_id: str) -> Problem:
    return Problem(404, f"No job {job_id}.", "not_found")


def _load(request: Request, caller: Caller, job_id: str) -> Job:
    job = jobstore.get(request.app.state.settings.db_url, job_id, caller.tenant)
    if job is None:  # another tenant's job is a 404 too: its existence is not confirmed
        raise _not_found(job_id)
    return job


def _made(out, location: str, status_code: int, replayed: bool = False) -> JSONResponse:
    """A new (or, replayed, an Idempotency-Key's earlier) resource: its body and Location."""
    headers = {"Location": location}
    if replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(out.model_dump(mode="json"), status_code=status_code, headers=headers)


def _accepted(job: Job, replayed: bool = False) -> JSONResponse:
    return _made(jobstore.to_out(job), f"/v1/jobs/{job.id}", 202, replayed)


async def _idempotent_prior(settings, model, tenant: str, key: str, digest: str, raced: bool = False):
    """The resource (a Job, a Scene) made earlier with this Idempotency-Key, or None; 422
    idempotency_mismatch when it was made from another payload. ``raced``: our insert lost to a
    concurrent request with the key, so the winner must be there and match."""
    prior = await run_in_threadpool(by_idempotency_key, settings.db_url, model, tenant, key)
    if (prior is None and raced) or (prior is not None and prior.request_hash != digest):
        raise Problem(422, "This Idempotency-Key was used with another payload.", "idempotency_mismatch")
    return prior


class _Staging:
    def __init__(self, path):
        self.path, self.committed = path, False


@asynccontextmanager
async def _staged_upload(storage):
    """A new upload folder (``.path``), removed on the way out unless ``.committed`` (moved into place)."""
    stage = _Staging(await run_in_threadpool(storage.new_upload_dir))
    try:
        yield stage
    finally:
        if not stage.committed:
            await run_in_threadpool(shutil.rmtree, stage.path, True)


async def _callback_url(settings, fields: dict) -> str | None:
    """The callback_url form field: None when blank, 422 bad_callback_url when netguard refuses it."""
    callback = fields.get("callback_url") or None
    if callback:
        try:
            await run_in_threadpool(netguard.check_url, callback, settings.webhook_allow_private)
        except netguard.UnsafeURL as e:
            raise Problem(422, f"callback_url refused: {e}.", "bad_callback_url")
    return callback


def _quota_check(settings, tenant: str):
    """An async check: 429 too_many_jobs while the tenant has max_queued_per_tenant unfinished jobs."""
    async def check_quota():
        if await run_in_threadpool(jobstore.count_unfinished, settings.db_url,
                                   tenant) >= settings.max_queued_per_tenant:
            raise Problem(429, f"{settings.max_queued_per_tenant} unfinished jobs already; retry later.",
                          "too_many_jobs", {"Retry-After": "30"})
    return check_quota


async def _upload_slot(request: Request, run):
    """``await run()`` holding one of the max_concurrent_uploads slots; 503 too_many_uploads when none is free."""
    app, settings = request.app, request.app.state.settings
    if app.state.uploads_in_flight >= settings.max_concurrent_uploads:
        raise Problem(503, f"{settings.max_concurrent_uploads} uploads are streaming already; retry shortly.",
                      "too_many_uploads", {"Retry-After": "5", "Connection": "close"})
    app.state.uploads_in_flight += 1
    try:
        return await run()
    finally:
        app.state.uploads_in_flight -= 1


@router.post("", status_code=202, response_model=JobOut, summary="Submit a job",
             openapi_extra=_form_schema(),
             responses={202: {"description": "Accepted; Location: /v1/jobs/{id}",
                              "headers": {"Location": {"schema": {"type": "string"}},
                                          "Idempotent-Replayed": {"description": "true when an Idempotency-Key "
                                                                  "replay returned the earlier job.",
                                                                  "schema": {"type": "string"}}},
                              "links": {op: {"operationId": op, "parameters": {"job_id": "$response.body#/id"}}
                                        for op in ("get_job", "job_events", "cancel_job", "delete_job", "get_result",
                                                   "list_files", "get_archive")}},
                        **_problems(400, 401, 408, 413, 415, 422, 429, 503)})
async def submit_job(request: Request, caller: Annotated[Caller, Depends(current_caller)],
                 idempotency_key: Annotated[str | None, Header(max_length=200, description=(
                     "Same key + same payload returns the same job; same key + other payload: 422."))] = None):
    check_quota = _quota_check(request.app.state.settings, caller.tenant)
    if not idempotency_key:  # refuse before the upload (a replay is answered whatever the quota)
        await check_quota()
    return await _upload_slot(request, lambda: _submit(request, caller, idempotency_key, check_quota))


async def _submit(request: Request, caller: Caller, idempotency_key: str | None, check_quota):
    app = request.app
    settings, storage = app.state.settings, app.state.storage
    async with _staged_upload(storage) as stage:
        staging = stage.path
        parsed = await parse_job_upload(request, staging, settings.max_upload_bytes, settings.body_timeout_s,
                                        settings.body_min_rate)
        for req in ("reference", "rescan"):
            if req not in parsed.files:
                raise Problem(422, f"The file {req!r} is required.", "missing_field", field=req)
        config = _parse_config(parsed.fields.get("config", ""))
        callback = await _callback_url(settings, parsed.fields)
        label = parsed.fields.get("label") or None

        if idempotency_key:
            prior = await _idempotent_prior(settings, Job, caller.tenant, idempotency_key, parsed.digest)
            if prior is not None:
                await _resend_if_lost(settings, prior)
                return _accepted(prior, replayed=True)

        if idempotency_key:
            await check_quota()
        inputs = {k: {"file": f"{k}.{v['kind']}", "kind": v["kind"], "size": v["size"], "sha256": v["sha256"]}
                  for k, v in parsed.files.items()}
        for k, v in parsed.files.items():   # an RGB-D frame folder as a zip: checked and unpacked now
            if v["kind"] in ("e57", "las", "laz"):   # their headers: a broken file is answered now
                await run_in_threadpool(scanfiles.check_scan_file, v["path"], v["kind"], k)
            if v["kind"] == "zip":
                unpacked = await run_in_threadpool(archives.unpack_rgbd_zip, v["path"], staging / k, k)
                await run_in_threadpool(v["path"].unlink)
                inputs[k].update(file=k, kind="rgbd", archive="zip", **unpacked)
        job_id = new_id()
        await run_in_threadpool(storage.commit_upload, staging, job_id)
        stage.committed = True
        job = Job(id=job_id, tenant=caller.tenant, status=QUEUED, label=label, config=config, inputs=inputs,
                  callback_url=callback, idempotency_key=idempotency_key, request_hash=parsed.digest)
        try:
            await run_in_threadpool(insert_row, settings.db_url, job)
        except IntegrityError:  # a concurrent request with the same Idempotency-Key won
            await run_in_threadpool(storage.remove_job, job_id)
            prior = await _idempotent_prior(settings, Job, caller.tenant, idempotency_key, parsed.digest, raced=True)
            return _accepted(prior, replayed=True)
        try:  # bounded: a hung broker (SIGSTOP, a dead link) is answered 503 in time, not after minutes
            await asyncio.wait_for(run_in_threadpool(enqueue_job, settings.broker_url, settings.queue, job_id,
                                                     settings.broker_timeout_s), settings.broker_timeout_s)
        except (Exception, asyncio.TimeoutError) as e:
            log.error("broker unavailable, job withdrawn: %s", type(e).__name__ if isinstance(e, asyncio.TimeoutError)
                      else e, extra={"job_id": job_id})
            await run_in_threadpool(_withdraw, settings.db_url, storage, job_id)
            raise Problem(503, "The job queue is unavailable; nothing was queued, retry later.",
                          "broker_unavailable", {"Retry-After": "10"})
        app.state.metrics.submitted.inc()
        app.state.metrics.upload_bytes.inc(sum(v["size"] for v in parsed.files.values()))
        log.info("job queued", extra={"job_id": job_id, "tenant": caller.tenant})
        return _accepted(job)


def _json_object(text: str, field: str) -> dict | None:
    """A form field holding a JSON object (nested 32 deep at most): None when blank, else 422 bad_<field>."""
    if not text.strip():
        return None
    code = f"bad_{field}"
    try:
        check_depth(text, 32)
        value = json.loads(text)
    except TooDeep as e:
        raise Problem(422, f"{field}: {e}.", code)
    except (json.JSONDecodeError, RecursionError) as e:
        raise Problem(422, f"{field} is not JSON: {str(e)[:200]}", code)
    if not isinstance(value, dict):
        raise Problem(422, f"{field} must be a JSON object.", code)
    return value


def _parse_config(text: str) -> dict | None:
    """The config field: a JSON object the pipeline's model accepts, within the service's bounds; else 422."""
    config = _json_object(text, "config")
    if config is None:
        return None
    try:
        model = PipelineConfig.model_validate(config)
    except ValidationError as e:
        raise Problem(422, "config does not validate: " + "; ".join(
            f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())[:2000], "bad_config",
            errors=[{"loc": list(map(str, err["loc"])), "msg": err["msg"]} for err in e.errors()[:50]])
    bad = limits.violations(model, config)
    if bad:
        raise Problem(422, "config is out of this service's bounds: " + "; ".join(
            f"{'.'.join(b['loc'])}: {b['msg']}" for b in bad), "bad_config", errors=bad)
    return config


async def _resend_if_lost(settings, job: Job) -> None:
    """A replayed queued job that the broker lost (Redis restarted empty, the API killed before the
    enqueue) is sent again now instead of waiting for the reconciler; bounded in time, never fatal."""
    if job.status != QUEUED:
        return
    try:
        await asyncio.wait_for(run_in_threadpool(reconcile.resend_if_lost, settings, job),
                               settings.broker_timeout_s + 1)
    except Exception as e:  # the reconciler will see to it
        log.warning("replay: could not check the broker: %s", type(e).__name__, extra={"job_id": job.id})


def _withdraw(db_url: str, storage, job_id: str) -> None:
    with session_scope(db_url) as s:
        s.execute(delete(Job).where(Job.id == job_id))
    storage.remove_job(job_id)


@router.get("", response_model=JobList, summary="The caller's jobs, newest first", responses=_problems(400, 401, 422))
def list_jobs(request: Request, caller: Annotated[Caller, Depends(current_caller)],
              status: Annotated[Literal["queued", "running", "succeeded", "failed", "cancelled"] | None, Query(
                  description="Only jobs in this state.")] = None,
              label: Annotated[str | None, Query(max_length=500, description="Only jobs with this label "
                                                 "(exact match).")] = None,
              limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"Jobs per page, 1 to {MAX_PAGE} "
                                          "(default 20).")] = 20,
              cursor: Annotated[str | None, Query(max_length=60, pattern=paging.CURSOR_PATTERN, description=(
                  "The next_cursor of the previous page (keyset pagination: stable under inserts)."))] = None,
              ) -> JobList:
    rows, nxt = jobstore.list_jobs(request.app.state.settings.db_url, caller.tenant, status, label, limit,
                                   paging.parse_cursor(cursor))
    return JobList(items=[jobstore.to_out(r) for r in rows], next_cursor=nxt)


@router.get("/{job_id}", response_model=JobOut, summary="A job", responses=_problems(401, 404, 422))
def get_job(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]) -> JobOut:
    return jobstore.to_out(_load(request, caller, job_id))


def _sse_event(name: str, data_schema: dict, description: str, with_id: bool) -> dict:
    props = {"event": {"const": name}, "data": {"type": "string", "contentMediaType": "application/json",
                                                 "contentSchema": data_schema}}
    if with_id:
        props["id"] = {"type": "string", "description": "1, 2, 3, ... in the order sent."}
    return {"type": "object", "title": f"{name} event", "description": description, "required": ["event", "data"],
            "properties": props}


_SSE_ITEM = {"oneOf": [
    _sse_event("job", {"$ref": "#/components/schemas/Job"}, "The job (as GET /v1/jobs/{id} answers): first its "
               "state when the stream opens, then after every change (status, progress, attempts, ...). The stream "
               "ends after the event of a final state (succeeded, failed, cancelled).", True),
    _sse_event("deleted", {"type": "object", "required": ["id"], "properties": {"id": {"type": "string"}}},
               "The job was deleted meanwhile (DELETE /v1/jobs/{id}); the stream ends.", False),
]}
_SSE_DESCRIPTION = ("A Server-Sent Events stream (text/event-stream, UTF-8), one event per change: `event: job` "
                    "with `id: N` and `data:` the job as JSON, or a last `event: deleted` with `data: {\"id\": ...}`. "
                    "Comment lines (`: ping`) keep the connection alive every 15 s. Each event is described by "
                    "`itemSchema` (OpenAPI 3.2's way; an event's `data` is JSON per its `contentSchema`).")


@router.get("/{job_id}/events", summary="Follow a job: Server-Sent Events until it ends",
            description=_SSE_DESCRIPTION, response_class=Response,
            responses={200: {"description": "The event stream; it ends after a final state, or `deleted`.",
                             "content": {"text/event-stream": {"itemSchema": _SSE_ITEM}}},
                       **_problems(401, 404, 422)})
async def job_events(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]):
    settings = request.app.state.settings
    await run_in_threadpool(_load, request, caller, job_id)

    async def stream():
        last = None
        n = 0
        while True:
            job = await run_in_threadpool(jobstore.get, settings.db_url, job_id, caller.tenant)
            if job is None:
                yield {"event": "deleted", "data": json.dumps({"id": job_id})}
                return
            data = jobstore.to_out(job).model_dump_json()
            if data != last:
                n += 1
                last = data
                yield {"event": "job", "id": str(n), "data": data}
            if job.status in FINAL_STATES:
                return
            await asyncio.sleep(settings.sse_poll_s)

    return EventSourceResponse(stream(), ping=15, send_timeout=30)


@router.post("/{job_id}/cancel", status_code=202, response_model=JobOut, summary="Cooperative cancel",
             responses=_problems(401, 404, 409, 422))
def cancel_job(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]):
    settings = request.app.state.settings
    db_url = settings.db_url
    job = _load(request, caller, job_id)
    if job.status in FINAL_STATES:
        raise Problem(409, f"The job is already {job.status}.", "job_final")
    # a running job whose worker is gone (no heartbeat) is cancelled at once: nobody would see the flag
    if jobstore.cancel_orphan(db_url, job_id, settings.heartbeat_timeout_s):
        if job.callback_url:  # no worker will end it, so none would send its webhook
            try:
                enqueue_webhook(settings.broker_url, settings.queue, job_id, "cancelled", settings.broker_timeout_s)
            except Exception as e:
                log.warning("could not queue the cancelled job's webhook: %s", type(e).__name__,
                            extra={"job_id": job_id})
    elif jobstore.request_cancel(db_url, job_id) is None:
        job = jobstore.get(db_url, job_id)
        raise Problem(409, f"The job is already {job.status if job else 'gone'}.", "job_final")
    return JSONResponse(jobstore.to_out(jobstore.get(db_url, job_id)).model_dump(mode="json"), status_code=202)


@router.delete("/{job_id}", status_code=204, summary="Remove the job and its files (409 while it runs)",
               response_class=Response, responses=_problems(401, 404, 409, 422))
def delete_job(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]):
    settings, storage = request.app.state.settings, request.app.state.storage
    _load(request, caller, job_id)
    cutoff = utcnow() - timedelta(seconds=settings.heartbeat_timeout_s)
    orphaned = and_(Job.status == RUNNING, func.coalesce(Job.heartbeat_at, Job.attempt_started_at) < cutoff)
    with session_scope(settings.db_url) as s:  # running: only when its worker is gone (no heartbeat)
        n = s.execute(delete(Job).where(Job.id == job_id, Job.tenant == caller.tenant,
                                        or_(Job.status != RUNNING, orphaned))).rowcount
    if n != 1:
        if jobstore.get(settings.db_url, job_id, caller.tenant) is None:
            raise _not_found(job_id)
        raise Problem(409, "The job is running; cancel it first.", "job_running")
    storage.remove_job(job_id)
    return Response(status_code=204)


def _succeeded(request: Request, caller: Caller, job_id: str) -> Job:
    job = _load(request, caller, job_id)
    if job.status != SUCCEEDED:
        raise Problem(409, f"The job is {job.status}; results exist once it has succeeded.", "not_succeeded",
                      job_status=job.status)
    if job.files_expired:
        raise Problem(404, "The job's files were removed by the retention policy.", "files_expired")
    return job


def _etag_matches(header: str, etag: str) -> bool:
    """If-None-Match: '*' or a list of entity tags, compared weakly (RFC 9110 13.1.2)."""
    if header.strip() == "*":
        return True
    strong = etag[2:] if etag.startswith("W/") else etag
    for tag in header.split(","):
        tag = tag.strip()
        if tag.startswith("W/"):
            tag = tag[2:]
        if tag == strong:
            return True
    return False


def _file(request: Request, path, media_type: str, filename: str | None = None) -> Response:
    try:
        st = os.stat(path)
    except OSError:
        raise Problem(404, "The file is gone.", "not_found")
    resp = FileResponse(path, media_type=media_type, stat_result=st, filename=filename)
    etag = resp.headers["etag"]
    inm = request.headers.get("if-none-match")
    if inm is not None:
        if _etag_matches(inm, etag):
            return Response(status_code=304, headers={"etag": etag, "last-modified": resp.headers["last-modified"]})
    else:
        ims = request.headers.get("if-modified-since")
        if ims:
            try:
                since = parsedate_to_datetime(ims)
            except (TypeError, ValueError, IndexError):
                since = None
            if since is not None and since.tzinfo is not None and int(st.st_mtime) <= since.timestamp():
                return Response(status_code=304, headers={"etag": etag, "last-modified": resp.headers["last-modified"]})
    rng = request.headers.get("range")
    if rng is not None:  # Starlette answers these two in text/plain: check first, answer problem+json
        if_range = request.headers.get("if-range")
        if if_range is None or resp._should_use_range(if_range):
            try:
                FileResponse._parse_range_header(rng, st.st_size)
            except MalformedRangeHeader as e:
                raise Problem(400, f"Malformed Range header: {e.content}", "bad_range")
            except RangeNotSatisfiable:
                raise Problem(416, f"The range is outside the file ({st.st_size} bytes).", "range_not_satisfiable",
                              {"Content-Range": f"bytes */{st.st_size}"})
    return resp


_BINARY = {"schema": {"type": "string", "format": "binary"}}
_H = lambda d: {"description": d, "schema": {"type": "string"}}  # noqa: E731
_CACHE_HEADERS = {"ETag": _H("Weak entity tag (size and mtime); send it back as If-None-Match."),
                  "Last-Modified": _H("HTTP date; If-Modified-Since works too."),
                  "Accept-Ranges": _H("bytes: Range requests are answered 206.")}
_RANGE_DOC = ("Conditional and partial requests: `If-None-Match` (weak comparison, `*`) or `If-Modified-Since` "
              "answer 304; `Range: bytes=...` answers 206 (one range: that part with the file's content type; "
              "several: multipart/byteranges), 416 for a range outside the file, 400 for a malformed one.")


def _file_responses(types: dict, partial_types: dict) -> dict:
    """200 with ``types``, 206 with ``partial_types`` (+ multipart/byteranges), 304, and the problems."""
    return {200: {"description": "The file.", "content": types, "headers": _CACHE_HEADERS},
            206: {"description": "Part of the file (Range).", "content": {**partial_types, "multipart/byteranges": {}},
                  "headers": {"Content-Range": _H("bytes START-END/SIZE (one range).")}},
            304: {"description": "Not modified (If-None-Match / If-Modified-Since).",
                  "headers": {"ETag": _CACHE_HEADERS["ETag"], "Last-Modified": _CACHE_HEADERS["Last-Modified"]}},
            **_problems(400, 401, 404, 409, 416, 422)}


# a result file is served as application/json (.json: any JSON) or application/octet-stream (the rest):
# octet-stream first, so a generated client reads every file as bytes
_FILE_TYPES = {"application/octet-stream": _BINARY, "application/json": {}}
_FILE_RESPONSES = _file_responses(_FILE_TYPES, {"application/octet-stream": _BINARY, "application/json": {}})


def _media_type(path) -> str:
    return "application/json" if str(path).endswith(".json") else "application/octet-stream"


@router.get("/{job_id}/result", summary="The pipeline's result.json (409 until succeeded)",
            description="The result folder's result.json (schema below), served as the file itself. " + _RANGE_DOC,
            response_class=Response,
            responses=_file_responses({"application/json": {"schema": {"$ref": "#/components/schemas/Result"}}},
                                      {"application/json": {}}))
def get_result(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]):
    _succeeded(request, caller, job_id)
    path = request.app.state.storage.resolve_result_file(job_id, "result.json")
    if path is None:
        raise Problem(404, "result.json is missing.", "not_found")
    return _file(request, path, "application/json")


_sha_cache: dict[tuple, str] = {}


def _sha256(path, st) -> str:
    """SHA-256 of a result file, remembered per (path, inode, size, mtime): result files never change in place."""
    key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
    digest = _sha_cache.get(key)
    if digest is None:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        digest = h.hexdigest()
        if len(_sha_cache) > 4096:
            _sha_cache.clear()
        _sha_cache[key] = digest
    return digest


@router.get("/{job_id}/files", response_model=ResultFileList, summary="The result folder's files",
            description="Every regular file of the result folder (symbolic links neither followed nor listed), "
                        "sorted by path, with size, content type, SHA-256 and where to GET it.",
            responses=_problems(401, 404, 409, 422))
def list_files(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]) -> ResultFileList:
    _succeeded(request, caller, job_id)
    items = []
    for p, rel in request.app.state.storage.result_files(job_id):
        try:
            st = os.stat(p)
            digest = _sha256(p, st)
        except OSError:  # removed meanwhile
            continue
        items.append(ResultFile(path=rel, size=st.st_size, content_type=_media_type(rel), sha256=digest,
                                href=f"/v1/jobs/{job_id}/files/{rel}"))
    return ResultFileList(items=items)


@router.get("/{job_id}/files/{path:path}", summary="A file of the result folder",
            description="A regular file of the result folder (GET .../files lists them): result.json as "
                        "application/json, the rest (PLY point files) as application/octet-stream; never through a "
                        "symbolic link. " + _RANGE_DOC,
            response_class=Response, responses=_FILE_RESPONSES)
def get_file(request: Request, job_id: JobId,
             path: Annotated[str, PathParam(description="Relative to the result folder, e.g. objects/0_rescan.ply.")],
             caller: Annotated[Caller, Depends(current_caller)]):
    _succeeded(request, caller, job_id)
    p = request.app.state.storage.resolve_result_file(job_id, path)
    if p is None:
        raise Problem(404, f"No file {path!r} in the result.", "not_found")
    return _file(request, p, _media_type(p))


def _archive_type(request: Request) -> str:
    """application/zip, or application/octet-stream for a client that accepts that and not zip."""
    accept = request.headers.get("accept", "").lower()
    if "application/octet-stream" in accept and not any(t in accept for t in ("application/zip", "*/*",
                                                                              "application/*")):
        return "application/octet-stream"
    return "application/zip"


_ARCHIVE_TYPES = {"application/zip": _BINARY, "application/octet-stream": _BINARY}


@router.get("/{job_id}/archive", summary="The result folder as a zip",
            description="The result folder's regular files as one zip (made once, kept; links neither followed nor "
                        "stored), as application/zip (or application/octet-stream when the request's Accept asks "
                        "for that and not for zip). " + _RANGE_DOC,
            response_class=Response, responses=_file_responses(_ARCHIVE_TYPES, _ARCHIVE_TYPES))
def get_archive(request: Request, job_id: JobId, caller: Annotated[Caller, Depends(current_caller)]):
    _succeeded(request, caller, job_id)
    path = request.app.state.storage.archive(job_id)
    return _file(request, path, _archive_type(request), filename=f"ocm-{job_id}.zip")
