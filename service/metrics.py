"""Prometheus metrics: request counts and latencies, submissions, jobs per status, queue depth."""

from __future__ import annotations

import logging
import os
import time

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from starlette.middleware.base import BaseHTTPMiddleware
from starlette.requests import Request

log = logging.getLogger("ocm.service")


class _StateCollector:
    def __init__(self, settings):
        self.settings = settings

    def describe(self):
        return []

    def collect(self):
        from service import jobstore
        from service.queue import broker_ping

        jobs = GaugeMetricFamily("ocm_jobs", "Jobs in the store by status.", labels=["status"])
        try:
            counts = jobstore.counts_by_status(self.settings.db_url)
            for st in ("queued", "running", "succeeded", "failed", "cancelled"):
                jobs.add_metric([st], counts.get(st, 0))
        except Exception:  # metrics must not fail the scrape
            log.warning("metrics: database unavailable")
        yield jobs
        orphaned = GaugeMetricFamily("ocm_jobs_orphaned", "Running jobs whose worker has sent no heartbeat for "
                                     "OCM_HEARTBEAT_TIMEOUT_S (the reconciler queues them again).")
        try:
            orphaned.add_metric([], orphaned_gauge_value(self.settings))
        except Exception:
            log.warning("metrics: database unavailable")
        yield orphaned
        depth = GaugeMetricFamily("ocm_queue_depth", "Messages waiting in the broker queue.")
        try:
            n = broker_ping(self.settings.broker_url, self.settings.queue)
            if n is not None:
                depth.add_metric([], n)
        except Exception:
            log.warning("metrics: broker unavailable")
        yield depth


def orphaned_gauge_value(settings) -> int:
    from service import jobstore

    return jobstore.count_orphaned(settings.db_url, settings.heartbeat_timeout_s)


class Metrics:
    """Per-process counters; with PROMETHEUS_MULTIPROC_DIR set (``ocm serve --workers N`` sets it)
    they are written to files there and every scrape sums all processes."""

    def __init__(self, settings):
        self.registry = CollectorRegistry()
        self.scrape_registry = self.registry
        if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            from prometheus_client import multiprocess

            self.scrape_registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(self.scrape_registry)
        self.requests = Counter("ocm_http_requests_total", "HTTP requests.", ["method", "route", "status"],
                                registry=self.registry)
        self.latency = Histogram("ocm_http_request_duration_seconds", "HTTP request latency.", ["method", "route"],
                                 registry=self.registry)
        self.submitted = Counter("ocm_jobs_submitted_total", "Jobs accepted.", registry=self.registry)
        self.upload_bytes = Counter("ocm_upload_bytes_total", "Bytes of accepted uploads.", registry=self.registry)
        self.scrape_registry.register(_StateCollector(settings))


class MetricsMiddleware(BaseHTTPMiddleware):
    async def dispatch(self, request: Request, call_next):
        t0 = time.perf_counter()
        status = 500
        try:
            response = await call_next(request)
            status = response.status_code
            return response
        finally:
            route = request.scope.get("route")
            name = getattr(route, "path", "unmatched")
            m: Metrics = request.app.state.metrics
            dt = time.perf_counter() - t0
            m.requests.labels(request.method, name, str(status)).inc()
            m.latency.labels(request.method, name).observe(dt)
            if name != "/metrics":
                logging.getLogger("ocm.access").info(
                    "%s %s %s", request.method, request.url.path, status,
                    extra={"method": request.method, "path": request.url.path, "status_code": status,
                           "duration_ms": round(dt * 1000, 1), "job_id": request.path_params.get("job_id"),
                           "tenant": getattr(request.state, "tenant", None)})
