"""Sending jobs to the workers (Celery over Redis, by task name: no worker code is imported)."""

from __future__ import annotations

from functools import lru_cache

from celery import Celery

RUN_JOB = "ocm.run_job"
DELIVER_WEBHOOK = "ocm.deliver_webhook"
CLEANUP = "ocm.cleanup"


@lru_cache(maxsize=8)
def producer(broker_url: str, timeout_s: float = 4.0) -> Celery:
    app = Celery("ocm-api", broker=broker_url)
    t = max(0.5, timeout_s / 2)
    app.conf.update(broker_connection_retry_on_startup=False, broker_connection_timeout=t,
                    broker_transport_options={"max_retries": 1, "socket_timeout": t, "socket_connect_timeout": t},
                    broker_pool_limit=16, task_serializer="json")
    return app


def enqueue_job(broker_url: str, queue: str, job_id: str, timeout_s: float = 4.0) -> None:
    """Send the job's id to the workers; raises when the broker does not take it within about timeout_s."""
    producer(broker_url, timeout_s).send_task(RUN_JOB, args=[job_id], queue=queue, retry=True,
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
