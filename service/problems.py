"""RFC 9457 problem details: every error leaves as ``application/problem+json`` with its real status."""

from __future__ import annotations

import logging
import re
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_JSON = "application/problem+json"
PROBLEM_BASE = "https://objects-can-move.dev/problems/"
log = logging.getLogger("ocm.service")


class Problem(Exception):
    """Raise to answer with a problem document."""

    def __init__(self, status: int, detail: str, code: str | None = None, headers: dict | None = None,
                 title: str | None = None, **extra):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.code = code
        self.headers = headers or {}
        self.title = title or HTTPStatus(status).phrase
        self.extra = extra


def status_code_name(status: int) -> str:
    """The problem code of a bare HTTP status: its phrase in snake_case (404: ``not_found``)."""
    return re.sub(r"[^a-z0-9]+", "_", HTTPStatus(status).phrase.lower()).strip("_")


def problem_response(status: int, detail: str, code: str | None = None, headers: dict | None = None,
                     title: str | None = None, instance: str | None = None, **extra) -> JSONResponse:
    """A problem document; ``type`` is PROBLEM_BASE + ``code`` (the status's name when no code is given)."""
    code = code or status_code_name(status)
    body = {"type": PROBLEM_BASE + code, "title": title or HTTPStatus(status).phrase, "status": status,
            "detail": detail}
    body["code"] = code
    if instance:
        body["instance"] = instance
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


def install(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc.status, exc.detail, exc.code, exc.headers, exc.title,
                                instance=request.url.path, **exc.extra)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:  # Starlette names only the first matching route's methods
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return problem_response(exc.status_code, str(exc.detail), headers=headers or None,
                                instance=request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [{"loc": list(map(str, e.get("loc", ()))), "msg": e.get("msg", ""), "type": e.get("type", "")}
                  for e in exc.errors()]
        return problem_response(422, "The request is not valid.", "validation_error",
                                instance=request.url.path, errors=errors)

    @app.exception_handler(Exception)
    async def _unhandled(request: Request, exc: Exception):
        log.exception("unhandled error on %s", request.url.path)
        return problem_response(500, "Internal server error.", "internal_error", instance=request.url.path)


def _allowed_methods(request: Request) -> list[str]:
    from starlette.routing import Match

    methods: set[str] = set()
    scope = {**request.scope, "method": "GET"}
    for route in request.app.router.routes:
        match, _ = route.matches({**scope, "type": "http"})
        if match in (Match.FULL, Match.PARTIAL) and getattr(route, "methods", None):
            methods |= set(route.methods)
    return sorted(methods)
