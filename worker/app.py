"""The Celery app. Broker and result URLs come from the environment (OCM_BROKER_URL, OCM_RESULT_BACKEND).

Reliability settings (see docs/SERVICE.md): late acknowledgement and reject on worker lost
(a job whose worker dies is redelivered), prefetch 1 (a worker holds one job at a time),
a Redis visibility timeout above the hard time limit (a running job is never handed to a
second worker), soft and hard time limits, cancel of running tasks when the broker
connection is lost (they are redelivered), and child recycling by task count and memory.
"""

from __future__ import annotations

from celery import Celery
from celery.signals import worker_process_init, worker_ready, worker_shutdown

from service.settings import get_settings


def make_app() -> Celery:
    s = get_settings()
    app = Celery("ocm", broker=s.broker_url, backend=s.result_backend, include=["worker.tasks"])
    app.conf.update(
        task_serializer="json", accept_content=["json"], result_serializer="json",
        task_ignore_result=True,  # the database is the truth for jobs
        task_default_queue=s.queue,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        task_soft_time_limit=s.soft_time_limit_s,
        task_time_limit=s.time_limit_s,
        broker_transport_options={"visibility_timeout": s.visibility_timeout_s,
                                  "unacked_restore_interval": s.restore_interval_s, "unacked_restore_throttle": 1},
        worker_cancel_long_running_tasks_on_connection_loss=True,
        broker_connection_retry_on_startup=True,
        worker_max_tasks_per_child=s.max_tasks_per_child,
        worker_max_memory_per_child=s.max_memory_per_child_kb,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        beat_schedule={"ocm-cleanup": {"task": "ocm.cleanup", "schedule": s.cleanup_interval_s,
                                       "options": {"queue": s.queue}}},
        timezone="UTC",
    )
    return app


app = make_app()


@worker_process_init.connect
def _fresh_connections(**_):
    """A forked pool child must not share the parent's database connections."""
    from service.db import dispose_engines
    import worker.tasks

    dispose_engines()
    worker.tasks.IN_POOL_CHILD = True


_reconciler = None


@worker_ready.connect
def _start_reconciler(**_):
    """Every worker's main process runs the reconciler (stale heartbeats, queued jobs the broker lost)."""
    global _reconciler
    from service.db import migrate
    from service.reconcile import Reconciler

    s = get_settings()
    migrate(s.db_url)
    _reconciler = Reconciler(s)
    _reconciler.start()


@worker_shutdown.connect
def _stop_reconciler(**_):
    if _reconciler is not None:
        _reconciler.stop()


from celery.signals import setup_logging as _celery_setup_logging  # noqa: E402


@_celery_setup_logging.connect
def _logging(loglevel=None, **_):
    from service.logs import setup_logging

    s = get_settings()
    setup_logging(loglevel or s.log_level, s.log_json)
