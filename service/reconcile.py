"""The reconciler: no job is lost or stuck when a worker, the API or the broker goes away.

Run by every worker (a thread of the main process, every ``OCM_RECONCILE_INTERVAL_S``; several
workers may run it at once: each change is a conditional UPDATE, one of them wins):

* a ``running`` job whose heartbeat is older than ``OCM_HEARTBEAT_TIMEOUT_S`` has lost its worker
  (kill -9 of the whole worker, a dead machine, a broker connection dropped with the task): it is
  set back to ``queued`` and sent again (its attempts stay counted: the next claim adds one, and
  past ``OCM_MAX_ATTEMPTS`` the job fails with ``attempts_exhausted``); one whose cancel was asked
  is cancelled instead;
* a ``queued`` job older than ``OCM_QUEUED_GRACE_S`` with no message in the broker (Redis
  restarted without its data, the API killed between the database row and the enqueue) is sent
  again.

A job sent twice is harmless: the claim skips a message for a job that is final or running with a
fresh heartbeat.
"""

from __future__ import annotations

import logging
import threading

from service import jobstore
from service.queue import enqueue_job, enqueue_webhook, job_ids_in_broker
from service.settings import Settings

log = logging.getLogger("ocm.reconcile")


def reconcile(settings: Settings) -> dict:
    db = settings.db_url
    report = {"requeued_running": 0, "cancelled_orphans": 0, "resent_queued": 0}
    for job in jobstore.stale_running(db, settings.heartbeat_timeout_s):
        if job.cancel_requested:
            if jobstore.cancel_orphan(db, job.id, settings.heartbeat_timeout_s):
                report["cancelled_orphans"] += 1
                if job.callback_url:
                    enqueue_webhook(settings.broker_url, settings.queue, job.id, "cancelled", settings.broker_timeout_s)
            continue
        if jobstore.requeue(db, job):
            enqueue_job(settings.broker_url, settings.queue, job.id, settings.broker_timeout_s)
            report["requeued_running"] += 1
            log.warning("requeued a running job whose worker is gone (no heartbeat for %.0f s)",
                        settings.heartbeat_timeout_s, extra={"job_id": job.id, "attempt": job.attempts})
    waiting = jobstore.queued_since(db, settings.queued_grace_s)
    if waiting:
        present = job_ids_in_broker(settings.broker_url, settings.queue, settings.broker_timeout_s)
        for job in waiting:
            if present is not None and job.id in present:
                continue
            if present is None:  # not Redis: the broker cannot be looked into; leave it (no duplicates)
                continue
            if jobstore.mark_resent(db, job, settings.queued_grace_s):
                enqueue_job(settings.broker_url, settings.queue, job.id, settings.broker_timeout_s)
                report["resent_queued"] += 1
                log.warning("sent a queued job again: the broker had no message for it", extra={"job_id": job.id})
    return report


def resend_if_lost(settings: Settings, job) -> bool:
    """For one queued job (an Idempotency-Key replay): send it again now if the broker has lost it."""
    if job.status != jobstore.QUEUED:
        return False
    present = job_ids_in_broker(settings.broker_url, settings.queue, settings.broker_timeout_s)
    if present is None or job.id in present:
        return False
    if jobstore.mark_resent(settings.db_url, job, settings.queued_grace_s):
        enqueue_job(settings.broker_url, settings.queue, job.id, settings.broker_timeout_s)
        log.warning("sent a replayed queued job again: the broker had no message for it", extra={"job_id": job.id})
        return True
    return False


class Reconciler(threading.Thread):
    """``reconcile`` every interval until stopped; errors (broker or database down) are logged, never fatal."""

    def __init__(self, settings: Settings):
        super().__init__(name="ocm-reconciler", daemon=True)
        self.settings = settings
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.settings.reconcile_interval_s):
            try:
                report = reconcile(self.settings)
                if any(report.values()):
                    log.info("reconcile %s", report)
            except Exception as e:
                log.warning("reconcile failed: %s: %s", type(e).__name__, e)

    def stop(self) -> None:
        self.stopped.set()
