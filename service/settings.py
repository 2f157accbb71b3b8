"""Settings from environment variables with the prefix ``OCM_`` (pydantic-settings)."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_data_dir() -> Path:
    """OCM_DATA_DIR's default, the same from every current folder: ``var/ocm`` of the source
    checkout this package runs from (``make install`` installs it editable), else the user's
    data folder ``$XDG_DATA_HOME/ocm`` (``~/.local/share/ocm``)."""
    checkout = Path(__file__).resolve().parent.parent
    if (checkout / "pyproject.toml").is_file() and (checkout / "service").is_dir():
        return checkout / "var" / "ocm"
    return Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share") / "ocm"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="OCM_", extra="ignore")

    data_dir: Path = Field(default_factory=default_data_dir, description="Root of job folders and staged uploads "
                           "(shared by API and workers). Default: the checkout's var/ocm, else $XDG_DATA_HOME/ocm.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default: SQLite file <data_dir>/ocm.sqlite3.")
    broker_url: str = Field("redis://127.0.0.1:6379/0", description="Celery broker.")
    result_backend: str | None = Field(
        None, description="Celery result backend; unused for job state (the database is the truth). Default: none.")
    queue: str = Field("ocm", description="Celery queue the jobs go to.")
    auth: Literal["on", "off"] = Field("on", description="'off' only for local development: every caller is tenant 'default'.")
    max_upload_bytes: int = Field(2 * 1024**3, gt=0, description="Per-file upload limit (413 above).")
    max_queued_per_tenant: int = Field(1000, gt=0, description="More unfinished jobs than this answer 429.")
    retention_days: float = Field(7.0, gt=0, description="Inputs and results of finished jobs are removed after this.")
    stale_upload_hours: float = Field(6.0, gt=0, description="Staged uploads never committed to a job are removed after this.")
    cleanup_interval_s: float = Field(3600.0, gt=0, description="Period of the retention / reaper task (celery beat).")
    max_attempts: int = Field(3, ge=1, description="Attempts of a job (redeliveries after a lost worker) before it fails.")
    soft_time_limit_s: int = Field(3300, gt=0, description="A job still running after this fails with error.code 'timeout'.")
    time_limit_s: int = Field(3600, gt=0, description="Hard limit: the worker process is killed.")
    visibility_timeout_s: int = Field(4000, gt=0, description="Redis visibility timeout; must exceed time_limit_s.")
    restore_interval_s: int = Field(10, ge=1, description="How often a worker looks for unacknowledged jobs of lost "
                                    "workers (older than the visibility timeout) to hand out again.")
    progress_interval_s: float = Field(0.5, ge=0, description="Progress is written to the database at most this often.")
    max_tasks_per_child: int = Field(50, ge=1)
    max_memory_per_child_kb: int = Field(8_000_000, ge=1024, description="A pool child above this is replaced after its task.")
    webhook_secret: str | None = Field(
        None, description="Standard Webhooks secret ('whsec_' + base64). Default: generated once into <data_dir>/webhook_secret.")
    webhook_allow_private: bool = Field(
        False, description="Let callback_url point at loopback and private addresses (on-premises receivers). "
        "Link-local, metadata, multicast, unspecified and reserved addresses stay refused.")
    webhook_max_attempts: int = Field(6, ge=1)
    webhook_backoff_s: float = Field(2.0, gt=0, description="First retry delay; doubles each time.")
    webhook_timeout_s: float = Field(10.0, gt=0)
    heartbeat_interval_s: float = Field(10.0, gt=0, description="A running job's worker writes a heartbeat this often.")
    heartbeat_timeout_s: float = Field(
        60.0, gt=0, description="A running job whose heartbeat is older than this has lost its worker: the "
        "reconciler queues it again (attempts counted), cancel and DELETE end it at once.")
    reconcile_interval_s: float = Field(
        15.0, gt=0, description="How often each worker's reconciler looks for lost jobs (stale heartbeats; queued "
        "jobs without a broker message).")
    queued_grace_s: float = Field(
        30.0, gt=0, description="A queued job older than this without a message in the broker is sent again.")
    broker_timeout_s: float = Field(
        3.0, gt=0, le=30, description="Submitting to the broker gives up after this (503 broker_unavailable).")
    body_timeout_s: float = Field(
        30.0, gt=0, description="An upload that sends nothing for this long is answered 408 and dropped.")
    body_min_rate: float = Field(
        1024.0, ge=0, description="Past OCM_BODY_TIMEOUT_S, an upload averaging fewer bytes/s than this is answered "
        "408 (0: no minimum).")
    max_concurrent_uploads: int = Field(
        64, ge=1, description="Uploads streamed at once per API process; more are answered 503 at once.")
    metrics_token: str | None = Field(
        None, description="Bearer token for /metrics; unset: /metrics answers 403 (it is for operators only).")
    sse_poll_s: float = Field(0.5, gt=0, description="How often an SSE stream looks at the job.")
    preview_points: int = Field(
        200_000, ge=1000, le=5_000_000, description="At most this many points per side in the browser viewer's "
        "preview files (written by the worker when a job succeeds).")
    log_level: str = "INFO"
    log_json: bool = True

    @model_validator(mode="after")
    def _limits(self) -> "Settings":
        if self.visibility_timeout_s <= self.time_limit_s:
            raise ValueError("OCM_VISIBILITY_TIMEOUT_S must be above OCM_TIME_LIMIT_S (else Redis redelivers running jobs)")
        if self.soft_time_limit_s >= self.time_limit_s:
            raise ValueError("OCM_SOFT_TIME_LIMIT_S must be below OCM_TIME_LIMIT_S")
        if self.heartbeat_timeout_s < 2 * self.heartbeat_interval_s:
            raise ValueError("OCM_HEARTBEAT_TIMEOUT_S must be at least twice OCM_HEARTBEAT_INTERVAL_S")
        return self

    @property
    def db_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'ocm.sqlite3').resolve()}"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
