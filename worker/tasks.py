"""The job task: takes a job id only; everything else comes from the database and the job folder."""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
import uuid

import httpx
from celery.exceptions import SoftTimeLimitExceeded
from pydantic import ValidationError

from pipeline import Cancelled, InputError, detect_changes
from service import jobstore, netguard, scenestore
from service.db import CANCELLED, FAILED, SUCCEEDED, migrate
from service.logs import job_id_var
from service.maintenance import cleanup as _cleanup
from service.queue import CLEANUP, DELIVER_WEBHOOK, RUN_JOB
from service.settings import get_settings
from service.storage import Storage, pid_alive
from service.webhooks import signed_request, webhook_secret
from worker.app import app
from worker.preview import remove_previews, write_previews

log = logging.getLogger("ocm.worker")
CHANGE_KINDS = ("moved", "added", "removed", "changed")


class Superseded(Cancelled):
    """This attempt no longer owns the job (the reconciler or a cancel of an orphan moved it on)."""


IN_POOL_CHILD = False  # set in prefork pool processes (worker.app's worker_process_init)


def worker_gone_on(node: str):
    """worker_gone for claim(): a process of this very node (same machine) that no longer exists."""
    def gone(worker: str) -> bool:
        w_node, _, pid = worker.rpartition(":")
        return w_node == node and pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid))
    return gone


class Heartbeat(threading.Thread):
    """Writes the running attempt's heartbeat every interval; notices when the attempt lost the job.

    In a prefork pool process it also watches the worker's main process: if that dies (kill -9),
    this process ends too rather than run on unsupervised; the reconciler runs the job again."""

    def __init__(self, db_url: str, job_id: str, attempt: int, interval_s: float, watch_parent: bool):
        super().__init__(name=f"ocm-heartbeat-{job_id[:8]}", daemon=True)
        self.db_url, self.job_id, self.attempt, self.interval = db_url, job_id, attempt, interval_s
        self.watch_parent = watch_parent
        self.parent = os.getppid()
        self.lost = threading.Event()
        self.stopped = threading.Event()

    def run(self) -> None:
        token = job_id_var.set(self.job_id)
        next_beat = time.monotonic() + self.interval
        while not self.stopped.wait(min(1.0, self.interval)):
            if self.watch_parent and os.getppid() != self.parent:
                log.error("the worker's main process is gone; this pool process ends (the job will run again)")
                os._exit(70)
            if time.monotonic() < next_beat:
                continue
            next_beat = time.monotonic() + self.interval
            try:
                if not jobstore.heartbeat(self.db_url, self.job_id, self.attempt):
                    log.warning("the job is no longer this attempt's; stopping it", extra={"attempt": self.attempt})
                    self.lost.set()
                    return
            except Exception as e:  # database busy or away: try again next time
                log.warning("heartbeat failed: %s", type(e).__name__)
        job_id_var.reset(token)

    def stop(self) -> None:
        self.stopped.set()


class ProgressReporter:
    """The pipeline's progress callback: throttled writes to the job, cancel checks, stage timings."""

    def __init__(self, db_url: str, job_id: str, interval_s: float, lost: threading.Event | None = None):
        self.db_url, self.job_id, self.interval = db_url, job_id, interval_s
        self.lost = lost
        self.last_write = 0.0
        self.stage = None
        self.stage_t0 = time.perf_counter()
        self.timings: dict[str, float] = {}

    def __call__(self, stage: str, fraction: float) -> None:
        if self.lost is not None and self.lost.is_set():
            raise Superseded("the job was moved on without this attempt")
        now = time.perf_counter()
        changed = stage != self.stage
        if changed:
            if self.stage is not None:
                self.timings[self.stage] = round(self.timings.get(self.stage, 0.0) + now - self.stage_t0, 3)
            self.stage, self.stage_t0 = stage, now
        if changed or now - self.last_write >= self.interval:
            self.last_write = now
            if jobstore.progress(self.db_url, self.job_id, stage, fraction, self.timings):
                raise Cancelled("cancel requested")

    def close(self) -> dict:
        if self.stage is not None:
            self.timings[self.stage] = round(self.timings.get(self.stage, 0.0) + time.perf_counter() - self.stage_t0, 3)
            self.stage = None
        self.timings.pop("done", None)   # the pipeline's last call, not a stage
        return self.timings


def summarize(result: dict) -> dict:
    objs = result.get("objects", [])
    out = {"objects": len(objs)}
    for k in CHANGE_KINDS:
        out[k] = sum(1 for o in objs if o.get("change") == k)
    return out


@app.task(name=RUN_JOB, bind=True)
def run_job(self, job_id: str) -> str:
    settings = get_settings()
    db = settings.db_url
    migrate(db)
    token = job_id_var.set(job_id)
    try:
        return _run(self, settings, db, job_id)
    finally:
        job_id_var.reset(token)


def _run(task, settings, db: str, job_id: str) -> str:
    storage = Storage(settings.data_dir)
    node = task.request.hostname or "worker"
    worker = f"{node}:{os.getpid()}"
    outcome, job = jobstore.claim(db, job_id, settings.max_attempts, worker, settings.heartbeat_timeout_s,
                                  worker_gone_on(node))
    if outcome == jobstore.Claim.SKIP:
        log.info("nothing to do: job %s", job.status if job else "deleted")
        if job is not None and job.status == CANCELLED:
            _notify(settings, job_id)
        return "skipped"
    if outcome == jobstore.Claim.EXHAUSTED:
        log.warning("attempt cap reached", extra={"attempt": job.attempts})
        _notify(settings, job_id)
        return FAILED
    log.info("job started", extra={"attempt": job.attempts})
    beat = Heartbeat(db, job_id, job.attempts, settings.heartbeat_interval_s, watch_parent=IN_POOL_CHILD)
    beat.start()
    try:
        return _attempt(settings, db, storage, job_id, job, beat)
    finally:
        beat.stop()


def _attempt(settings, db: str, storage: Storage, job_id: str, job, beat: Heartbeat) -> str:

    job_dir = storage.job_dir(job_id)
    # a redelivered job starts over cleanly: nothing of an earlier attempt is kept
    shutil.rmtree(storage.result_dir(job_id), ignore_errors=True)
    (job_dir / "archive.zip").unlink(missing_ok=True)
    remove_previews(job_dir)
    for p in job_dir.glob(".result-*"):
        shutil.rmtree(p, ignore_errors=True)
    inputs = storage.inputs_dir(job_id)
    files = {k: inputs / v["file"] for k, v in (job.inputs or {}).items()}
    reporter = ProgressReporter(db, job_id, settings.progress_interval_s, beat.lost)
    tmp = job_dir / f".result-{uuid.uuid4().hex[:8]}"
    status, error, summary = FAILED, None, None
    t0 = time.perf_counter()
    try:
        if jobstore.progress(db, job_id, "load", 0.0, {}):
            raise Cancelled("cancel requested")
        reference, poses, cache = files.get("reference"), files.get("poses"), None
        if job.scene_id:   # a scene's revisit: its baseline, fixed at submit (service/scenestore.py)
            reference, poses, cache = _scene_inputs(storage, job, poses)
        result = detect_changes(reference, files["rescan"], poses=poses, config=job.config,
                                progress=reporter, rescan_to_reference=files.get("rescan_to_reference"),
                                reference_cache=cache)
        result.write(tmp)
        if job.scene_id:   # its rescan in the scene's frame: a later baseline or reference
            from pipeline.scenes import write_aligned_rescan
            write_aligned_rescan(result, scenestore.aligned_rescan(storage, job_id))
        _previews(result, job_dir, settings.preview_points)
        os.replace(tmp, storage.result_dir(job_id))
        result_dict = result.to_dict()
        summary = summarize(result_dict)
        status = SUCCEEDED
    except Superseded:
        shutil.rmtree(tmp, ignore_errors=True)
        log.warning("attempt superseded; its work is dropped", extra={"attempt": job.attempts})
        return "superseded"
    except Cancelled:
        status = CANCELLED
    except InputError as e:
        error = (getattr(e, "code", "bad_input") or "bad_input", str(e))
    except ValidationError as e:
        error = ("bad_config", f"config does not validate: {e.errors()[0].get('msg', e)}")
    except SoftTimeLimitExceeded:
        error = ("timeout", f"The job ran past the time limit of {settings.soft_time_limit_s} s.")
    except MemoryError:
        error = ("out_of_memory", "The job ran out of memory.")
    except Exception as e:  # a bug or an unreadable file the loaders did not catch: fail this job, go on
        log.exception("job crashed")
        error = ("internal_error", f"{type(e).__name__}: {e}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    timings = reporter.close()
    timings["total"] = round(time.perf_counter() - t0, 3)
    if status == SUCCEEDED:   # the pipeline's own per-stage times, as in the job's result.json
        timings = dict(result_dict["timings_s"])
    if not jobstore.finish(db, job_id, status, error=error, summary=summary, timings=timings, attempt=job.attempts):
        log.warning("the job was moved on meanwhile; this attempt's outcome (%s) is dropped", status)
        return "superseded"
    log.info("job %s", status, extra={"status": status, "code": error[0] if error else None})
    if job.scene_id and status == SUCCEEDED:
        try:   # the scene's tracked objects, with this visit
            scenestore.update_tracks(db, storage, job.scene_id)
        except Exception:
            log.exception("could not update the scene's tracked objects")
    _notify(settings, job_id)
    return status


def _scene_inputs(storage: Storage, job, poses):
    """(reference file, poses, reference cache) of a revisit: the baseline stored for it; the
    reference's poses when the rescan came without; the scene's cache when it compares to the reference."""
    from pathlib import Path

    from pipeline.reference import ReferenceCache
    base = job.baseline or {}
    reference = Path(storage.root) / base["file"]
    if poses is None and base.get("poses"):
        poses = Path(storage.root) / base["poses"]
    cache = None
    if job.compare_to != "previous" and base.get("sha256"):
        cache = ReferenceCache(scenestore.cache_dir(storage, job.scene_id), base["sha256"])
    return reference, poses, cache


def _previews(result, job_dir, max_points: int) -> None:
    """The viewer's decimated point files (worker/preview.py), before the result appears; a
    failure here leaves the job's result intact (the viewer then shows the objects alone)."""
    try:
        info = write_previews(result, job_dir, max_points)
        log.info("previews written", extra={"points": {k: v["points"] for k, v in info["sides"].items()}})
    except Exception:
        log.exception("could not write the viewer's previews")


def _notify(settings, job_id: str) -> None:
    job = jobstore.get(settings.db_url, job_id)
    if job is not None and job.callback_url:
        _deliver(settings, job_id, f"msg_{job_id}_{job.status}", 1)


def _deliver(settings, job_id: str, msg_id: str, attempt: int, resolver=None) -> None:
    """One delivery attempt; on failure the next is scheduled with exponential backoff.

    The target is checked again here (its name may resolve elsewhere now: DNS rebinding) and the
    request goes to the checked address itself, never to a second lookup; no redirects, no proxy."""
    job = jobstore.get(settings.db_url, job_id)
    if job is None or not job.callback_url:
        return
    try:
        target = netguard.check_url(job.callback_url, settings.webhook_allow_private, resolver=resolver)
    except netguard.UnsafeURL as e:
        if e.retryable and attempt < settings.webhook_max_attempts:
            return _retry(settings, job_id, msg_id, attempt, str(e))
        jobstore.set_webhook(settings.db_url, job_id, "refused", attempt)
        log.warning("webhook refused: %s", e, extra={"job_id": job_id, "attempt": attempt})
        return
    body, headers = signed_request(webhook_secret(settings), jobstore.to_out(job).model_dump(mode="json"), msg_id)
    headers["host"] = target.host_header
    ok, detail = False, ""
    try:
        with httpx.Client(timeout=settings.webhook_timeout_s, follow_redirects=False, trust_env=False) as client:
            req = client.build_request("POST", target.pinned_url(), content=body, headers=headers,
                                       extensions={"sni_hostname": target.host} if target.scheme == "https" else {})
            r = client.send(req)
        ok, detail = 200 <= r.status_code < 300, str(r.status_code)
    except (httpx.HTTPError, httpx.InvalidURL, ValueError) as e:
        detail = type(e).__name__
    if ok:
        jobstore.set_webhook(settings.db_url, job_id, "delivered", attempt)
        log.info("webhook delivered", extra={"job_id": job_id, "attempt": attempt})
        return
    if attempt >= settings.webhook_max_attempts:
        jobstore.set_webhook(settings.db_url, job_id, "failed", attempt)
        log.warning("webhook gave up: %s", detail, extra={"job_id": job_id, "attempt": attempt})
        return
    _retry(settings, job_id, msg_id, attempt, detail)


def _retry(settings, job_id: str, msg_id: str, attempt: int, detail: str) -> None:
    jobstore.set_webhook(settings.db_url, job_id, "retrying", attempt)
    delay = settings.webhook_backoff_s * 2 ** (attempt - 1)
    log.info("webhook failed (%s), retry in %.1fs", detail, delay, extra={"job_id": job_id, "attempt": attempt})
    deliver_webhook.apply_async(args=[job_id, msg_id, attempt + 1], countdown=delay,
                                queue=settings.queue + ".webhooks")


@app.task(name=DELIVER_WEBHOOK, acks_late=True)
def deliver_webhook(job_id: str, msg_id: str, attempt: int) -> None:
    settings = get_settings()
    _deliver(settings, job_id, msg_id, attempt)


@app.task(name=CLEANUP)
def cleanup() -> dict:
    settings = get_settings()
    migrate(settings.db_url)
    return _cleanup(settings)
