"""The FastAPI application: ``uvicorn service.app:create_app --factory``."""

from __future__ import annotations

from fastapi import FastAPI

from service import docs, problems
from service.db import migrate
from service.logs import setup_logging
from service.metrics import Metrics, MetricsMiddleware
from service.openapi import check_operation_ids, operation_id
from service.routers import health, jobs, scenes, views
from service.settings import Settings, get_settings
from service.storage import Storage

DESCRIPTION = """3D scene change detection ("Objects Can Move", Adam et al., ECCV 2022) as a job queue.

Submit a reference scan and a rescan; a worker finds the objects that moved, appeared,
disappeared or changed, and the result folder is served back. Authenticate with
`Authorization: Bearer KEY`. Errors are `application/problem+json` (RFC 9457).
"""


def create_app(settings: Settings | None = None, migrate_db: bool = True) -> FastAPI:
    settings = settings or get_settings()
    setup_logging(settings.log_level, settings.log_json)
    app = FastAPI(title="Objects Can Move", version="1.0.0", description=DESCRIPTION,
                  openapi_url="/openapi.json", docs_url=None, redoc_url=None,  # docs.install: no CDN
                  generate_unique_id_function=operation_id)
    app.state.settings = settings
    app.state.storage = Storage(settings.data_dir)
    app.state.metrics = Metrics(settings)
    app.state.uploads_in_flight = 0
    if migrate_db:
        app.state.storage.ensure()
        app.state.storage.remove_dead_uploads()  # left by a crashed API process on this host
        migrate(settings.db_url)
    problems.install(app)
    app.add_middleware(MetricsMiddleware)
    app.include_router(jobs.router)
    app.include_router(scenes.router)
    app.include_router(health.router)
    docs.install(app)  # /docs and /redoc from installed files
    app.include_router(views.router)   # the browser viewer (HTML shells, previews)
    views.mount_static(app)
    app.openapi = lambda: _openapi(app)
    return app


def _openapi(app: FastAPI) -> dict:
    """FastAPI's schema, with every error response as application/problem+json ProblemDetail."""
    if app.openapi_schema:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    check_operation_ids(schema)
    ref = {"$ref": "#/components/schemas/ProblemDetail"}
    for item in schema["paths"].values():
        for op in item.values():
            for code, resp in op.get("responses", {}).items():
                if code[0] in "45":
                    resp["content"] = {problems.PROBLEM_JSON: {"schema": ref}}
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    comps.update(result_schema_components())  # GET /result's body (served as the file, so not a response_model)
    comps.pop("HTTPValidationError", None)
    comps.pop("ValidationError", None)
    app.openapi_schema = schema
    return schema


def result_schema_components() -> dict:
    """result.json's schema (service.result_schema.ResultV1) as OpenAPI components, the model as ``Result``."""
    from service.result_schema import ResultV1

    js = ResultV1.model_json_schema(ref_template="#/components/schemas/{model}")
    comps = js.pop("$defs", {})
    comps["Result"] = js
    return comps
