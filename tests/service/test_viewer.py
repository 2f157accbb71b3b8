"""The browser viewer in a real headless Chromium (Debian's chromium driven by Playwright; WebGL
by SwiftShader) against a real service: uvicorn, a Celery worker running the real pipeline on a
small synthetic pair, Redis, SQLite. Every request the pages make is routed: one that is not to
this test's own 127.0.0.1 server fails the test."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image
from plyfile import PlyData

from svc_harness import submit, wait_final

PREVIEW_POINTS = 4000  # below the pair's static points: the preview is decimated


@pytest.fixture(scope="module")
def svc(deployment_factory):
    d = deployment_factory("sqlite", OCM_PREVIEW_POINTS=PREVIEW_POINTS)
    d.start_api()
    d.start_worker(concurrency=1)
    d.key = d.new_key("alice")
    d.other_key = d.new_key("bob")
    return d


@pytest.fixture(scope="module")
def job(svc, pair):
    with svc.client(svc.key) as c:
        r = submit(c, pair, label="viewer/room-1")
        assert r.status_code == 202, r.text
        j = wait_final(c, r.json()["id"])
        assert j["status"] == "succeeded", j
        result = c.get(f"/v1/jobs/{j['id']}/result").json()
    assert any(o["change"] == "moved" for o in result["objects"]), result["objects"]
    return {"id": j["id"], "job": j, "result": result}


class Browsing:
    """A browser context whose every request is checked: only the test's server is reached."""

    def __init__(self, browser, base_url: str):
        self.base = base_url
        self.ctx = browser.new_context(viewport={"width": 1280, "height": 800})
        self.outside: list[str] = []
        self.requests: list = []
        self.errors: list[str] = []

        def route(r):
            if r.request.url.startswith(self.base + "/"):
                r.continue_()
            else:
                self.outside.append(r.request.url)
                r.abort()

        self.ctx.route("**/*", route)
        self.page = self.ctx.new_page()
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.on("request", lambda r: self.requests.append(r))

    def open(self, path: str, key: str | None = None, state: str = "ready"):
        self.page.goto(self.base + path)
        if key is not None:
            self.page.fill("#key-form input[name=key]", key)
            self.page.click("#key-form button[type=submit]")
        self.page.wait_for_selector(f"body[data-state={state}]", timeout=90_000)
        return self.page

    def close(self):
        self.ctx.close()


@pytest.fixture()
def browsing(browser, svc):
    b = Browsing(browser, svc.base_url)
    yield b
    b.close()


def canvas_pixels(page) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(page.locator("#canvas").screenshot())).convert("RGB")).astype(int)


def color_mask(img: np.ndarray, hex_color: str, tol: int = 16) -> np.ndarray:
    rgb = np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)])
    return np.abs(img - rgb).max(axis=2) <= tol


def test_job_view_draws_the_result(browsing, svc, job):
    jid, result = job["id"], job["result"]
    page = browsing.open(f"/v1/jobs/{jid}/view", key=svc.key)
    assert browsing.errors == [], browsing.errors
    assert browsing.outside == [], browsing.outside

    # the key travels only as a header: never in a URL; the HTML shell is fetched without it
    for r in browsing.requests:
        assert svc.key not in r.url
    shell = [r for r in browsing.requests if r.url.endswith(f"/v1/jobs/{jid}/view")]
    assert shell and all("authorization" not in r.headers for r in shell)
    data = [r for r in browsing.requests if "/v1/jobs/" in r.url and not r.url.endswith("/view")]
    assert {r.url.split(jid)[-1] for r in data} >= {"", "/result", "/preview/reference"}
    assert all(r.headers.get("authorization") == f"Bearer {svc.key}" for r in data)

    # the object list is result.json's objects; the legend counts them by change type
    rows = page.locator("#objects li")
    listed = [(int(rows.nth(i).get_attribute("data-id")), rows.nth(i).get_attribute("data-change"),
               rows.nth(i).get_attribute("data-points")) for i in range(rows.count())]
    expected = [(o["id"], o["change"], f"{(o['reference'] or {}).get('num_points', 0)}/"
                                       f"{(o['rescan'] or {}).get('num_points', 0)}") for o in result["objects"]]
    assert listed == expected
    for kind in ("moved", "added", "removed", "changed"):
        li = page.locator(f"#legend li[data-change={kind}]")
        assert li.get_attribute("data-count") == str(sum(o["change"] == kind for o in result["objects"]))
        assert li.locator(".count").inner_text() == str(job["job"]["summary"][kind])

    # the rendered canvas shows each object in its own colour, and the grey scan
    img = canvas_pixels(page)
    colors = {int(rows.nth(i).get_attribute("data-id")): rows.nth(i).get_attribute("data-color")
              for i in range(rows.count())}
    assert len(set(colors.values())) == len(colors)
    for oid, hexc in colors.items():
        assert color_mask(img, hexc).sum() >= 30, (oid, hexc, color_mask(img, hexc).sum())
    grey = (np.ptp(img, axis=2) <= 4) & (img.mean(axis=2) > 120) & (img.mean(axis=2) < 200)
    assert grey.sum() > 2000, grey.sum()

    # moved objects: the toggle carries them back to where they stood (the picture changes there)
    moved = next(o for o in result["objects"] if o["change"] == "moved")
    before = color_mask(img, colors[moved["id"]])
    motion = page.locator(f'#objects li[data-id="{moved["id"]}"] .motion-amount').inner_text()
    t = np.array(moved["transform"])
    c = np.array(moved["reference"]["centroid"])
    metres = np.linalg.norm(t[:3, :3] @ c + t[:3, 3] - c)
    assert motion.startswith(f"{metres:.2f} m, "), motion
    page.click("#moved-toggle")
    page.wait_for_selector("body[data-motion='0']")
    page.wait_for_timeout(300)
    img0 = canvas_pixels(page)
    after = color_mask(img0, colors[moved["id"]])
    assert before.sum() >= 30 and after.sum() >= 30
    shift = np.linalg.norm(np.argwhere(before).mean(axis=0) - np.argwhere(after).mean(axis=0))
    assert shift > 5, shift
    assert (np.abs(img - img0).max(axis=2) > 30).sum() > 200
    page.click("#moved-toggle")
    page.wait_for_selector("body[data-motion='1']")
    # the moved object's points as the rescan saw them, paler, on request
    page.check("#show-observed")
    page.wait_for_timeout(300)
    assert (np.abs(canvas_pixels(page) - img).max(axis=2) > 30).sum() > 100
    page.uncheck("#show-observed")

    # a click on a list row: the object's JSON, links to its files, a deep link
    other = result["objects"][-1]
    page.click(f'#objects li[data-id="{other["id"]}"]')
    page.wait_for_selector("#details:not([hidden])")
    assert json.loads(page.locator("#details .json").inner_text()) == other
    paths = page.locator("#details .files .file")
    assert sorted(paths.nth(i).get_attribute("data-path") for i in range(paths.count())) == sorted(
        other[s]["points"] for s in ("reference", "rescan") if other[s])
    assert page.evaluate("location.hash") == f"#object={other['id']}"
    with page.expect_download() as dl:
        paths.first.click()
    got = open(dl.value.path(), "rb").read()
    with svc.client(svc.key) as c:
        assert got == c.get(f"/v1/jobs/{jid}/files/{paths.first.get_attribute('data-path')}").content

    # a click on the object's points in the scene selects it
    page.wait_for_timeout(300)
    img = canvas_pixels(page)
    ys, xs = np.nonzero(color_mask(img, colors[moved["id"]]))
    k = len(xs) // 2
    box = page.locator("#canvas").bounding_box()
    page.mouse.click(box["x"] + float(xs[k]) + 0.5, box["y"] + float(ys[k]) + 0.5)
    page.wait_for_function(f"location.hash === '#object={moved['id']}'")
    assert json.loads(page.locator("#details .json").inner_text()) == moved

    # top view and reset view redraw the scene
    page.click("#top-view")
    page.wait_for_timeout(300)
    top = canvas_pixels(page)
    page.click("#reset-view")
    page.wait_for_timeout(300)
    assert (np.abs(top - canvas_pixels(page)).max(axis=2) > 30).sum() > 500

    # the deep link opens with its object selected (the key is still in this tab's session)
    page.goto(svc.base_url + "/v1/view")
    page.wait_for_selector("body[data-state=ready]")
    browsing.open(f"/v1/jobs/{jid}/view#object={other['id']}")
    assert page.locator("#objects li.selected").get_attribute("data-id") == str(other["id"])
    assert json.loads(page.locator("#details .json").inner_text()) == other
    assert browsing.errors == [] and browsing.outside == []


def test_a_job_without_previews_draws_its_objects_alone(browsing, svc, pair):
    """Jobs finished before the worker made previews: the viewer says so and draws the objects."""
    import shutil

    with svc.client(svc.key) as c:
        jid = submit(c, pair, label="viewer/old").json()["id"]
        assert wait_final(c, jid)["status"] == "succeeded"
        shutil.rmtree(svc.data_dir / "jobs" / jid / "preview")
        r = c.get(f"/v1/jobs/{jid}/preview/reference")
        assert r.status_code == 404 and r.json()["code"] == "preview_missing"
        n = len(c.get(f"/v1/jobs/{jid}/result").json()["objects"])
    page = browsing.open(f"/v1/jobs/{jid}/view", key=svc.key)
    assert "preview_missing" in page.locator("#notice").inner_text()
    assert page.locator("#objects li").count() == n >= 1
    img = canvas_pixels(page)
    for i in range(n):
        assert color_mask(img, page.locator("#objects li").nth(i).get_attribute("data-color")).sum() >= 30
    assert all("404" in e for e in browsing.errors) and browsing.outside == []


def test_unknown_and_foreign_jobs_give_the_problem_page(browser, svc, job):
    for key, jid in ((svc.key, "0" * 32), (svc.other_key, job["id"])):
        b = Browsing(browser, svc.base_url)
        try:
            page = b.open(f"/v1/jobs/{jid}/view", key=key, state="problem")
            text = page.locator("#problem").inner_text()
            assert "404" in text and "not_found" in text and f"No job {jid}" in text, text
            assert page.locator("#layout").is_hidden()
            # the only console errors are Chromium's lines for the refused request
            assert all("404" in e for e in b.errors), b.errors
            assert b.outside == []
        finally:
            b.close()


def test_a_refused_key_is_asked_again_and_never_kept(browsing, svc, job):
    page = browsing.open("/v1/view", key="ocm_not-a-key", state="loading")
    page.wait_for_selector("#key-form >> text=That key was refused")
    assert page.evaluate("sessionStorage.getItem('ocm.apiKey')") is None
    page.fill("#key-form input[name=key]", svc.key)
    page.click("#key-form button[type=submit]")
    page.wait_for_selector("body[data-state=ready]")
    assert page.locator(f'#jobs tr[data-id="{job["id"]}"]').count() == 1
    assert page.evaluate("sessionStorage.getItem('ocm.apiKey')") == svc.key
    assert page.evaluate("localStorage.length") == 0 and "ocm_" not in page.evaluate("document.cookie")
    # the only console errors are Chromium's lines for the refused request
    assert browsing.errors and all("401" in e for e in browsing.errors), browsing.errors
    page.click("#forget-key")
    page.wait_for_selector("#key-form")
    assert page.evaluate("sessionStorage.getItem('ocm.apiKey')") is None


def test_a_running_job_opens_when_done_and_a_failed_one_shows_its_error(browsing, svc, pair, tmp_path):
    bad = tmp_path / "poses.json"
    bad.write_text(json.dumps({"frames": "nope"}))
    with svc.client(svc.key) as c:
        failed = submit(c, {**pair, "poses": str(bad)}).json()["id"]
        submit(c, pair, label="viewer/ahead")   # the one worker is busy with it while the next waits
        running = submit(c, pair, label="viewer/running").json()["id"]
    page = browsing.open(f"/v1/jobs/{running}/view", key=svc.key, state="progress")
    assert page.locator("#progress").is_visible() and page.locator("#layout").is_hidden()
    page.wait_for_selector("body[data-state=ready]", timeout=180_000)
    assert page.locator("#progress").is_hidden() and page.locator("#objects li").count() >= 1
    assert any(r.url.endswith(f"/v1/jobs/{running}/events") for r in browsing.requests)
    browsing.open(f"/v1/jobs/{failed}/view", state="problem")
    text = page.locator("#problem").inner_text()
    assert "failed" in text and "bad_poses" in text, text
    assert browsing.errors == [] and browsing.outside == []


def test_job_list_page_follows_progress_live(browsing, svc, job, pair):
    page = browsing.open("/v1/view", key=svc.key)
    row = page.locator(f'#jobs tr[data-id="{job["id"]}"]')
    assert row.get_attribute("data-status") == "succeeded"
    assert row.locator(".label").inner_text() == "viewer/room-1"
    s = job["job"]["summary"]
    assert row.locator(".summary").inner_text().startswith(f"{s['objects']} object")
    assert row.locator("a.view-link").get_attribute("href") == f"/v1/jobs/{job['id']}/view"

    page.evaluate("window.__notReloaded = true")
    with svc.client(svc.key) as c:
        r = submit(c, pair, label="viewer/live")
        assert r.status_code == 202, r.text
        new = r.json()["id"]
    page.click("#refresh")
    page.wait_for_selector(f'#jobs tr[data-id="{new}"]')
    page.wait_for_selector(f'#jobs tr[data-id="{new}"][data-status="succeeded"]', timeout=180_000)
    assert page.evaluate("window.__notReloaded") is True
    assert any(r.url.endswith(f"/v1/jobs/{new}/events") for r in browsing.requests)
    assert browsing.errors == [] and browsing.outside == []
    # the viewer link opens the new job
    page.click(f'#jobs tr[data-id="{new}"] a.view-link')
    page.wait_for_selector("body[data-state=ready]", timeout=90_000)
    assert page.locator("#objects li").count() >= 1


def test_pages_and_previews_over_http(svc, job):
    jid = job["id"]
    with svc.client(None) as anon:
        r = anon.get(f"/v1/jobs/{jid}/view")   # the shell holds no data: no key needed
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "connect-src 'self'" in r.headers["content-security-policy"] and jid not in r.text
        assert anon.get("/v1/view").status_code == 200
        root = anon.get("/", follow_redirects=False)
        assert root.status_code == 307 and root.headers["location"] == "/v1/view"
        assert anon.get(f"/v1/scenes/{jid}/view").status_code == 200   # a shell too: the scene is checked by the page
        assert anon.get(f"/v1/jobs/{jid}/preview/reference").status_code == 401
        r = anon.get(f"/v1/jobs/{jid[:-1]}x/view")
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
        # three.js: vendored with its licence, cached for a year; the pages' own scripts revalidated
        lic = anon.get("/v1/view/static/vendor/three-0.187.0/LICENSE")
        assert lic.status_code == 200 and "MIT" in lic.text
        lib = anon.get("/v1/view/static/vendor/three-0.187.0/three.module.js")
        assert lib.status_code == 200 and "immutable" in lib.headers["cache-control"]
        assert "javascript" in lib.headers["content-type"]
        own = anon.get("/v1/view/static/viewer/job.js")
        assert own.headers["cache-control"] == "no-cache"
        assert anon.get("/v1/view/static/viewer/job.js", headers={"If-None-Match": own.headers["etag"]}
                        ).status_code == 304
        missing = anon.get("/v1/view/static/viewer/nope.js")
        assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"
    with svc.client(svc.other_key) as bob:
        assert bob.get(f"/v1/jobs/{jid}/preview/reference").status_code == 404
    with svc.client(svc.key) as c:
        assert c.get(f"/v1/jobs/{jid}/preview/sideways").status_code == 422
        assert c.get(f"/v1/jobs/{'0' * 32}/preview/rescan").status_code == 404
        info = json.loads((svc.data_dir / "jobs" / jid / "preview" / "preview.json").read_text())
        changes = PlyData.read(io.BytesIO(c.get(f"/v1/jobs/{jid}/files/changes.ply").content))["vertex"].data
        for scan, side in enumerate(("reference", "rescan")):
            r = c.get(f"/v1/jobs/{jid}/preview/{side}")
            assert r.status_code == 200 and r.headers["etag"]
            v = PlyData.read(io.BytesIO(r.content))["vertex"].data
            assert [p.name for p in PlyData.read(io.BytesIO(r.content))["vertex"].properties] == [
                "x", "y", "z", "red", "green", "blue"]
            # the side's static points, decimated to the setting; no object's point among them
            mine = changes[changes["scan"] == scan]
            static = mine[mine["object"] == -1]
            assert info["sides"][side] == {"points": len(v), "static_points": len(static),
                                           "working_points": len(mine)}
            assert len(v) == min(PREVIEW_POINTS, len(static)) and len(static) > PREVIEW_POINTS
            key = lambda a: set(map(tuple, np.round(np.stack([a["x"], a["y"], a["z"]], 1), 4)))  # noqa: E731
            pts = key(v)
            assert pts <= key(static) and not pts & key(mine[mine["object"] >= 0])
            assert c.get(f"/v1/jobs/{jid}/preview/{side}", headers={"If-None-Match": r.headers["etag"]}
                         ).status_code == 304
        # beside the result folder, not in it: the result (and its archive) stay what `ocm detect` writes
        assert not (svc.data_dir / "jobs" / jid / "result" / "preview").exists()


def test_scene_view_puts_the_revisits_on_a_timeline(browsing, svc, pair):
    from svc_harness import FAST_CONFIG

    with svc.client(svc.key) as c:
        with open(pair["reference"], "rb") as ref, open(pair["poses"], "rb") as poses:
            r = c.post("/v1/scenes", files={"reference": ("reference.ply", ref), "poses": ("poses.json", poses)},
                       data={"label": "viewer/scene", "config": json.dumps(FAST_CONFIG)})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        jobs = []
        for _ in range(2):
            with open(pair["rescan"], "rb") as fh:
                r = c.post(f"/v1/scenes/{sid}/revisits", files={"rescan": ("rescan.ply", fh)})
            assert r.status_code == 202, r.text
            jobs.append(r.json()["id"])
        for jid in jobs:
            assert wait_final(c, jid)["status"] == "succeeded"
        history = c.get(f"/v1/scenes/{sid}/history").json()["items"]
        tracks = c.get(f"/v1/scenes/{sid}/objects").json()["items"]

    # the job list page lists the scene too, with a link to its timeline
    page = browsing.open("/v1/view", key=svc.key)
    row = page.locator(f'#scenes tr[data-id="{sid}"]')
    row.wait_for()
    assert row.locator(".label").inner_text() == "viewer/scene" and row.locator(".revisits").inner_text() == "2"
    assert page.locator(f'#jobs tr[data-id="{jobs[1]}"] a.scene-link').get_attribute("href") == \
        f"/v1/scenes/{sid}/view#visit=2"
    row.locator("a.scene-view-link").click()
    page.wait_for_selector("body.scene-page[data-state=ready]")
    visits = page.locator("#timeline li.visit")
    assert visits.count() == 3 and visits.first.get_attribute("data-visit") == "0"
    assert [(visits.nth(i).get_attribute("data-visit"), visits.nth(i).get_attribute("data-job"),
             visits.nth(i).get_attribute("data-status")) for i in (1, 2)] == [
        (str(h["visit"]), h["job"]["id"], h["status"]) for h in history]
    # the latest succeeded visit is shown: its job's viewer, framed, with the key of this tab
    assert page.locator("#timeline li.selected").get_attribute("data-visit") == "2"
    frame = page.frame_locator("#visit-view")
    frame.locator("body[data-state=ready]").wait_for(timeout=90_000)
    assert frame.locator("#objects li").count() == history[1]["summary"]["objects"]
    assert page.locator("#tracks li").count() == len(tracks)
    # a tracked object seen at this visit: a click selects it in the framed viewer
    here = page.locator("#tracks li.here").first
    tid = int(here.get_attribute("data-track"))
    state = next(st for st in next(t for t in tracks if t["id"] == tid)["states"]
                 if st["visit"] == 2 and st["source"] == "observed")
    here.click()
    frame.locator(f'#objects li.selected[data-id="{state["object_id"]}"]').wait_for()
    # another visit: its own job in the frame, and a deep link to it
    page.click('#timeline li[data-visit="1"]')
    page.wait_for_function(f"document.querySelector('#visit-view').src.endsWith('/v1/jobs/{jobs[0]}/view')")
    frame.locator("body[data-state=ready]").wait_for(timeout=90_000)
    assert page.evaluate("location.hash") == "#visit=1"
    assert browsing.errors == [] and browsing.outside == []


def test_without_auth_the_pages_need_no_key(browser, deployment_factory):
    d = deployment_factory("sqlite", OCM_AUTH="off")
    d.start_api()
    b = Browsing(browser, d.base_url)
    try:
        b.page.goto(d.base_url + "/v1/view")
        b.page.click("#key-form .no-key")
        b.page.wait_for_selector("body[data-state=ready]")
        assert b.page.locator("#empty").is_visible()
        assert all("authorization" not in r.headers for r in b.requests)
        assert b.errors == [] and b.outside == []
    finally:
        b.close()
