"""A real headless Chromium for the browser tests (Debian's ``chromium`` package, driven by
Playwright through ``executable_path``; no browser download). ``make test`` installs it
(``make install-browser``). WebGL is rendered in software by SwiftShader.

Use the ``browser`` fixture from ``tests/conftest.py``; each test opens its own context."""

from __future__ import annotations

import os
import shutil

CHROMIUM = os.environ.get("OCM_CHROMIUM", "/usr/bin/chromium")
LAUNCH_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--ignore-gpu-blocklist"]


def chromium_path() -> str:
    """The Chromium executable, or a clear failure naming how to install it."""
    path = CHROMIUM if os.path.isabs(CHROMIUM) else shutil.which(CHROMIUM)
    if not path or not os.path.exists(path):
        raise RuntimeError(f"Chromium not found at {CHROMIUM}: run `make install-browser` "
                           "(apt-get install chromium) or set OCM_CHROMIUM")
    return path
