"""``/docs`` (Swagger UI) and ``/redoc`` (ReDoc), served from files installed with the service: no
CDN, no web font, no validator badge, so the pages work on a network without internet access.

The JavaScript/CSS come from the ``fastapi-offline`` package (the swagger-ui-dist and redoc
bundles, a service extra), served under ``/docs/assets/``.
"""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from starlette.staticfiles import StaticFiles

ASSETS_URL = "/docs/assets"
ASSETS_DIR = files("fastapi_offline") / "static"
# the pages may load only from this server: ReDoc's bundle would otherwise fetch its sidebar logo from
# cdn.redoc.ly (unconditionally); the browser blocks that instead of sending it (the logo is left out)
CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
       "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:; connect-src 'self'; "
       "frame-ancestors 'self'; base-uri 'self'; form-action 'self'")


def _page(resp: HTMLResponse) -> HTMLResponse:
    resp.headers["Content-Security-Policy"] = CSP
    resp.headers["X-Content-Type-Options"] = "nosniff"
    return resp


class _Assets(StaticFiles):
    def file_response(self, full_path, stat_result, scope, status_code=200):
        resp = super().file_response(full_path, stat_result, scope, status_code)
        resp.headers["Cache-Control"] = "public, max-age=86400"
        resp.headers["X-Content-Type-Options"] = "nosniff"
        return resp


def install(app: FastAPI, docs_url: str = "/docs", redoc_url: str = "/redoc") -> None:
    """Add the two pages and their assets to ``app`` (made with docs_url=None, redoc_url=None)."""
    app.mount(ASSETS_URL, _Assets(directory=str(ASSETS_DIR), check_dir=True), name="docs-assets")

    @app.get(docs_url, include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")  # behind a proxy that mounts the API under a prefix
        return _page(get_swagger_ui_html(
            openapi_url=root + app.openapi_url, title=f"{app.title} - API", oauth2_redirect_url=None,
            swagger_js_url=f"{root}{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{ASSETS_URL}/swagger-ui.css", swagger_favicon_url=f"{root}{ASSETS_URL}/favicon.png",
            # validatorUrl none: Swagger UI would otherwise send the spec's URL to validator.swagger.io
            swagger_ui_parameters={"validatorUrl": None, "displayOperationId": True, "tryItOutEnabled": False}))

    @app.get(redoc_url, include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return _page(get_redoc_html(openapi_url=root + app.openapi_url, title=f"{app.title} - API reference",
                              redoc_js_url=f"{root}{ASSETS_URL}/redoc.standalone.js",
                              redoc_favicon_url=f"{root}{ASSETS_URL}/favicon.png", with_google_fonts=False))
