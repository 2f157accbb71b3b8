"""The checked-in contract: openapi/openapi.json equals the app's schema, and the live server
(uvicorn subprocess, real Redis, SQLite; a real worker for the succeeded job) honours it under
`schemathesis run --checks all` (bounded: a fixed seed and number of examples)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from svc_harness import ROOT, submit, wait_final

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


# the operations this contract covers (the jobs API and operations; an operation's name is "METHOD
# /path"); other routers join here once their operations pass the same run
COVERED = r"^(GET|POST|DELETE) /(v1/jobs|healthz|readyz|metrics)"
ST_CONFIG = ROOT / "tests" / "service" / "schemathesis.toml"
SCHEMATHESIS = Path(sys.executable).parent / "schemathesis"


def run_schemathesis(base_url: str, key: str, tmp: Path, config: Path = ST_CONFIG, max_examples: int = 25,
                     covered: str = COVERED) -> str:
    """`schemathesis run --checks all` against the live server (all phases: examples, coverage, fuzzing,
    stateful); returns its report, asserting it found nothing."""
    assert SCHEMATHESIS.exists(), f"{SCHEMATHESIS} is missing: `make install` installs the test extra"
    args = [str(SCHEMATHESIS), "--config-file", str(config), "run", str(SPEC), "--url", base_url,
            "-H", f"Authorization: Bearer {key}", "--checks", "all", "--max-examples", str(max_examples),
            "--seed", "2024", "--no-color", "--request-timeout", "30", "--max-failures", "20",
            "--include-name-regex", covered]
    r = subprocess.run(args, capture_output=True, text=True, timeout=540, cwd=tmp,
                       env={**os.environ, "SCHEMATHESIS_HOOKS": ""})
    report = r.stdout + r.stderr
    assert r.returncode == 0, report[-12000:]
    assert "Failures:" not in report and " passed" in report, report[-6000:]
    return report


@pytest.fixture(scope="module")
def live(deployment_factory):
    d = deployment_factory("sqlite", OCM_MAX_UPLOAD_BYTES=1 << 20)
    d.start_api()
    d.key = d.new_key("fuzz")
    return d


@pytest.mark.timeout(600)
def test_schemathesis_checks_all_is_clean(live, tmp_path):
    """Every operation: status codes, content types, headers and bodies as declared, negative data refused
    (4xx), schema-valid data accepted, auth enforced, unsupported methods 405."""
    run_schemathesis(live.base_url, live.key, tmp_path)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_schemathesis_on_a_succeeded_job(deployment_factory, pair, tmp_path):
    """The read operations of a real succeeded job (result.json against the Result schema, the file
    listing, files, the archive, the event stream against its itemSchema) under the same checks."""
    d = deployment_factory("sqlite")
    d.start_api()
    d.start_worker(concurrency=1)
    key = d.new_key("fuzz-done")
    with d.client(key) as c:
        r = submit(c, pair)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        assert wait_final(c, jid)["status"] == "succeeded"
    config = tmp_path / "schemathesis.toml"
    config.write_text(ST_CONFIG.read_text() + f'''
[[operations]]
include-path-regex = "^/v1/jobs/[{{]job_id[}}]"
parameters = {{ job_id = "{jid}", path = "changes.ply" }}
''')
    report = run_schemathesis(d.base_url, key, tmp_path, config=config, max_examples=10,
                              covered=COVERED.replace("(GET|POST|DELETE)", "GET"))
    selected = int(re.search(r"Selected: (\d+)/", report).group(1))
    assert selected >= 10 and f"Tested: {selected}" in report, report[-3000:]  # /v1/jobs' GETs (7+) and 3 more
    with d.client(key) as c:  # the job is still there, and whole
        assert c.get(f"/v1/jobs/{jid}/result").status_code == 200
