"""Scenes on the database and under ``OCM_DATA_DIR/scenes/<id>/``: shared by the API and the workers.

A scene keeps one reference scan; a revisit is a job (``jobs`` row with ``scene_id``,
``scene_visit``, ``compare_to`` and ``baseline``) that runs its rescan against the baseline
fixed when it was submitted: the scene's reference then, or the last succeeded revisit's
aligned rescan (``compare_to=previous``). Layout::

    scenes/<id>/reference/v<k>/reference.<ext>   every reference the scene has had (v0: uploaded;
                                                 v<k>: revisit k promoted: its aligned rescan)
    scenes/<id>/reference/v<k>/poses.json        the uploaded reference's poses (v0 only)
    scenes/<id>/cache/                           the reference's own products (pipeline/reference.py)
    scenes/<id>/tracks.json                      the tracked objects (pipeline/tracking.py), by the workers
    jobs/<revisit id>/aligned_rescan.ply         a revisit's rescan in the scene's frame
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import uuid
from datetime import datetime
from pathlib import Path

from sqlalchemy import func, select, update

from service import paging
from service.db import QUEUED, RUNNING, SUCCEEDED, Job, Scene, get_row, session_scope, utcnow
from service.storage import Storage, atomic_write_json


def scene_dir(storage: Storage, scene_id: str) -> Path:
    return storage.root / "scenes" / scene_id


def cache_dir(storage: Storage, scene_id: str) -> Path:
    return scene_dir(storage, scene_id) / "cache"


def tracks_path(storage: Storage, scene_id: str) -> Path:
    return scene_dir(storage, scene_id) / "tracks.json"


def aligned_rescan(storage: Storage, job_id: str) -> Path:
    return storage.job_dir(job_id) / "aligned_rescan.ply"


def links(scene_id: str) -> dict:
    base = f"/v1/scenes/{scene_id}"
    return {"self": base, "revisits": f"{base}/revisits", "history": f"{base}/history",
            "objects": f"{base}/objects", "reference": f"{base}/reference"}


def get(db_url: str, scene_id: str, tenant: str | None = None) -> Scene | None:
    return get_row(db_url, Scene, scene_id, tenant)


def list_scenes(db_url: str, tenant: str, label: str | None, label_prefix: str | None, limit: int,
                cursor: tuple[datetime, str] | None) -> tuple[list[Scene], str | None]:
    with session_scope(db_url) as s:
        q = select(Scene).where(Scene.tenant == tenant)
        if label is not None:
            q = q.where(Scene.label == label)
        if label_prefix:
            esc = label_prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            q = q.where(Scene.label.like(esc + "%", escape="\\"))
        return paging.page(s, q, Scene, limit, cursor)


def revisits(db_url: str, scene_id: str) -> list[Job]:
    """The scene's revisit jobs in visit order."""
    with session_scope(db_url) as s:
        return list(s.scalars(select(Job).where(Job.scene_id == scene_id).order_by(Job.scene_visit)).all())


def last_succeeded(db_url: str, scene_id: str) -> Job | None:
    with session_scope(db_url) as s:
        return s.scalars(select(Job).where(Job.scene_id == scene_id, Job.status == SUCCEEDED)
                         .order_by(Job.scene_visit.desc()).limit(1)).first()


def count_unfinished(db_url: str, scene_id: str) -> int:
    with session_scope(db_url) as s:
        return s.scalar(select(func.count()).select_from(Job).where(
            Job.scene_id == scene_id, Job.status.in_((QUEUED, RUNNING)))) or 0


def insert_revisit(db_url: str, job: Job) -> Job:
    """Insert the revisit with the scene's next visit number (allocated in the same transaction:
    concurrent revisits get distinct numbers, the row lock / SQLite's write lock orders them)."""
    with session_scope(db_url) as s:
        s.execute(update(Scene).where(Scene.id == job.scene_id).values(visits=Scene.visits + 1, updated_at=utcnow()))
        job.scene_visit = s.scalar(select(Scene.visits).where(Scene.id == job.scene_id))
        s.add(job)
    return job


def promote(db_url: str, storage: Storage, scene: Scene, job: Job) -> Scene:
    """Make the succeeded revisit ``job`` the scene's reference: its aligned rescan is copied to
    reference/v<visit>/, the reference cache is dropped (its products were the old reference's)."""
    src = aligned_rescan(storage, job.id)
    dest_dir = scene_dir(storage, scene.id) / "reference" / f"v{job.scene_visit}"
    dest_dir.mkdir(parents=True, exist_ok=True)
    tmp = dest_dir / f".reference-{uuid.uuid4().hex[:8]}.ply"
    shutil.copyfile(src, tmp)
    os.replace(tmp, dest_dir / "reference.ply")
    from pipeline.reference import file_digest   # hashlib only (no numpy)

    sha = file_digest(dest_dir / "reference.ply")
    ref = {"file": f"scenes/{scene.id}/reference/v{job.scene_visit}/reference.ply", "kind": "ply",
           "size": (dest_dir / "reference.ply").stat().st_size, "sha256": sha, "visit": job.scene_visit,
           "revisit_id": job.id, "poses": None, "since": utcnow().isoformat()}
    with session_scope(db_url) as s:
        row = s.get(Scene, scene.id)
        row.reference = ref
        row.reference_version = (row.reference_version or 0) + 1
        row.references = [*(row.references or []), {"visit": job.scene_visit, "revisit_id": job.id,
                                                    "since": ref["since"]}]
        row.updated_at = utcnow()
    shutil.rmtree(cache_dir(storage, scene.id), ignore_errors=True)
    return get(db_url, scene.id)


def delete(db_url: str, storage: Storage, scene_id: str, tenant: str) -> list[str]:
    """Remove the scene, its revisit jobs and their files; returns the removed job ids."""
    from sqlalchemy import delete as sql_delete
    with session_scope(db_url) as s:
        ids = list(s.scalars(select(Job.id).where(Job.scene_id == scene_id, Job.tenant == tenant)).all())
        s.execute(sql_delete(Job).where(Job.scene_id == scene_id, Job.tenant == tenant))
        s.execute(sql_delete(Scene).where(Scene.id == scene_id, Scene.tenant == tenant))
    for jid in ids:
        storage.remove_job(jid)
    remove_dir(storage, scene_id)
    return ids


def scene_ids_on_disk(storage: Storage) -> list[str]:
    root = storage.root / "scenes"
    return [p.name for p in root.iterdir() if p.is_dir()] if root.is_dir() else []


def existing_ids(db_url: str, ids: list[str]) -> set[str]:
    if not ids:
        return set()
    with session_scope(db_url) as s:
        return set(s.scalars(select(Scene.id).where(Scene.id.in_(ids))).all())


def remove_dir(storage: Storage, scene_id: str) -> None:
    """The scene's folder vanishes at once (renamed aside), then is deleted."""
    d = scene_dir(storage, scene_id)
    if d.exists():
        trash = storage.root / f".trash-scene-{scene_id}-{uuid.uuid4().hex[:8]}"
        os.replace(d, trash)
        shutil.rmtree(trash, ignore_errors=True)


def update_tracks(db_url: str, storage: Storage, scene_id: str) -> list[dict] | None:
    """Recompute the scene's tracked objects from every succeeded revisit (in visit order) and
    write tracks.json; serialised per scene by a file lock, so revisits that end together never
    leave a stale file (each computes from the database's state when it holds the lock)."""
    from pipeline.tracking import load_visit, tracks_json

    d = scene_dir(storage, scene_id)
    if not d.is_dir():
        return None
    with open(d / ".tracks.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            jobs = [j for j in revisits(db_url, scene_id) if j.status == SUCCEEDED and not j.files_expired]
            visits, names = [], {}
            for j in jobs:
                res = storage.result_dir(j.id)
                if not (res / "result.json").is_file():
                    continue
                visits.append(load_visit(res, j.scene_visit, (j.baseline or {}).get("visit", 0), j.id))
                names[j.scene_visit] = j.id
            tracks = tracks_json(visits, names)
            atomic_write_json(tracks_path(storage, scene_id),
                              {"visits": [j.scene_visit for j in jobs], "objects": tracks})
            return tracks
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def read_tracks(storage: Storage, scene_id: str) -> dict:
    p = tracks_path(storage, scene_id)
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {"visits": [], "objects": []}
