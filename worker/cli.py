"""``ocm worker``: a Celery worker (and, with --beat, the periodic cleanup) over the job queue."""

from __future__ import annotations

import argparse
import socket


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="ocm worker", description="Run a Celery worker for the job queue. It takes "
                                "jobs from OCM_BROKER_URL (default redis://127.0.0.1:6379/0), queue OCM_QUEUE (default "
                                "ocm), keeps their state in OCM_DATABASE_URL and their files in OCM_DATA_DIR; the "
                                "other OCM_* settings are in docs/SERVICE.md. The options below read no variable.")
    p.add_argument("--concurrency", "-c", type=int, default=1, help="Jobs run at once (pool processes; default 1).")
    p.add_argument("--loglevel", "-l", default="INFO", help="Celery's log level (default INFO).")
    p.add_argument("--beat", action="store_true", help="Also run the periodic cleanup scheduler (run one per "
                   "deployment; its schedule file is OCM_DATA_DIR/celerybeat-schedule). Default: off.")
    p.add_argument("--hostname", "-n", default=None, help="Worker name (default ocm@<host>; give each worker on one host its own).")
    p.add_argument("--pool", default="prefork", choices=["prefork", "solo", "threads"],
                   help="Celery pool (default prefork: one process per job)")
    args = p.parse_args(argv)

    from service.settings import get_settings
    from worker.app import app

    s = get_settings()
    name = args.hostname or f"ocm@{socket.gethostname()}"
    wargs = ["worker", f"--concurrency={args.concurrency}", f"--loglevel={args.loglevel}", f"--pool={args.pool}",
             "-Q", f"{s.queue},{s.queue}.webhooks", "-n", name, "--without-gossip", "--without-mingle"]
    if args.beat:
        wargs += ["-B", "-s", str((s.data_dir / "celerybeat-schedule").resolve())]
        s.data_dir.mkdir(parents=True, exist_ok=True)
    app.worker_main(wargs)
    return 0
