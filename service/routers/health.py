"""Liveness, readiness (database, broker, storage) and Prometheus metrics."""

from __future__ import annotations

import hmac
import os
import tempfile

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text

from service.db import get_engine
from service.problems import problem_response
from service.queue import broker_ping
from service.schemas import Health, ProblemDetail

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, summary="Liveness", name="get_health")
def healthz() -> Health:
    return Health(status="ok")


def _checks(settings) -> dict[str, str]:
    checks = {}
    try:
        with get_engine(settings.db_url).connect() as c:
            c.execute(text("SELECT 1"))
        checks["database"] = "ok"
    except Exception as e:
        checks["database"] = f"error: {type(e).__name__}"
    try:
        broker_ping(settings.broker_url, settings.queue)
        checks["broker"] = "ok"
    except Exception as e:
        checks["broker"] = f"error: {type(e).__name__}"
    try:
        root = settings.data_dir
        os.makedirs(root, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root, prefix=".ready-"):
            pass
        checks["storage"] = "ok"
    except Exception as e:
        checks["storage"] = f"error: {type(e).__name__}"
    return checks


@router.get("/readyz", response_model=Health, name="get_readiness", summary="Readiness: database, broker and storage answer",
            responses={503: {"model": ProblemDetail, "content": {"application/problem+json": {}}}})
async def readyz(request: Request):
    checks = await run_in_threadpool(_checks, request.app.state.settings)
    if all(v == "ok" for v in checks.values()):
        return JSONResponse({"status": "ok", "checks": checks})
    bad = ", ".join(k for k, v in checks.items() if v != "ok")
    return problem_response(503, f"Not ready: {bad}.", "not_ready", checks=checks)


@router.get("/metrics", name="get_metrics", summary="Prometheus metrics (operators: Authorization: Bearer OCM_METRICS_TOKEN)",
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}},
                       401: {"model": ProblemDetail, "content": {"application/problem+json": {}}},
                       403: {"model": ProblemDetail, "content": {"application/problem+json": {}}}},
            response_class=Response)
async def metrics(request: Request) -> Response:
    token = request.app.state.settings.metrics_token
    if not token:
        return problem_response(403, "Metrics are for operators: set OCM_METRICS_TOKEN and send it as a bearer token.",
                                "metrics_disabled", instance="/metrics")
    given = request.headers.get("authorization", "")
    scheme, _, value = given.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token.encode()):
        return problem_response(401, "Missing or wrong metrics token.", "unauthorized",
                                {"WWW-Authenticate": 'Bearer realm="ocm-metrics"'}, instance="/metrics")
    data = await run_in_threadpool(generate_latest, request.app.state.metrics.scrape_registry)
    return Response(data, media_type=CONTENT_TYPE_LATEST)
