"""Job state machine on the database, shared by the API and the workers.

queued -> running -> succeeded | failed | cancelled; queued -> cancelled.
A redelivered message finds its job 'running' (the previous attempt died) and starts it
over, counting an attempt; past ``max_attempts`` the job fails with 'attempts_exhausted'.
Every transition is a conditional UPDATE, so two processes never both win one.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import and_, func, select, update

from service import paging
from service.db import (CANCELLED, FAILED, FINAL_STATES, QUEUED, RUNNING, SUCCEEDED, Job, get_row, session_scope,
                        utcnow)
from service.schemas import Job as JobOut


def job_links(job_id: str) -> dict:
    base = f"/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events", "cancel": f"{base}/cancel", "result": f"{base}/result",
            "archive": f"{base}/archive", "files": f"{base}/files"}


def to_out(job: Job) -> JobOut:
    return JobOut(
        id=job.id, status=job.status, label=job.label, created_at=job.created_at, started_at=job.started_at,
        finished_at=job.finished_at, progress={"stage": job.stage, "fraction": round(float(job.fraction or 0.0), 4)},
        attempts=job.attempts,
        error={"code": job.error_code, "message": job.error_message or ""} if job.error_code else None,
        summary=job.summary, timings_s=job.stage_timings or {}, cancel_requested=bool(job.cancel_requested),
        inputs={k: {"kind": v["kind"], "size": v["size"], "sha256": v["sha256"]} for k, v in (job.inputs or {}).items()},
        scene=None if not job.scene_id else {"id": job.scene_id, "visit": job.scene_visit, "compare_to": job.compare_to,
                                             "baseline_visit": (job.baseline or {}).get("visit", 0)},
        links=job_links(job.id))


def get(db_url: str, job_id: str, tenant: str | None = None) -> Job | None:
    return get_row(db_url, Job, job_id, tenant)


def list_jobs(db_url: str, tenant: str, status: str | None, label: str | None, limit: int,
              cursor: tuple[datetime, str] | None) -> tuple[list[Job], str | None]:
    with session_scope(db_url) as s:
        q = select(Job).where(Job.tenant == tenant)
        if status:
            q = q.where(Job.status == status)
        if label is not None:
            q = q.where(Job.label == label)
        return paging.page(s, q, Job, limit, cursor)


def count_unfinished(db_url: str, tenant: str) -> int:
    with session_scope(db_url) as s:
        return s.scalar(select(func.count()).select_from(Job).where(
            Job.tenant == tenant, Job.status.in_((QUEUED, RUNNING)))) or 0


def counts_by_status(db_url: str) -> dict[str, int]:
    with session_scope(db_url) as s:
        return {st: n for st, n in s.execute(select(Job.status, func.count()).group_by(Job.status)).all()}


def _update(db_url: str, job_id: str, where, **values) -> bool:
    values.setdefault("updated_at", utcnow())
    with session_scope(db_url) as s:
        res = s.execute(update(Job).where(Job.id == job_id, where).values(**values))
        return res.rowcount == 1


def request_cancel(db_url: str, job_id: str) -> str | None:
    """Cancel a queued job at once; flag a running one (the worker stops at its next check).

    Returns the status after the call, or None if the job is already final."""
    now = utcnow()
    if _update(db_url, job_id, Job.status == QUEUED, status=CANCELLED, cancel_requested=True, finished_at=now,
               error_code=None):
        return CANCELLED
    if _update(db_url, job_id, Job.status == RUNNING, cancel_requested=True):
        return RUNNING
    return None


# worker side ----------------------------------------------------------------------

class Claim:
    SKIP = "skip"          # final, deleted: nothing to do (ack)
    RUN = "run"
    EXHAUSTED = "exhausted"


def last_sign_of_life(job: Job) -> datetime | None:
    return job.heartbeat_at or job.attempt_started_at


def is_orphaned(job: Job, heartbeat_timeout_s: float) -> bool:
    """A running job whose worker has not written a heartbeat for heartbeat_timeout_s: it is gone."""
    seen = last_sign_of_life(job)
    return job.status == RUNNING and (seen is None or utcnow() - seen > timedelta(seconds=heartbeat_timeout_s))


def claim(db_url: str, job_id: str, max_attempts: int, worker: str, heartbeat_timeout_s: float = 60.0,
          worker_gone=None) -> tuple[str, Job | None]:
    """Start an attempt of the job: queued/running -> running, attempts + 1.

    A message for a job that is running elsewhere with a fresh heartbeat is a duplicate (the
    reconciler and the broker may both hand a job out again): skipped. A running job is taken
    over only when its heartbeat is stale or ``worker_gone(job.worker)`` says its process died."""
    with session_scope(db_url) as s:
        job = s.get(Job, job_id)
        if job is None or job.status in FINAL_STATES:
            return Claim.SKIP, job
        status, attempts = job.status, job.attempts
    if status == RUNNING and not is_orphaned(job, heartbeat_timeout_s) and not (
            worker_gone is not None and job.worker and worker_gone(job.worker)):
        return Claim.SKIP, job
    now = utcnow()
    if job.cancel_requested:
        _update(db_url, job_id, Job.status.in_((QUEUED, RUNNING)), status=CANCELLED, finished_at=now)
        return Claim.SKIP, get(db_url, job_id)
    if attempts >= max_attempts:
        finish(db_url, job_id, FAILED, error=("attempts_exhausted",
               f"The job was started {attempts} time(s) and its worker was lost each time "
               f"(killed, out of memory or past the time limit); giving up after {max_attempts}."))
        return Claim.EXHAUSTED, get(db_url, job_id)
    ok = _update(db_url, job_id, and_(Job.status == status, Job.attempts == attempts),
                 status=RUNNING, attempts=attempts + 1, attempt_started_at=now, heartbeat_at=now, worker=worker,
                 started_at=func.coalesce(Job.started_at, now), stage=None, fraction=0.0, stage_timings={},
                 error_code=None, error_message=None, summary=None)
    if not ok:  # someone else moved it meanwhile
        return Claim.SKIP, get(db_url, job_id)
    return Claim.RUN, get(db_url, job_id)


def heartbeat(db_url: str, job_id: str, attempt: int) -> bool:
    """The running attempt is alive; False when the job is no longer this attempt's (cancelled, taken over)."""
    now = utcnow()
    return _update(db_url, job_id, and_(Job.status == RUNNING, Job.attempts == attempt), heartbeat_at=now,
                   updated_at=now)


def progress(db_url: str, job_id: str, stage: str, fraction: float, timings: dict) -> bool:
    """Write progress; returns whether a cancel was requested."""
    with session_scope(db_url) as s:
        s.execute(update(Job).where(Job.id == job_id, Job.status == RUNNING).values(
            stage=stage, fraction=max(0.0, min(1.0, float(fraction))), stage_timings=timings, updated_at=utcnow()))
        flag = s.scalar(select(Job.cancel_requested).where(Job.id == job_id))
    return bool(flag) or flag is None


def finish(db_url: str, job_id: str, status: str, error: tuple[str, str] | None = None, summary: dict | None = None,
           timings: dict | None = None, attempt: int | None = None) -> bool:
    """Final state; with ``attempt``, only if the job is still that attempt's (a superseded one changes nothing)."""
    values = dict(status=status, finished_at=utcnow())
    if error:
        values.update(error_code=error[0], error_message=error[1][:4000])
    if summary is not None:
        values.update(summary=summary)
    if status == SUCCEEDED:
        values.update(fraction=1.0)
    if timings is not None:
        values.update(stage_timings=timings)
    where = Job.status.in_((QUEUED, RUNNING))
    if attempt is not None:
        where = and_(where, Job.attempts == attempt)
    return _update(db_url, job_id, where, **values)


def stale_running(db_url: str, older_than_s: float) -> list[Job]:
    """Running jobs without a heartbeat (or, before the first one, a start) for older_than_s."""
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    with session_scope(db_url) as s:
        return list(s.scalars(select(Job).where(
            Job.status == RUNNING, func.coalesce(Job.heartbeat_at, Job.attempt_started_at) < cutoff)).all())


def requeue(db_url: str, job: Job) -> bool:
    """running -> queued for a job whose worker is gone (if nobody moved it meanwhile)."""
    return _update(db_url, job.id, and_(Job.status == RUNNING, Job.attempts == job.attempts), status=QUEUED,
                   enqueued_at=utcnow(), stage=None)


def cancel_orphan(db_url: str, job_id: str, older_than_s: float) -> bool:
    """Cancel a running job at once when its worker is gone (no heartbeat for older_than_s)."""
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    return _update(db_url, job_id, and_(Job.status == RUNNING,
                                        func.coalesce(Job.heartbeat_at, Job.attempt_started_at) < cutoff),
                   status=CANCELLED, cancel_requested=True, finished_at=utcnow())


def queued_since(db_url: str, older_than_s: float, limit: int = 1000) -> list[Job]:
    """Queued jobs last sent to the broker (or made) more than older_than_s ago."""
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    with session_scope(db_url) as s:
        return list(s.scalars(select(Job).where(
            Job.status == QUEUED, func.coalesce(Job.enqueued_at, Job.created_at) < cutoff)
            .order_by(Job.created_at).limit(limit)).all())


def mark_resent(db_url: str, job: Job, older_than_s: float) -> bool:
    """Claim the right to send a queued job again (one reconciler wins)."""
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    return _update(db_url, job.id, and_(Job.status == QUEUED,
                                        func.coalesce(Job.enqueued_at, Job.created_at) < cutoff),
                   enqueued_at=utcnow())


def count_orphaned(db_url: str, older_than_s: float) -> int:
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    with session_scope(db_url) as s:
        return s.scalar(select(func.count()).select_from(Job).where(
            Job.status == RUNNING, func.coalesce(Job.heartbeat_at, Job.attempt_started_at) < cutoff)) or 0


def expired_finished(db_url: str, older_than_s: float) -> list[Job]:
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    with session_scope(db_url) as s:
        return list(s.scalars(select(Job).where(Job.status.in_(FINAL_STATES), Job.finished_at < cutoff,
                                                Job.files_expired.is_(False))).all())


def mark_expired(db_url: str, job_id: str) -> None:
    _update(db_url, job_id, Job.id == job_id, files_expired=True)


def existing_ids(db_url: str, ids: list[str]) -> set[str]:
    if not ids:
        return set()
    with session_scope(db_url) as s:
        return set(s.scalars(select(Job.id).where(Job.id.in_(ids))).all())


def set_webhook(db_url: str, job_id: str, status: str, attempts: int) -> None:
    _update(db_url, job_id, Job.id == job_id, webhook_status=status, webhook_attempts=attempts)
