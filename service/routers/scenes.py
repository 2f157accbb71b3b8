"""/v1/scenes: one reference scan per room or site, its revisits (jobs), history, tracked objects.

A revisit is a job (``/v1/jobs/{id}``: its resource, events, cancel, result, webhooks) linked to
its scene; it runs against the baseline fixed at submit (the reference then, or the last
succeeded revisit's aligned rescan), and reuses the reference's own work (pipeline/reference.py).
The store and the file layout: service/scenestore.py.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import shutil
from typing import Annotated

from fastapi import APIRouter, Body, Depends, Header, Path as PathParam, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import IntegrityError

from service import jobstore, paging, scenestore
from service.auth import Caller, current_caller
from service.db import QUEUED, SUCCEEDED, Job, Scene, insert_row, new_id
from service.problems import Problem
from service.queue import enqueue_job
from service.routers.jobs import (_accepted, _callback_url, _form_schema, _idempotent_prior, _json_object, _made,
                                  _parse_config, _problems, _quota_check, _resend_if_lost, _staged_upload,
                                  _upload_slot, _withdraw)
from service.scene_schemas import (HistoryEntry, PromoteRequest, RevisitForm, Scene as SceneOut, SceneForm,
                                   SceneHistory, SceneList, TrackedObject, TrackedObjectList)
from service.schemas import Job as JobOut
from service.uploads import FILE_FIELDS, parse_job_upload

log = logging.getLogger("ocm.service")
router = APIRouter(prefix="/v1/scenes", tags=["scenes"])

SceneId = Annotated[str, PathParam(pattern=r"^[0-9a-f]{32}$", description="Scene id (32 hex digits).")]


def _geometry(name: str) -> tuple[str, ...]:
    return tuple(k for k in FILE_FIELDS[name] if k != "zip")   # RGB-D frame archives: pair jobs only


SCENE_FILES = {"reference": _geometry("reference"), "poses": ("json",)}
SCENE_TEXT = {"label": 500, "metadata": 64 << 10, "config": 1 << 20}
REVISIT_FILES = {"rescan": _geometry("rescan"), "poses": ("json",),
                 "rescan_to_reference": FILE_FIELDS["rescan_to_reference"]}
REVISIT_TEXT = {"compare_to": 16, "config": 1 << 20, "callback_url": 2000, "label": 500}
COMPARE_TO = ("reference", "previous")


def to_out(scene: Scene) -> SceneOut:
    ref = scene.reference or {}
    return SceneOut(
        id=scene.id, label=scene.label, metadata=scene.meta, created_at=scene.created_at,
        updated_at=scene.updated_at,
        reference={"visit": ref.get("visit", 0), "revisit_id": ref.get("revisit_id"), "kind": ref.get("kind", ""),
                   "size": ref.get("size", 0), "sha256": ref.get("sha256", ""), "has_poses": bool(ref.get("poses")),
                   "since": ref.get("since")},
        references=scene.references or [], revisits=scene.visits or 0, links=scenestore.links(scene.id))


def _load(request: Request, caller: Caller, scene_id: str) -> Scene:
    scene = scenestore.get(request.app.state.settings.db_url, scene_id, caller.tenant)
    if scene is None:  # another tenant's scene is a 404 too
        raise Problem(404, f"No scene {scene_id}.", "not_found")
    return scene


def _parse_metadata(text: str) -> dict | None:
    return _json_object(text, "metadata")


def _created(scene: Scene, replayed: bool = False) -> JSONResponse:
    return _made(to_out(scene), f"/v1/scenes/{scene.id}", 201, replayed)


_IDEMPOTENCY = Header(max_length=200, description="Same key + same payload returns the same resource; same key + "
                      "other payload: 422.")


@router.post("", status_code=201, response_model=SceneOut, summary="Create a scene from its reference scan",
             openapi_extra=_form_schema(SceneForm),
             responses={201: {"description": "Created; Location: /v1/scenes/{id}",
                              "headers": {"Location": {"schema": {"type": "string"}}}},
                        **_problems(400, 401, 408, 413, 415, 422, 503)})
async def create_scene(request: Request, caller: Annotated[Caller, Depends(current_caller)],
                       idempotency_key: Annotated[str | None, _IDEMPOTENCY] = None):
    return await _upload_slot(request, lambda: _create(request, caller, idempotency_key))


async def _create(request: Request, caller: Caller, idempotency_key: str | None):
    settings, storage = request.app.state.settings, request.app.state.storage
    async with _staged_upload(storage) as stage:
        staging = stage.path
        parsed = await parse_job_upload(request, staging, settings.max_upload_bytes, settings.body_timeout_s,
                                        settings.body_min_rate, SCENE_FILES, SCENE_TEXT)
        if "reference" not in parsed.files:
            raise Problem(422, "The file 'reference' is required.", "missing_field", field="reference")
        config = _parse_config(parsed.fields.get("config", ""))
        meta = _parse_metadata(parsed.fields.get("metadata", ""))
        if idempotency_key:
            prior = await _idempotent_prior(settings, Scene, caller.tenant, idempotency_key, parsed.digest)
            if prior is not None:
                return _created(prior, replayed=True)
        scene_id = new_id()
        f = parsed.files["reference"]
        dest = scenestore.scene_dir(storage, scene_id) / "reference" / "v0"
        ref = {"file": f"scenes/{scene_id}/reference/v0/reference.{f['kind']}", "kind": f["kind"], "size": f["size"],
               "sha256": f["sha256"], "visit": 0, "revisit_id": None,
               "poses": f"scenes/{scene_id}/reference/v0/poses.json" if "poses" in parsed.files else None}

        def commit():
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(staging), str(dest))
        await run_in_threadpool(commit)
        stage.committed = True
        scene = Scene(id=scene_id, tenant=caller.tenant, label=parsed.fields.get("label") or None, meta=meta,
                      config=config, reference=ref, reference_version=0, references=[{"visit": 0}], visits=0,
                      idempotency_key=idempotency_key, request_hash=parsed.digest)
        try:
            await run_in_threadpool(insert_row, settings.db_url, scene)
        except IntegrityError:  # a concurrent request with the same Idempotency-Key won
            await run_in_threadpool(shutil.rmtree, scenestore.scene_dir(storage, scene_id), True)
            prior = await _idempotent_prior(settings, Scene, caller.tenant, idempotency_key, parsed.digest,
                                            raced=True)
            return _created(prior, replayed=True)
        log.info("scene created", extra={"scene_id": scene_id, "tenant": caller.tenant})
        return _created(scenestore.get(settings.db_url, scene_id))


@router.get("", response_model=SceneList, summary="The caller's scenes, newest first",
            responses=_problems(400, 401, 422))
def list_scenes(request: Request, caller: Annotated[Caller, Depends(current_caller)],
                label: Annotated[str | None, Query(max_length=500, description="Exactly this label.")] = None,
                label_prefix: Annotated[str | None, Query(max_length=500, description="Labels starting with this, "
                                                          "e.g. site-a/.")] = None,
                limit: Annotated[int, Query(ge=1, le=100)] = 20,
                cursor: Annotated[str | None, Query(pattern=paging.CURSOR_PATTERN, description=(
                    "next_cursor of the page before."))] = None) -> SceneList:
    rows, nxt = scenestore.list_scenes(request.app.state.settings.db_url, caller.tenant, label, label_prefix, limit,
                                       paging.parse_cursor(cursor))
    return SceneList(items=[to_out(r) for r in rows], next_cursor=nxt)


@router.get("/{scene_id}", response_model=SceneOut, summary="A scene", responses=_problems(401, 404, 422))
def get_scene(request: Request, scene_id: SceneId, caller: Annotated[Caller, Depends(current_caller)]) -> SceneOut:
    return to_out(_load(request, caller, scene_id))


@router.delete("/{scene_id}", status_code=204, response_class=Response,
               summary="Remove the scene, its revisits and their files (409 while a revisit is queued or running)",
               responses=_problems(401, 404, 409, 422))
def delete_scene(request: Request, scene_id: SceneId, caller: Annotated[Caller, Depends(current_caller)]):
    settings, storage = request.app.state.settings, request.app.state.storage
    _load(request, caller, scene_id)
    if scenestore.count_unfinished(settings.db_url, scene_id):
        raise Problem(409, "A revisit of this scene is queued or running; cancel it first.", "scene_busy")
    scenestore.delete(settings.db_url, storage, scene_id, caller.tenant)
    return Response(status_code=204)


@router.post("/{scene_id}/revisits", status_code=202, response_model=JobOut,
             summary="Submit a revisit: the rescan against the scene's reference (or the previous visit)",
             openapi_extra=_form_schema(RevisitForm),
             responses={202: {"description": "Accepted: a job; Location: /v1/jobs/{id}",
                              "headers": {"Location": {"schema": {"type": "string"}}}},
                        **_problems(400, 401, 404, 408, 409, 413, 415, 422, 429, 503)})
async def submit_revisit(request: Request, scene_id: SceneId, caller: Annotated[Caller, Depends(current_caller)],
                         idempotency_key: Annotated[str | None, _IDEMPOTENCY] = None):
    scene = await run_in_threadpool(_load, request, caller, scene_id)
    check_quota = _quota_check(request.app.state.settings, caller.tenant)
    if not idempotency_key:
        await check_quota()
    return await _upload_slot(request, lambda: _revisit(request, caller, scene, idempotency_key, check_quota))


async def _revisit(request: Request, caller: Caller, scene: Scene, idempotency_key: str | None, check_quota):
    app = request.app
    settings, storage = app.state.settings, app.state.storage
    async with _staged_upload(storage) as stage:
        staging = stage.path
        parsed = await parse_job_upload(request, staging, settings.max_upload_bytes, settings.body_timeout_s,
                                        settings.body_min_rate, REVISIT_FILES, REVISIT_TEXT)
        if "rescan" not in parsed.files:
            raise Problem(422, "The file 'rescan' is required.", "missing_field", field="rescan")
        compare_to = parsed.fields.get("compare_to") or "reference"
        if compare_to not in COMPARE_TO:
            raise Problem(422, f"compare_to must be one of {', '.join(COMPARE_TO)}.", "bad_compare_to",
                          field="compare_to")
        config = _parse_config(parsed.fields.get("config", ""))
        if config is None:
            config = scene.config
        callback = await _callback_url(settings, parsed.fields)
        digest = hashlib.sha256(f"{parsed.digest}:scene:{scene.id}".encode()).hexdigest()
        if idempotency_key:
            prior = await _idempotent_prior(settings, Job, caller.tenant, idempotency_key, digest)
            if prior is not None:
                await _resend_if_lost(settings, prior)
                return _accepted(prior, replayed=True)
            await check_quota()
        scene = await run_in_threadpool(scenestore.get, settings.db_url, scene.id)   # the reference now
        if scene is None:
            raise Problem(404, "The scene was deleted meanwhile.", "not_found")
        ref = scene.reference
        if compare_to == "previous":
            prev = await run_in_threadpool(scenestore.last_succeeded, settings.db_url, scene.id)
            if prev is None:
                raise Problem(409, "compare_to=previous needs a succeeded revisit of this scene; there is none yet.",
                              "no_previous_visit")
            baseline = {"visit": prev.scene_visit, "file": f"jobs/{prev.id}/aligned_rescan.ply",
                        "revisit_id": prev.id, "poses": ref.get("poses")}
        else:
            baseline = {"visit": ref.get("visit", 0), "file": ref["file"], "sha256": ref["sha256"],
                        "revisit_id": ref.get("revisit_id"), "poses": ref.get("poses"),
                        "reference_version": scene.reference_version}
        inputs = {k: {"file": f"{k}.{v['kind']}", "kind": v["kind"], "size": v["size"], "sha256": v["sha256"]}
                  for k, v in parsed.files.items()}
        job_id = new_id()
        await run_in_threadpool(storage.commit_upload, staging, job_id)
        stage.committed = True
        job = Job(id=job_id, tenant=caller.tenant, status=QUEUED, label=parsed.fields.get("label") or scene.label,
                  config=config, inputs=inputs, callback_url=callback, idempotency_key=idempotency_key,
                  request_hash=digest, scene_id=scene.id, compare_to=compare_to, baseline=baseline)
        try:
            await run_in_threadpool(scenestore.insert_revisit, settings.db_url, job)
        except IntegrityError:  # a concurrent request with the same Idempotency-Key won
            await run_in_threadpool(storage.remove_job, job_id)
            prior = await _idempotent_prior(settings, Job, caller.tenant, idempotency_key, digest, raced=True)
            return _accepted(prior, replayed=True)
        try:
            await asyncio.wait_for(run_in_threadpool(enqueue_job, settings.broker_url, settings.queue, job_id,
                                                     settings.broker_timeout_s), settings.broker_timeout_s)
        except (Exception, asyncio.TimeoutError) as e:
            log.error("broker unavailable, revisit withdrawn: %s", type(e).__name__, extra={"job_id": job_id})
            await run_in_threadpool(_withdraw, settings.db_url, storage, job_id)
            raise Problem(503, "The job queue is unavailable; nothing was queued, retry later.",
                          "broker_unavailable", {"Retry-After": "10"})
        app.state.metrics.submitted.inc()
        app.state.metrics.upload_bytes.inc(sum(v["size"] for v in parsed.files.values()))
        log.info("revisit queued", extra={"job_id": job_id, "scene_id": scene.id, "tenant": caller.tenant})
        return _accepted(jobstore.get(settings.db_url, job_id))


@router.get("/{scene_id}/history", response_model=SceneHistory, summary="Every revisit in order, with its summary",
            responses=_problems(401, 404, 422))
def get_scene_history(request: Request, scene_id: SceneId,
                      caller: Annotated[Caller, Depends(current_caller)]) -> SceneHistory:
    scene = _load(request, caller, scene_id)
    items = [HistoryEntry(visit=j.scene_visit, compare_to=j.compare_to or "reference",
                          baseline_visit=(j.baseline or {}).get("visit", 0), status=j.status, summary=j.summary,
                          job=jobstore.to_out(j))
             for j in scenestore.revisits(request.app.state.settings.db_url, scene.id)]
    out = to_out(scene)
    return SceneHistory(scene_id=scene.id, reference=out.reference, references=out.references, items=items)


@router.post("/{scene_id}/reference", response_model=SceneOut,
             summary="Promote a succeeded revisit to be the scene's reference (the history is kept)",
             responses=_problems(400, 401, 404, 409, 422))
def promote_revisit(request: Request, scene_id: SceneId, caller: Annotated[Caller, Depends(current_caller)],
                    body: Annotated[PromoteRequest, Body()]) -> SceneOut:
    settings, storage = request.app.state.settings, request.app.state.storage
    scene = _load(request, caller, scene_id)
    job = jobstore.get(settings.db_url, body.revisit_id, caller.tenant)
    if job is None or job.scene_id != scene.id:
        raise Problem(404, f"No revisit {body.revisit_id} of this scene.", "not_found")
    if job.status != SUCCEEDED:
        raise Problem(409, f"The revisit is {job.status}; only a succeeded one can become the reference.",
                      "not_succeeded", job_status=job.status)
    if job.files_expired or not scenestore.aligned_rescan(storage, job.id).is_file():
        raise Problem(409, "The revisit's files were removed by the retention policy.", "files_expired")
    if (scene.reference or {}).get("revisit_id") == job.id:
        return to_out(scene)
    return to_out(scenestore.promote(settings.db_url, storage, scene, job))


@router.get("/{scene_id}/objects", response_model=TrackedObjectList,
            summary="The scene's tracked objects: each one's states over the visits",
            responses=_problems(401, 404, 422))
def list_scene_objects(request: Request, scene_id: SceneId, caller: Annotated[Caller, Depends(current_caller)],
                       min_moves: Annotated[int, Query(ge=0, le=1000000, description="Only objects that moved at "
                                                       "least this many times.")] = 0) -> TrackedObjectList:
    _load(request, caller, scene_id)
    data = scenestore.read_tracks(request.app.state.storage, scene_id)
    items = [o for o in data.get("objects", []) if o["moves"] >= min_moves]
    return TrackedObjectList(visits=data.get("visits", []), items=items)


@router.get("/{scene_id}/objects/{object_id}", response_model=TrackedObject,
            summary="One tracked object: where it stood at each visit, with the transforms chained",
            responses=_problems(401, 404, 422))
def get_scene_object(request: Request, scene_id: SceneId,
                     object_id: Annotated[int, PathParam(ge=0, le=1000000000)],
                     caller: Annotated[Caller, Depends(current_caller)]) -> TrackedObject:
    _load(request, caller, scene_id)
    data = scenestore.read_tracks(request.app.state.storage, scene_id)
    for o in data.get("objects", []):
        if o["id"] == object_id:
            return TrackedObject(**o)
    raise Problem(404, f"No tracked object {object_id} in this scene.", "not_found")
