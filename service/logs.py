"""Structured JSON logs; each line carries the job id when there is one."""

from __future__ import annotations

import contextvars
import json
import logging
import sys
import time

job_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("ocm_job_id", default=None)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
               "level": record.levelname, "logger": record.name, "msg": record.getMessage()}
        job_id = getattr(record, "job_id", None) or job_id_var.get()
        if job_id:
            out["job_id"] = job_id
        for k in ("tenant", "status", "stage", "attempt", "code", "method", "path", "status_code", "duration_ms"):
            v = getattr(record, k, None)
            if v is not None:
                out[k] = v
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def setup_logging(level: str = "INFO", as_json: bool = True) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_ocm", False):
            root.removeHandler(h)
    h = logging.StreamHandler(sys.stderr)
    h._ocm = True
    h.setFormatter(JsonFormatter() if as_json else logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    root.addHandler(h)
    root.setLevel(level)
    logging.getLogger("alembic").setLevel(logging.WARNING)
