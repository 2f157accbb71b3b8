"""``ocm serve | worker | keys | db``: ``main(argv)`` with argv starting at the subcommand name.

Called by ``pipeline.cli`` (the ``ocm`` entry point); also runnable as ``python -m service.cli``.
The worker part is imported only for ``ocm worker``, so ``serve`` and ``keys`` never load
the pipeline's heavy dependencies.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys


def _serve(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="ocm serve", description="Run the REST API (uvicorn). The service's "
                                f"settings come from OCM_* variables ({SETTINGS_NOTE}); the options below "
                                "read none (`make serve` passes $OCM_HOST and $OCM_PORT).")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0: "
                   "every interface)")
    p.add_argument("--port", type=int, default=8000, help="port to listen on (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes (default 1)")
    p.add_argument("--log-level", default="info", help="uvicorn's own log level (default info); the service's "
                   "records follow OCM_LOG_LEVEL (default INFO)")
    args = p.parse_args(argv)
    import uvicorn

    from service.db import migrate
    from service.settings import get_settings

    settings = get_settings()
    migrate(settings.db_url)  # once, before any worker process starts
    if args.workers > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        # counters of all worker processes summed at every scrape (prometheus_client multiprocess mode)
        mp = (settings.data_dir / f".metrics-{os.getpid()}").resolve()
        shutil.rmtree(mp, ignore_errors=True)
        mp.mkdir(parents=True)
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(mp)
    try:
        from service.httpproto import PROTOCOL

        uvicorn.run("service.app:create_app", factory=True, host=args.host, port=args.port, workers=args.workers,
                    log_level=args.log_level, proxy_headers=True, access_log=False, log_config=None,
                    http=PROTOCOL)
    finally:
        if args.workers > 1 and os.environ.get("PROMETHEUS_MULTIPROC_DIR", "").endswith(f".metrics-{os.getpid()}"):
            shutil.rmtree(os.environ["PROMETHEUS_MULTIPROC_DIR"], ignore_errors=True)
    return 0


def _keys(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="ocm keys", description="Manage API keys, in the database of "
                                f"OCM_DATABASE_URL (default: the SQLite file ocm.sqlite3 in OCM_DATA_DIR, {DATA_DIR_NOTE}).")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("create", help="Create a key for a tenant; prints the key alone on the last line.")
    c.add_argument("--tenant", required=True, help="the tenant the key acts for (its jobs are the tenant's)")
    r = sub.add_parser("revoke", help="Revoke a key (give the key itself or its id).")
    r.add_argument("key_or_id", help="the key, or its id as `ocm keys list` prints it")
    sub.add_parser("list", help="List keys (ids, tenants, prefixes; never the keys).")
    args = p.parse_args(argv)

    from service.auth import create_key, list_keys, revoke_key
    from service.db import migrate
    from service.settings import get_settings

    db = get_settings().db_url
    migrate(db)
    if args.cmd == "create":
        key, row = create_key(db, args.tenant)
        print(f"created key {row.id} for tenant {row.tenant!r} (store it now: only its hash is kept)",
              file=sys.stderr)
        print(key)
        return 0
    if args.cmd == "revoke":
        n = revoke_key(db, args.key_or_id)
        if not n:
            print("no such active key", file=sys.stderr)
            return 1
        print(f"revoked {n} key(s)")
        return 0
    for k in list_keys(db):
        state = f"revoked {k.revoked_at.isoformat()}" if k.revoked_at else "active"
        print(f"{k.id}\t{k.tenant}\t{k.prefix}...\t{k.created_at.isoformat()}\t{state}")
    return 0


def _db(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="ocm db", description="The job store's schema (Alembic), in the database of "
                                "OCM_DATABASE_URL (default: the SQLite file ocm.sqlite3 in OCM_DATA_DIR).")
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("upgrade", help="Migrate the database to the newest revision.")
    sub.add_parser("current", help="Print the database's revision.")
    args = p.parse_args(argv)
    from service.db import get_engine, migrate
    from service.settings import get_settings

    db = get_settings().db_url
    if args.cmd == "upgrade":
        migrate(db)
        print("database at head")
        return 0
    from alembic.runtime.migration import MigrationContext

    with get_engine(db).connect() as conn:
        print(MigrationContext.configure(conn).get_current_revision() or "(empty)")
    return 0


def _worker(argv: list[str]) -> int:
    from worker.cli import main as worker_main  # lazily: this pulls in the pipeline

    return worker_main(argv)


DATA_DIR_NOTE = "itself by default the repository's var/ocm in a source checkout, else $XDG_DATA_HOME/ocm"
SETTINGS_NOTE = ("OCM_DATA_DIR, OCM_DATABASE_URL, OCM_BROKER_URL, OCM_AUTH and the others of docs/SERVICE.md, "
                 "`Settings` in service/settings.py")

COMMANDS = {"serve": _serve, "keys": _keys, "worker": _worker, "db": _db}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: ocm {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    from service.logs import setup_logging
    from service.settings import get_settings

    try:
        s = get_settings()
    except Exception as e:
        print(f"ocm {argv[0]}: bad settings: {e}", file=sys.stderr)
        return 2
    if argv[0] != "worker":
        setup_logging(s.log_level, s.log_json)
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
