"""Screenshots of the browser viewer for the docs: ``python scripts/viewer_screenshots.py [SAMPLE_DIR]``.

Runs SAMPLE_DIR (default ``sample``, what ``make demo`` generates: reference.ply, rescan.ply,
poses.json) through the service (starts Redis if none answers, a worker and the API, on a
private queue; stops them after), opens the job in the viewer and the job list in headless
Chromium (tests/browser.py: Debian's chromium, WebGL by SwiftShader; every request not to the
service is refused) and writes ``docs/img/viewer.png`` (the job, its first moved object
selected), ``docs/img/viewer-stood.png`` (the moved objects where they stood),
``docs/img/viewer-scene.png`` (a scene of the sample's reference with its rescan as visit 1) and
``docs/img/viewer-jobs.png`` (the job list). Options: --out DIR, --config FILE.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT / "tests"))


def submit_and_wait(base_url: str, key: str, sample: Path, label: str, config: str | None = None,
                    timeout: float = 1800) -> dict:
    """Submit the pair in SAMPLE over HTTP, follow the job's events until it ends; the final job."""
    import httpx

    with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {key}"}, timeout=120) as c:
        files = {n: open(sample / f"{n}.{ext}", "rb") for n, ext in (("reference", "ply"), ("rescan", "ply"),
                                                                    ("poses", "json"))
                 if (sample / f"{n}.{ext}").is_file()}
        try:
            r = c.post("/v1/jobs", files=files, data={"label": label, **({"config": config} if config else {})})
        finally:
            for fh in files.values():
                fh.close()
        r.raise_for_status()
        job = r.json()
        with c.stream("GET", f"/v1/jobs/{job['id']}/events", timeout=timeout) as s:
            for line in s.iter_lines():
                if line.startswith("data:"):
                    job = json.loads(line[5:])
        return job


def make_scene(base_url: str, key: str, sample: Path, label: str, timeout: float = 1800) -> str | None:
    """A scene of the sample's reference (and poses) with its rescan as visit 1; the scene's id
    once the visit has succeeded (None if it did not)."""
    import httpx

    with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {key}"}, timeout=120) as c:
        files = {"reference": open(sample / "reference.ply", "rb")}
        if (sample / "poses.json").is_file():
            files["poses"] = open(sample / "poses.json", "rb")
        try:
            r = c.post("/v1/scenes", files=files, data={"label": label})
        finally:
            for fh in files.values():
                fh.close()
        r.raise_for_status()
        sid = r.json()["id"]
        with open(sample / "rescan.ply", "rb") as fh:
            r = c.post(f"/v1/scenes/{sid}/revisits", files={"rescan": fh}, data={"label": f"{label} visit 1"})
        r.raise_for_status()
        jid = r.json()["id"]
        deadline = time.time() + timeout
        while time.time() < deadline:
            job = c.get(f"/v1/jobs/{jid}").json()
            if job["status"] in ("succeeded", "failed", "cancelled"):
                return sid if job["status"] == "succeeded" else None
            time.sleep(1)
    return None


def open_browser(playwright, base_url: str, key: str, viewport=(1400, 860)):
    """A Chromium context that holds the key in session storage (as the page's key form does) and
    refuses every request not to ``base_url``; returns (browser, context, refused URLs)."""
    from browser import LAUNCH_ARGS, chromium_path

    b = playwright.chromium.launch(executable_path=chromium_path(), args=LAUNCH_ARGS, headless=True)
    ctx = b.new_context(viewport={"width": viewport[0], "height": viewport[1]})
    refused: list[str] = []

    def route(r):
        if r.request.url.startswith(base_url + "/"):
            r.continue_()
        else:
            refused.append(r.request.url)
            r.abort()

    ctx.route("**/*", route)
    ctx.add_init_script(f"sessionStorage.setItem('ocm.apiKey', {json.dumps(key)})")
    return b, ctx, refused


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sample_dir", nargs="?", default=str(ROOT / "sample"))
    p.add_argument("--out", default=str(ROOT / "docs" / "img"))
    p.add_argument("--config", help="pipeline config JSON file")
    args = p.parse_args(argv)
    sample = Path(args.sample_dir)
    for name in ("reference.ply", "rescan.ply"):
        if not (sample / name).is_file():
            print(f"viewer_screenshots: {sample / name} is missing (make demo, or ocm synth --out {sample})",
                  file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OCM_QUEUE", f"ocm-shots-{uuid.uuid4().hex[:8]}")
    from playwright.sync_api import sync_playwright
    from service_stack import Stack

    with Stack(concurrency=1) as stack:
        key = stack.new_key("demo")
        t0 = time.time()
        job = submit_and_wait(stack.base_url, key, sample, f"demo/{sample.name}",
                              Path(args.config).read_text() if args.config else None)
        if job["status"] != "succeeded":
            print(f"viewer_screenshots: the job {job['status']}: {job.get('error')}", file=sys.stderr)
            return 1
        print(f"job {job['id']} succeeded in {time.time() - t0:.1f} s: {job['summary']}", file=sys.stderr)
        scene_id = make_scene(stack.base_url, key, sample, f"demo/{sample.name}")
        with sync_playwright() as pw:
            b, ctx, refused = open_browser(pw, stack.base_url, key)
            try:
                page = ctx.new_page()
                errors: list[str] = []
                page.on("console", lambda m: m.type == "error" and errors.append(m.text))
                page.on("pageerror", lambda e: errors.append(str(e)))
                import httpx

                result = httpx.get(f"{stack.base_url}/v1/jobs/{job['id']}/result",
                                   headers={"Authorization": f"Bearer {key}"}).json()
                moved = [o["id"] for o in result["objects"] if o["change"] == "moved"]
                frag = f"#object={moved[0]}" if moved else ""
                page.goto(f"{stack.base_url}/v1/jobs/{job['id']}/view{frag}")
                page.wait_for_selector("body[data-state=ready]", timeout=120_000)
                page.click("#reset-view")  # the whole room, the selection kept
                page.wait_for_timeout(500)
                page.screenshot(path=str(out / "viewer.png"))
                if moved:
                    page.click("#moved-toggle")
                    page.wait_for_selector("body[data-motion='0']")
                    page.wait_for_timeout(500)
                    page.screenshot(path=str(out / "viewer-stood.png"))
                print(f"viewer ready in {page.locator('body').get_attribute('data-ready-ms')} ms", file=sys.stderr)
                if scene_id:
                    page.goto(f"{stack.base_url}/v1/scenes/{scene_id}/view")
                    page.wait_for_selector("body[data-state=ready]")
                    page.frame_locator("#visit-view").locator("body[data-state=ready]").wait_for(timeout=120_000)
                    page.wait_for_timeout(500)
                    page.screenshot(path=str(out / "viewer-scene.png"))
                page.goto(f"{stack.base_url}/v1/view")
                page.wait_for_selector("body[data-state=ready]")
                page.wait_for_selector("#scenes:not([hidden])" if scene_id else "#jobs")
                page.set_viewport_size({"width": 1400, "height": 420})
                page.screenshot(path=str(out / "viewer-jobs.png"))
            finally:
                ctx.close()
                b.close()
        if errors or refused:
            print(f"viewer_screenshots: console errors {errors}, refused requests {refused}", file=sys.stderr)
            return 1
    print(f"wrote {out}/viewer.png, viewer-stood.png, viewer-scene.png, viewer-jobs.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
