"""Write the app's OpenAPI schema: ``python -m service.openapi > openapi/openapi.json``."""

from __future__ import annotations

import json
import sys
import tempfile


def current_schema() -> dict:
    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as d:
        return create_app(Settings(data_dir=d), migrate_db=False).openapi()


def dumps(schema: dict) -> str:
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":
    sys.stdout.write(dumps(current_schema()))
