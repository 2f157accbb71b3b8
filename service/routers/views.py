"""The browser viewer: the job list page, a job's 3D view, a scene's revisits on a timeline,
their static files, and the decimated preview point files the view draws the scans from.

The HTML shells hold no data and are served without the API key; the pages' scripts send the
key (entered once, kept in the tab's session storage) in the ``Authorization`` header of every
data request, so each tenant sees only its jobs. three.js is vendored under
``service/static/vendor/`` (no CDN, no build step) and served with a year-long immutable cache
header (the folder name carries its version)."""

from __future__ import annotations

import base64
import hashlib
import re
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Path as PathParam, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from starlette.staticfiles import StaticFiles

from service.auth import Caller, current_caller
from service.problems import Problem
from service.routers.jobs import _BINARY, _RANGE_DOC, JobId, _file, _file_responses, _succeeded

STATIC = Path(__file__).resolve().parent.parent / "static"
THREE_DIR = "vendor/three-0.187.0"
STATIC_URL = "/v1/view/static"
IMMUTABLE = "public, max-age=31536000, immutable"

router = APIRouter()
SceneId = Annotated[str, PathParam(pattern=r"^[0-9a-f]{32}$", description="Scene id (32 hex digits).")]


class Static(StaticFiles):
    """The viewer's files: vendored libraries cached for a year (versioned folder), the pages'
    own scripts revalidated each time (ETag / Last-Modified, 304)."""

    def file_response(self, full_path, stat_result, scope, status_code=200):
        resp = super().file_response(full_path, stat_result, scope, status_code)
        vendored = Path(full_path).resolve().is_relative_to(STATIC / "vendor")
        resp.headers["Cache-Control"] = IMMUTABLE if vendored else "no-cache"
        resp.headers["X-Content-Type-Options"] = "nosniff"
        return resp


def mount_static(app) -> None:
    app.mount(STATIC_URL, Static(directory=STATIC, check_dir=True), name="viewer-static")


@lru_cache(maxsize=None)
def _page(name: str) -> tuple[bytes, str]:
    """A page's HTML and its Content-Security-Policy (only this origin; the inline import map by hash)."""
    html = (STATIC / "viewer" / name).read_text()
    html = html.replace("{{static}}", STATIC_URL).replace("{{three}}", f"{STATIC_URL}/{THREE_DIR}")
    hashes = " ".join(f"'sha256-{base64.b64encode(hashlib.sha256(m.encode()).digest()).decode()}'"
                      for m in re.findall(r"<script type=\"importmap\">(.*?)</script>", html, re.S))
    csp = ("default-src 'none'; script-src 'self' " + hashes + "; style-src 'self'; img-src 'self' data: blob:; "
           "connect-src 'self'; frame-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'self'")
    return html.encode(), csp


def _html(name: str) -> HTMLResponse:
    body, csp = _page(name)
    return HTMLResponse(body, headers={"Cache-Control": "no-cache", "Content-Security-Policy": csp,
                                       "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer"})


@router.get("/", include_in_schema=False)
def root() -> RedirectResponse:
    """The service's root opens the job list."""
    return RedirectResponse("/v1/view", status_code=307)


@router.get("/v1/view", response_class=HTMLResponse, include_in_schema=False)
def view_jobs_page() -> HTMLResponse:
    """The job list page (HTML shell; its script lists the caller's jobs with the API key)."""
    return _html("jobs.html")


@router.get("/v1/jobs/{job_id}/view", response_class=HTMLResponse, include_in_schema=False)
def view_job_page(job_id: JobId) -> HTMLResponse:
    """A job's 3D view (HTML shell; an unknown or another tenant's job is shown as the API's 404)."""
    return _html("job.html")


@router.get("/v1/scenes/{scene_id}/view", response_class=HTMLResponse, include_in_schema=False)
def view_scene_page(scene_id: SceneId) -> HTMLResponse:
    """A scene's revisits on a timeline, the selected one's 3D view, its tracked objects (HTML shell)."""
    return _html("scene.html")


@router.get("/v1/jobs/{job_id}/preview/{side}", tags=["jobs"], response_class=Response,
            summary="The viewer's decimated preview of one scan (PLY; 404 preview_missing for older jobs)",
            description="The side's static working points (the changed objects' points left out), at most "
                        "`OCM_PREVIEW_POINTS` (200000), grey, as binary little-endian PLY (float x y z, uchar "
                        "red green blue), in the reference's frame. Written by the worker when the job succeeds. "
                        "409 until the job has succeeded. " + _RANGE_DOC,
            responses=_file_responses({"application/octet-stream": _BINARY}, {"application/octet-stream": _BINARY}))
def get_job_preview(request: Request, job_id: JobId,
                side: Annotated[Literal["reference", "rescan"], PathParam(description="Which scan.")],
                caller: Annotated[Caller, Depends(current_caller)]):
    _succeeded(request, caller, job_id)
    path = request.app.state.storage.job_dir(job_id) / "preview" / f"{side}.ply"
    if path.is_symlink() or not path.is_file():
        raise Problem(404, f"The job has no {side} preview (it finished before previews were made).",
                      "preview_missing")
    return _file(request, path, "application/octet-stream")
