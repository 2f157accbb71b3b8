"""The job store: SQLAlchemy 2 models, engine and sessions, Alembic upgrade.

The database is the source of truth for jobs: their state machine, attempts, progress,
per-stage timings and error. Celery only carries job ids.
"""

from __future__ import annotations

import threading
import uuid
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from sqlalchemy import (JSON, Boolean, DateTime, Float, Integer, String, Text, UniqueConstraint, create_engine,
                        event, Index, select)
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.types import TypeDecorator

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED = "queued", "running", "succeeded", "failed", "cancelled"
FINAL_STATES = (SUCCEEDED, FAILED, CANCELLED)
ALL_STATES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED)


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def new_id() -> str:
    return uuid.uuid4().hex


class TZ(TypeDecorator):
    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        return value

    def process_result_value(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        return value


class Base(DeclarativeBase):
    pass


class ApiKey(Base):
    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant: Mapped[str] = mapped_column(String(200), index=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(TZ, default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(TZ, nullable=True)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("tenant", "idempotency_key", name="uq_jobs_tenant_idempotency_key"),
        Index("ix_jobs_tenant_created", "tenant", "created_at", "id"),
        Index("ix_jobs_status", "status"),
        UniqueConstraint("scene_id", "scene_visit", name="uq_jobs_scene_visit"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant: Mapped[str] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(16), default=QUEUED)
    label: Mapped[str | None] = mapped_column(String(500), nullable=True)
    created_at: Mapped[datetime] = mapped_column(TZ, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(TZ, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(TZ, nullable=True)
    attempt_started_at: Mapped[datetime | None] = mapped_column(TZ, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(TZ, nullable=True)  # the running attempt's worker
    enqueued_at: Mapped[datetime | None] = mapped_column(TZ, nullable=True)   # last re-enqueue by the reconciler
    finished_at: Mapped[datetime | None] = mapped_column(TZ, nullable=True)
    stage: Mapped[str | None] = mapped_column(String(32), nullable=True)
    fraction: Mapped[float] = mapped_column(Float, default=0.0)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error_code: Mapped[str | None] = mapped_column(String(64), nullable=True)
    error_message: Mapped[str | None] = mapped_column(Text, nullable=True)
    summary: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    stage_timings: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    config: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    inputs: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    callback_url: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    webhook_status: Mapped[str | None] = mapped_column(String(16), nullable=True)
    webhook_attempts: Mapped[int] = mapped_column(Integer, default=0)
    files_expired: Mapped[bool] = mapped_column(Boolean, default=False)
    # a scene's revisit (service/scenestore.py): the scene, the visit number, what it compares to
    scene_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    scene_visit: Mapped[int | None] = mapped_column(Integer, nullable=True)
    compare_to: Mapped[str | None] = mapped_column(String(16), nullable=True)
    baseline: Mapped[dict | None] = mapped_column(JSON, nullable=True)


class Scene(Base):
    """One reference scan per room or site; its revisits are jobs with ``scene_id``."""

    __tablename__ = "scenes"
    __table_args__ = (
        UniqueConstraint("tenant", "idempotency_key", name="uq_scenes_tenant_idempotency_key"),
        Index("ix_scenes_tenant_created", "tenant", "created_at", "id"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant: Mapped[str] = mapped_column(String(200))
    label: Mapped[str | None] = mapped_column(String(500), nullable=True)
    meta: Mapped[dict | None] = mapped_column("metadata", JSON, nullable=True)
    config: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(TZ, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(TZ, default=utcnow)
    reference: Mapped[dict] = mapped_column(JSON)          # the reference in use: file, kind, size, sha256, visit
    reference_version: Mapped[int] = mapped_column(Integer, default=0)   # + 1 at every promote
    references: Mapped[list | None] = mapped_column(JSON, nullable=True)  # every reference it has had
    visits: Mapped[int] = mapped_column(Integer, default=0)              # revisits numbered so far
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)


_engines: dict[str, Engine] = {}
_lock = threading.Lock()


def get_engine(url: str) -> Engine:
    with _lock:
        eng = _engines.get(url)
        if eng is None:
            if url.startswith("sqlite"):
                path = url.split("///", 1)[-1]
                if path and path != ":memory:":
                    Path(path).parent.mkdir(parents=True, exist_ok=True)
                eng = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

                @event.listens_for(eng, "connect")
                def _sqlite_pragmas(dbapi_conn, _record):  # WAL: readers never block the writer
                    cur = dbapi_conn.cursor()
                    cur.execute("PRAGMA journal_mode=WAL")
                    cur.execute("PRAGMA busy_timeout=30000")
                    cur.execute("PRAGMA foreign_keys=ON")
                    cur.close()
            else:
                eng = create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=10)
            _engines[url] = eng
        return eng


def dispose_engines() -> None:
    """Forget pooled connections (after a fork: each Celery child opens its own)."""
    with _lock:
        for eng in _engines.values():
            eng.dispose(close=False)
        _engines.clear()


_factories: dict[str, sessionmaker] = {}


@contextmanager
def session_scope(url: str) -> Iterator[Session]:
    factory = _factories.get(url)
    if factory is None or factory.kw.get("bind") is not get_engine(url):
        factory = sessionmaker(bind=get_engine(url), expire_on_commit=False)
        _factories[url] = factory
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def insert_row(url: str, row: Base) -> None:
    """Add one new row (a Job, a Scene) in its own transaction; IntegrityError on a unique clash."""
    with session_scope(url) as s:
        s.add(row)


def get_row(url: str, model: type[Base], row_id: str, tenant: str | None = None):
    """The ``model`` row (Job, Scene) with this id, or None; with ``tenant``, only that tenant's."""
    with session_scope(url) as s:
        q = select(model).where(model.id == row_id)
        if tenant is not None:
            q = q.where(model.tenant == tenant)
        return s.scalars(q).first()


def by_idempotency_key(url: str, model: type[Base], tenant: str, key: str):
    """The tenant's ``model`` row (Job, Scene) made with this Idempotency-Key, or None."""
    with session_scope(url) as s:
        return s.scalars(select(model).where(model.tenant == tenant, model.idempotency_key == key)).first()


def alembic_config(url: str):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(Path(__file__).parent / "migrations"))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["configure_logger"] = False
    return cfg


_migrated: set[str] = set()


def migrate(url: str) -> None:
    """Bring the schema to the newest Alembic revision (idempotent; safe from several processes)."""
    if url in _migrated:
        return
    from alembic import command

    eng = get_engine(url)
    cfg = alembic_config(url)
    with eng.begin() as conn:
        if conn.dialect.name == "postgresql":  # several processes may start at once
            conn.exec_driver_sql("SELECT pg_advisory_xact_lock(424242)")
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")
    _migrated.add(url)
