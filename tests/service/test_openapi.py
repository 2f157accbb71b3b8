"""The checked-in contract: openapi/openapi.json equals the app's schema, and the live server
(uvicorn subprocess, real Redis, SQLite) honours it under Schemathesis (bounded)."""

from __future__ import annotations

import json

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from svc_harness import ROOT

SPEC = ROOT / "openapi" / "openapi.json"


def test_checked_in_openapi_matches_the_app():
    from service.openapi import current_schema, dumps

    current = dumps(current_schema())
    assert SPEC.read_text() == current, (
        "openapi/openapi.json drifted from the app; regenerate: python -m service.openapi > openapi/openapi.json")


def test_every_error_response_is_problem_json():
    spec = json.loads(SPEC.read_text())
    for path, item in spec["paths"].items():
        for method, op in item.items():
            for code, resp in op["responses"].items():
                if code[0] in "45":
                    assert list(resp["content"]) == ["application/problem+json"], (method, path, code)


@pytest.fixture(scope="module")
def live(deployment_factory):
    d = deployment_factory("sqlite", OCM_MAX_UPLOAD_BYTES=1 << 20)
    d.start_api()
    d.key = d.new_key("fuzz")
    return d


schema = schemathesis.openapi.from_path(SPEC)


@schema.parametrize()
@settings(max_examples=6, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
@pytest.mark.timeout(120)
def test_api_honours_its_schema(case, live):
    headers = {"Authorization": f"Bearer {live.key}"}
    # positive_data_acceptance is left out: a schema-valid request can rightly be refused for what
    # a schema cannot say (random bytes that are not geometry: 415; a well-formed but unknown cursor: 400)
    case.call_and_validate(base_url=live.base_url, headers=headers,
                           excluded_checks=[schemathesis.checks.positive_data_acceptance])
