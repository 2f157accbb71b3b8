"""Periodic upkeep (run by the worker's beat): retention, stale uploads, orphans, lost running jobs."""

from __future__ import annotations

import logging
import shutil
import time

from service import jobstore
from service.queue import enqueue_job
from service.settings import Settings
from service.storage import Storage

log = logging.getLogger("ocm.maintenance")


def cleanup(settings: Settings) -> dict:
    storage = Storage(settings.data_dir)
    db = settings.db_url
    report = {"expired_jobs": 0, "stale_uploads": 0, "orphan_dirs": 0, "requeued": 0}

    # finished jobs past retention: inputs and results go, the record stays (files_expired)
    for job in jobstore.expired_finished(db, settings.retention_days * 86400):
        storage.remove_job(job.id)
        jobstore.mark_expired(db, job.id)
        report["expired_jobs"] += 1

    # uploads never committed to a job (client went away, refused request, crash mid-request)
    stale_s = settings.stale_upload_hours * 3600
    for d in storage.stale_uploads(stale_s):
        shutil.rmtree(d, ignore_errors=True)
        report["stale_uploads"] += 1

    # job folders without a job (a crash between moving the upload and inserting the row)
    on_disk = storage.job_ids_on_disk()
    known = jobstore.existing_ids(db, on_disk)
    now = time.time()
    for jid in on_disk:
        if jid not in known and now - storage.job_dir(jid).stat().st_mtime > stale_s:
            storage.remove_job(jid)
            report["orphan_dirs"] += 1
    # scene folders without a scene (a crash between moving the reference and inserting the row)
    from service import scenestore
    on_disk = scenestore.scene_ids_on_disk(storage)
    known = scenestore.existing_ids(db, on_disk)
    for sid in on_disk:
        if sid not in known and now - scenestore.scene_dir(storage, sid).stat().st_mtime > stale_s:
            scenestore.remove_dir(storage, sid)
            report["orphan_dirs"] += 1
    storage.sweep_trash()

    # 'running' for longer than the hard time limit: its worker is gone (the limit kills it)
    for job in jobstore.stale_running(db, settings.time_limit_s + 60):
        if jobstore.requeue(db, job):
            enqueue_job(settings.broker_url, settings.queue, job.id)
            report["requeued"] += 1
            log.warning("requeued a job whose worker was lost", extra={"job_id": job.id})
    if any(report.values()):
        log.info("cleanup %s", report)
    return report
