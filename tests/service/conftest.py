"""Fixtures for the service tests; see svc_harness.py. Needs Redis at 127.0.0.1:6379 and
PostgreSQL at 127.0.0.1:5432 (override with OCM_TEST_REDIS_URL / OCM_TEST_POSTGRES_URL)."""

from __future__ import annotations

import atexit
import json
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest
import tempfile

from hypothesis.configuration import set_hypothesis_home_dir

_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="ocm-hypothesis-")
set_hypothesis_home_dir(_HYPOTHESIS_HOME)  # keep .hypothesis/ out of the work tree
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, True)

from svc_harness import FAST_CONFIG, PG_ADMIN_URL, PY, REDIS_URL, ROOT, SYNTH, Deployment


@pytest.fixture(scope="session", autouse=True)
def _real_redis():
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except Exception as e:  # the tests use real parts: no Redis is a failure, not a skip
        pytest.fail(f"Redis is needed at {REDIS_URL}: {e}")


def _pg_database():
    import psycopg2

    name = f"ocm_test_{uuid.uuid4().hex[:10]}"
    conn = psycopg2.connect(PG_ADMIN_URL)
    conn.autocommit = True
    with conn.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')
    base = PG_ADMIN_URL.rsplit("/", 1)[0].replace("postgresql://", "postgresql+psycopg2://", 1)

    def drop():
        with conn.cursor() as cur:
            cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.close()

    return f"{base}/{name}", drop


@pytest.fixture(scope="module")
def db_url_factory(tmp_path_factory):
    """Makes a fresh database: 'sqlite' (a file) or 'postgresql' (a new database, dropped after)."""
    drops = []

    def make(kind: str) -> str:
        if kind == "sqlite":
            return f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'ocm.sqlite3'}"
        url, drop = _pg_database()
        drops.append(drop)
        return url

    yield make
    for d in drops:
        d()


@pytest.fixture(scope="module")
def deployment_factory(tmp_path_factory, db_url_factory):
    made: list[Deployment] = []

    def make(kind: str = "sqlite", **env) -> Deployment:
        d = Deployment(tmp_path_factory.mktemp(f"svc-{kind}"), db_url_factory(kind), **env)
        made.append(d)
        return d

    yield make
    for d in made:
        d.stop()


@pytest.fixture(scope="session")
def pair(tmp_path_factory) -> dict:
    """A small synthetic scan pair (point clouds, one moved object) written by pipeline.evaluation.synth."""
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair

    out = tmp_path_factory.mktemp("pair")
    paths = write_pair(make_pair(1, SynthConfig(**SYNTH)), out)
    return {k: str(paths[k]) for k in ("reference", "rescan", "poses")} | {"dir": str(out)}


@pytest.fixture(scope="session")
def cli_result(pair, tmp_path_factory) -> Path:
    """What `ocm detect` writes for the pair with the tests' config (the expected result of a job)."""
    out = tmp_path_factory.mktemp("cli") / "out"
    cfg = out.parent / "config.json"
    cfg.write_text(json.dumps(FAST_CONFIG))
    r = subprocess.run([PY, "-m", "pipeline.cli", "detect", pair["reference"], pair["rescan"], "--poses", pair["poses"],
                        "--config", str(cfg), "--out", str(out), "--quiet"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    return out
