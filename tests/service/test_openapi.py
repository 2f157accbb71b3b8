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

from svc_harness import FAST_CONFIG, ROOT, submit, wait_final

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


# the operations this contract covers (the jobs and scenes APIs and operations; an operation's name is
# "METHOD /path"); other routers join here once their operations pass the same run
COVERED = r"^(GET|POST|DELETE) /(v1/jobs|v1/scenes|healthz|readyz|metrics)"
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


def _scene(c, pair) -> str:
    with open(pair["reference"], "rb") as fh:
        r = c.post("/v1/scenes", files={"reference": ("reference.ply", fh)}, data={"label": "fuzz/room"})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.mark.timeout(600)
def test_schemathesis_checks_all_is_clean(live, pair, tmp_path):
    """Every operation: status codes, content types, headers and bodies as declared, negative data refused
    (4xx), schema-valid data accepted, auth enforced, unsupported methods 405. The scene operations run
    on real scenes (a generated id is only ever 404): one for those that read it or post to it, another
    for DELETE."""
    with live.client(live.key) as c:
        kept, deleted = _scene(c, pair), _scene(c, pair)
    config = tmp_path / "schemathesis.toml"
    config.write_text(ST_CONFIG.read_text() + f'''
[[operations]]
include-name-regex = "^(GET|POST) /v1/scenes/[{{]scene_id[}}]"
parameters = {{ scene_id = "{kept}" }}

[[operations]]
include-name = "DELETE /v1/scenes/{{scene_id}}"
parameters = {{ scene_id = "{deleted}" }}
''')
    report = run_schemathesis(live.base_url, live.key, tmp_path, config=config)
    spec = json.loads(SPEC.read_text())
    ops = [f"{m.upper()} {p}" for p, item in spec["paths"].items() for m in item]
    covered = [o for o in ops if re.match(COVERED, o)]
    scenes = [o for o in ops if o.split()[1].startswith("/v1/scenes")]
    assert len(scenes) >= 9 and set(scenes) <= set(covered), (scenes, covered)   # every scenes operation
    assert f"Selected: {len(covered)}/" in report and f"Tested: {len(covered)}" in report, report[-3000:]
    with live.client(live.key) as c:  # the run deleted the one scene and left the other whole
        assert c.get(f"/v1/scenes/{deleted}").status_code == 404
        r = c.get(f"/v1/scenes/{kept}")
        assert r.status_code == 200 and r.json()["reference"]["visit"] == 0, r.text


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_schemathesis_on_a_succeeded_job(deployment_factory, pair, tmp_path):
    """The read operations of a real succeeded job (result.json against the Result schema, the file
    listing, files, the viewer's previews, the archive, the event stream against its itemSchema) and of a
    scene with a succeeded revisit (its history, tracked objects and one of them) under the same checks."""
    d = deployment_factory("sqlite")
    d.start_api()
    d.start_worker(concurrency=1)
    key = d.new_key("fuzz-done")
    with d.client(key) as c:
        r = submit(c, pair)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        with open(pair["reference"], "rb") as ref, open(pair["poses"], "rb") as poses:
            r = c.post("/v1/scenes", files={"reference": ("reference.ply", ref), "poses": ("poses.json", poses)})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        with open(pair["rescan"], "rb") as fh:
            r = c.post(f"/v1/scenes/{sid}/revisits", files={"rescan": ("rescan.ply", fh)},
                       data={"config": json.dumps(FAST_CONFIG)})
        assert r.status_code == 202, r.text
        assert wait_final(c, jid)["status"] == "succeeded"
        assert wait_final(c, r.json()["id"])["status"] == "succeeded"
        tracked = c.get(f"/v1/scenes/{sid}/objects").json()["items"]
        assert tracked, "the revisit tracked no object"
    config = tmp_path / "schemathesis.toml"
    config.write_text(ST_CONFIG.read_text() + f'''
[[operations]]
include-path-regex = "^/v1/jobs/[{{]job_id[}}]"
parameters = {{ job_id = "{jid}", path = "changes.ply" }}

[[operations]]
include-path-regex = "^/v1/scenes/[{{]scene_id[}}]"
parameters = {{ scene_id = "{sid}", object_id = {tracked[0]["id"]} }}
''')
    report = run_schemathesis(d.base_url, key, tmp_path, config=config, max_examples=10,
                              covered=COVERED.replace("(GET|POST|DELETE)", "GET"))
    selected = int(re.search(r"Selected: (\d+)/", report).group(1))
    # /v1/jobs' GETs (8+), /v1/scenes' (5+) and 3 more
    assert selected >= 16 and f"Tested: {selected}" in report, report[-3000:]
    with d.client(key) as c:  # the job and the scene are still there, and whole
        assert c.get(f"/v1/jobs/{jid}/result").status_code == 200
        assert c.get(f"/v1/scenes/{sid}/objects").json()["items"] == tracked
