"""Sending jobs to the workers (Celery over Redis, by task name: no worker code is imported)."""

from __future__ import annotations

from functools import lru_cache

from celery import Celery

RUN_JOB = "ocm.run_job"
DELIVER_WEBHOOK = "ocm.deliver_webhook"
CLEANUP = "ocm.cleanup"


@lru_cache(maxsize=8)
def producer(broker_url: str, timeout_s: float = 3.0) -> Celery:
    app = Celery("ocm-api", broker=broker_url)
    t = max(0.5, timeout_s / 2)
    app.conf.update(broker_connection_retry_on_startup=False, broker_connection_timeout=t,
                    broker_transport_options={"max_retries": 1, "socket_timeout": t, "socket_connect_timeout": t},
                    broker_pool_limit=16, task_serializer="json")
    return app


def enqueue_job(broker_url: str, queue: str, job_id: str, timeout_s: float = 3.0) -> None:
    """Send the job's id to the workers; raises when the broker does not take it within about timeout_s."""
    producer(broker_url, timeout_s).send_task(RUN_JOB, args=[job_id], queue=queue, retry=True,
                                              retry_policy={"max_retries": 1, "interval_start": 0.1,
                                                            "interval_step": 0.2, "interval_max": 0.5})


def enqueue_webhook(broker_url: str, queue: str, job_id: str, status: str, timeout_s: float = 3.0) -> None:
    """Have a worker deliver the job's webhook (for a job ended outside a worker: an orphan cancelled)."""
    producer(broker_url, timeout_s).send_task(DELIVER_WEBHOOK, args=[job_id, f"msg_{job_id}_{status}", 1],
                                              queue=queue + ".webhooks", retry=True,
                                              retry_policy={"max_retries": 1, "interval_start": 0.1,
                                                            "interval_step": 0.2, "interval_max": 0.5})


def broker_ping(broker_url: str, queue: str) -> int | None:
    """Queue depth when the broker answers (Redis), else raises."""
    if broker_url.startswith(("redis://", "rediss://", "unix://")):
        import redis

        r = _redis(broker_url)
        r.ping()
        return int(r.llen(queue))
    with producer(broker_url).connection_for_write() as conn:
        conn.ensure_connection(max_retries=1, timeout=2)
    return None


@lru_cache(maxsize=8)
def _redis(url: str):
    import redis

    return redis.Redis.from_url(url, socket_timeout=2, socket_connect_timeout=2)


def _job_id_of(raw: bytes | str) -> str | None:
    """The job id a Celery message (kombu's Redis JSON envelope) carries, if it is a run_job message."""
    import base64
    import json

    try:
        msg = json.loads(raw)
        if isinstance(msg, list):  # the unacked hash holds [message, exchange, routing_key]
            msg = msg[0]
        if msg.get("headers", {}).get("task") != RUN_JOB:
            return None
        body = msg["body"]
        if msg.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        return str(args[0]) if args else None
    except Exception:
        return None


def job_ids_in_broker(broker_url: str, queue: str, timeout_s: float = 3.0) -> set[str] | None:
    """Ids of the jobs with a message in the broker: waiting in the queue or delivered and not yet
    acknowledged. None when the broker is not Redis (nothing can be said)."""
    if not broker_url.startswith(("redis://", "rediss://", "unix://")):
        return None
    import redis

    r = redis.Redis.from_url(broker_url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
    try:
        ids: set[str] = set()
        names = [queue] + [k for k in r.scan_iter(match=queue + "\x06\x16*", count=1000)]  # priority lists
        for name in names:
            start = 0
            while True:
                batch = r.lrange(name, start, start + 999)
                if not batch:
                    break
                ids.update(j for j in map(_job_id_of, batch) if j)
                start += len(batch)
        for _tag, raw in r.hscan_iter("unacked", count=1000):
            jid = _job_id_of(raw)
            if jid:
                ids.add(jid)
        return ids
    finally:
        r.close()
