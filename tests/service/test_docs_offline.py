"""/docs (Swagger UI) and /redoc render every operation in a real headless Chromium with no request
leaving the machine: every request the pages make is routed through Playwright, and any that is
not to the test's own API on 127.0.0.1 is aborted and fails the test.

The pages are also opened under a name that is not a loopback address (``ocm-docs.test``, answered
by the same 127.0.0.1 server through the route): Swagger UI skips its online validator badge only for
localhost, so a page that would call validator.swagger.io on a real host fails here too."""

from __future__ import annotations

from urllib.parse import urlsplit

import httpx
import pytest

ALIAS = "http://ocm-docs.test"


@pytest.fixture(scope="module")
def api(deployment_factory):
    d = deployment_factory("sqlite")
    d.start_api()
    spec = httpx.get(d.base_url + "/openapi.json", timeout=30).json()
    d.operations = {op["operationId"] for item in spec["paths"].values() for op in item.values()}
    assert {"submit_job", "get_result", "job_events", "get_health"} <= d.operations
    return d


def _open(browser, api, path: str, via_alias: bool):
    """A page on ``path`` with every request routed: the API's own are served, any other aborted and kept."""
    ctx = browser.new_context()
    seen, foreign = [], []
    base = urlsplit(api.base_url)

    def route(r):
        url = urlsplit(r.request.url)
        seen.append(r.request.url)
        if via_alias and f"{url.scheme}://{url.netloc}" == ALIAS:
            own = r.request.url.replace(ALIAS, api.base_url, 1)
            r.fulfill(response=r.fetch(url=own))
        elif not via_alias and (url.scheme, url.hostname, url.port) == (base.scheme, "127.0.0.1", base.port):
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort()

    ctx.route("**/*", route)
    page = ctx.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" and "redocly logo" not in m.text
            and "cdn.redoc.ly" not in m.text else None)
    page.goto((ALIAS if via_alias else api.base_url) + path, wait_until="load")
    return ctx, page, seen, foreign, errors


@pytest.mark.timeout(180)
@pytest.mark.parametrize("via_alias", [False, True], ids=["127.0.0.1", "named-host"])
def test_swagger_ui_renders_every_operation_offline(browser, api, via_alias):
    ctx, page, seen, foreign, errors = _open(browser, api, "/docs", via_alias)
    try:
        page.wait_for_selector(".opblock-summary-operation-id", timeout=60_000)
        page.wait_for_function(f"document.querySelectorAll('.opblock').length >= {len(api.operations)}",
                               timeout=60_000)
        shown = set(page.locator(".opblock-summary-operation-id").all_inner_texts())
        assert shown == api.operations
        assert "Objects Can Move" in page.locator(".info .title").inner_text()
        page.wait_for_load_state("networkidle")
    finally:
        ctx.close()
    assert any(u.endswith("/docs/assets/swagger-ui-bundle.js") for u in seen), seen
    assert any(u.endswith("/openapi.json") for u in seen), seen
    assert foreign == [], f"requests that would leave the machine: {foreign}"
    assert errors == []


@pytest.mark.timeout(180)
@pytest.mark.parametrize("via_alias", [False, True], ids=["127.0.0.1", "named-host"])
def test_redoc_renders_every_operation_offline(browser, api, via_alias):
    ctx, page, seen, foreign, errors = _open(browser, api, "/redoc", via_alias)
    try:
        page.wait_for_selector("[data-section-id*='/operation/']", state="attached", timeout=60_000)
        sections = page.eval_on_selector_all("[data-section-id*='/operation/']",
                                             "els => els.map(e => e.getAttribute('data-section-id'))")
        shown = {s.rsplit("/operation/", 1)[1] for s in sections}
        assert shown == api.operations
        assert page.get_by_text("Submit a job").count() >= 1
        page.wait_for_load_state("networkidle")
    finally:
        ctx.close()
    assert any(u.endswith("/docs/assets/redoc.standalone.js") for u in seen), seen
    assert foreign == [], f"requests that would leave the machine: {foreign}"
    assert errors == []
