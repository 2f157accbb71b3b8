"""The OpenAPI contract: readable operation ids, and ``python -m service.openapi > openapi/openapi.json``.

Operation ids are the routes' names (FastAPI: the endpoint function's name, or ``name=`` on the
route decorator), so generated clients get ``submit_job``/``get_result`` rather than
``get_result_v1_jobs_job_id_result_get``. Name an endpoint verb_noun after its resource
(``list_scenes``, ``get_scene_view``); :func:`check_operation_ids` refuses duplicates when the
schema is built (a test builds it), so two routers cannot silently shadow each other's client names.
"""

from __future__ import annotations

import json
import re
import sys
import tempfile

_IDENT = re.compile(r"^[a-z][a-z0-9_]*$")


def operation_id(route) -> str:
    """FastAPI's ``generate_unique_id_function``: the route's name (a snake_case identifier)."""
    return route.name


def check_operation_ids(schema: dict) -> None:
    """Every operation id is a snake_case identifier and unique across the schema; else ValueError."""
    seen: dict[str, str] = {}
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            oid = op.get("operationId")
            where = f"{method.upper()} {path}"
            if not oid or not _IDENT.match(oid):
                raise ValueError(f"{where}: operation id {oid!r} is not a snake_case name (name the endpoint)")
            if oid in seen:
                raise ValueError(f"operation id {oid!r} is used by both {seen[oid]} and {where}")
            seen[oid] = where


def current_schema() -> dict:
    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as d:
        return create_app(Settings(data_dir=d), migrate_db=False).openapi()


def _ordered(value, key: str | None = None):
    """Keys sorted (a stable file), except a ``content`` map's media types: their declared order is
    meaningful (a client generator takes the first it supports, e.g. octet-stream before json)."""
    if isinstance(value, dict):
        items = value.items() if key == "content" else sorted(value.items())
        return {k: _ordered(v, k) for k, v in items}
    if isinstance(value, list):
        return [_ordered(v) for v in value]
    return value


def dumps(schema: dict) -> str:
    return json.dumps(_ordered(schema), indent=2) + "\n"


if __name__ == "__main__":
    sys.stdout.write(dumps(current_schema()))
