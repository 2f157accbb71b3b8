"""Inputs that used to answer 500 (or text/plain, or the wrong status), over real HTTP against a
real API process: long names, deep JSON, long multipart boundaries, Range and conditional GETs,
config bounds, binary PCD, links planted in a result folder, stalled uploads, a crashed API's
staged uploads. Every error is problem+json with a 4xx status and the API goes on serving."""

from __future__ import annotations

import io
import json
import os
import socket
import stat
import subprocess
import time
import zipfile

import httpx
import pytest

from svc_harness import submit

PROBLEM = "application/problem+json"
BODY_TIMEOUT = 2
MAX_UPLOADS = 3


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"]
    if code:
        assert body["code"] == code, body
    return body


def staged(svc) -> list:
    """Staged uploads, less the planted one of a live process (the start-up test removes it)."""
    return [p for p in (svc.data_dir / "uploads").iterdir() if p != svc.live_upload]


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def svc(deployment_factory):
    d = deployment_factory("sqlite", OCM_BODY_TIMEOUT_S=BODY_TIMEOUT, OCM_MAX_CONCURRENT_UPLOADS=MAX_UPLOADS)
    host = socket.gethostname().replace(".", "_")
    uploads = d.data_dir / "uploads"
    uploads.mkdir(parents=True)
    d.dead_upload = uploads / f"{host}.{_dead_pid()}.0123abcd"  # a crashed API's half-written upload
    (d.dead_upload).mkdir()
    (d.dead_upload / ".reference.part").write_bytes(b"ply\n")
    d.live_upload = uploads / f"{host}.{os.getpid()}.4567ef01"  # a live process's: kept
    d.live_upload.mkdir()
    d.start_api()
    d.key = d.new_key("hard")
    return d


@pytest.fixture()
def client(svc):
    with svc.client(svc.key) as c:
        yield c


@pytest.fixture(scope="module")
def done(svc, pair):
    """A job made succeeded by hand (no worker here) with a small result folder."""
    from sqlalchemy import update

    from service.db import Job, session_scope

    with svc.client(svc.key) as c:
        jid = submit(c, pair, config=None).json()["id"]
    res = svc.data_dir / "jobs" / jid / "result"
    (res / "objects").mkdir(parents=True)
    (res / "result.json").write_text(json.dumps({"objects": []}))
    (res / "changes.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n" + b"0" * 500)
    (res / "objects" / "0_rescan.ply").write_bytes(b"ply\n" + b"1" * 100)
    with session_scope(svc.db_url) as s:
        s.execute(update(Job).where(Job.id == jid).values(status="succeeded"))
    return jid


def test_a_crashed_apis_staged_upload_is_removed_at_start(svc):
    assert not svc.dead_upload.exists()
    assert svc.live_upload.exists()
    svc.live_upload.rmdir()


def test_long_and_odd_file_names_are_404_not_500(client, done):
    for name in ("a" * 256, "a" * 5000, "x/" * 300 + "y", "%00", "changes.ply%00.txt", "objects/" + "b" * 300,
                 "..%2f..%2fetc/passwd", "changes.ply/", "./././changes.plyx"):
        r = client.get(f"/v1/jobs/{done}/files/{name}")
        assert r.status_code in (404, 422), (name, r.status_code, r.text[:200])
        assert r.headers["content-type"].startswith(PROBLEM)
        assert r.headers.get("connection") != "close"
    assert client.get(f"/v1/jobs/{done}/files/changes.ply").status_code == 200


def test_links_planted_in_a_result_folder_are_not_served(svc, client, done, pair, tmp_path):
    res = svc.data_dir / "jobs" / done / "result"
    other = tmp_path / "other-tenant-result.json"
    other.write_text('{"secret": "other tenant"}')
    os.symlink("/etc/passwd", res / "passwd.ply")
    os.symlink(other, res / "other.json")
    os.symlink(tmp_path, res / "linkdir")
    os.symlink(res / "changes.ply", res / "alias.ply")  # even a link within the folder
    try:
        for name in ("passwd.ply", "other.json", "linkdir/other-tenant-result.json", "alias.ply"):
            assert_problem(client.get(f"/v1/jobs/{done}/files/{name}"), 404, "not_found")
        (svc.data_dir / "jobs" / done / "archive.zip").unlink(missing_ok=True)
        z = zipfile.ZipFile(io.BytesIO(client.get(f"/v1/jobs/{done}/archive").content))
        assert sorted(z.namelist()) == ["changes.ply", "objects/0_rescan.ply", "result.json"]
        assert b"root:" not in b"".join(z.read(n) for n in z.namelist())
    finally:
        for name in ("passwd.ply", "other.json", "linkdir", "alias.ply"):
            (res / name).unlink()
        (svc.data_dir / "jobs" / done / "archive.zip").unlink(missing_ok=True)


def test_range_errors_are_problem_json(client, done):
    url = f"/v1/jobs/{done}/files/changes.ply"
    size = len(client.get(url).content)
    assert_problem(client.get(url, headers={"Range": "bytes=abc"}), 400, "bad_range")
    assert_problem(client.get(url, headers={"Range": "lines=1-2"}), 400, "bad_range")
    r = assert_problem(client.get(url, headers={"Range": f"bytes={size + 10}-{size + 20}"}), 416,
                       "range_not_satisfiable")
    assert client.get(url, headers={"Range": f"bytes={size + 10}-"}).headers["content-range"] == f"bytes */{size}"
    ok = client.get(url, headers={"Range": "bytes=0-9"})
    assert ok.status_code == 206 and len(ok.content) == 10


def test_conditional_gets(client, done):
    url = f"/v1/jobs/{done}/files/changes.ply"
    first = client.get(url)
    etag, modified = first.headers["etag"], first.headers["last-modified"]
    assert client.get(url, headers={"If-None-Match": "*"}).status_code == 304
    assert client.get(url, headers={"If-None-Match": f"W/{etag}"}).status_code == 304
    assert client.get(url, headers={"If-None-Match": f'"nope", W/{etag}'}).status_code == 304
    r = client.get(url, headers={"If-None-Match": '"nope"'})
    assert r.status_code == 200 and r.content == first.content
    nm = client.get(url, headers={"If-Modified-Since": modified})
    assert nm.status_code == 304 and nm.headers["etag"] == etag and not nm.content
    assert client.get(url, headers={"If-Modified-Since": "Thu, 01 Jan 1970 00:00:00 GMT"}).status_code == 200
    assert client.get(url, headers={"If-Modified-Since": "garbage"}).status_code == 200
    # If-None-Match wins over If-Modified-Since (RFC 9110 13.2.2)
    assert client.get(url, headers={"If-None-Match": '"nope"', "If-Modified-Since": modified}).status_code == 200
    assert client.get(f"/v1/jobs/{done}/result", headers={"If-None-Match": "*"}).status_code == 304


def test_deep_config_is_422(client, pair):
    for depth in (40, 1000, 100_000):
        cfg = "[" * depth + "]" * depth
        r = client.post("/v1/jobs", files={"reference": open(pair["reference"], "rb"),
                                           "rescan": open(pair["rescan"], "rb")}, data={"config": cfg})
        assert_problem(r, 422, "bad_config") if len(cfg) <= 1 << 20 else assert_problem(r, 422, "field_too_long")
    nested = '{"x": ' * 1000 + '{"registration": {"seed": 1}}' + "}" * 1000
    r = client.post("/v1/jobs", files={"reference": open(pair["reference"], "rb"),
                                       "rescan": open(pair["rescan"], "rb")}, data={"config": nested})
    assert_problem(r, 422, "bad_config")


def test_deep_or_unclosed_poses_are_422(client, pair, tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text('{"frames": ' + "[" * 50_000 + "]" * 50_000 + "}")
    assert_problem(submit(client, {**pair, "poses": deep}), 422, "bad_json")
    unclosed = tmp_path / "unclosed.json"
    unclosed.write_text('{"frames": [1, 2')
    assert_problem(submit(client, {**pair, "poses": unclosed}), 422, "bad_json")
    tricky = tmp_path / "tricky.json"  # brackets inside strings do not count
    tricky.write_text(json.dumps({"note": "[" * 500 + '\\"{', **json.loads(open(pair["poses"]).read())}))
    r = submit(client, {**pair, "poses": tricky})
    assert r.status_code == 202, r.text
    client.post(f"/v1/jobs/{r.json()['id']}/cancel")


def test_long_or_broken_multipart_boundaries_are_400(svc, client, pair):
    for boundary in ("b" * 71, "b" * 300, "b" * 5000):
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"label\"\r\n\r\nx\r\n--{boundary}--\r\n").encode()
        r = client.post("/v1/jobs", content=body, headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
        assert_problem(r, 400, "bad_multipart")
    r = client.post("/v1/jobs", content=b"--x\r\nthis is not a header\r\n\r\n",
                    headers={"Content-Type": "multipart/form-data; boundary=x"})
    assert r.status_code in (400, 422) and r.headers["content-type"].startswith(PROBLEM), r.text
    huge_header = b"--x\r\nContent-Disposition: form-data; name=\"label\"\r\nX-Pad: " + b"p" * 20000 + b"\r\n\r\nv\r\n--x--\r\n"
    assert_problem(client.post("/v1/jobs", content=huge_header,
                               headers={"Content-Type": "multipart/form-data; boundary=x"}), 400, "bad_multipart")
    assert_problem(client.post("/v1/jobs", content=b"x", headers={"Content-Type": "multipart/form-data"}), 400)
    assert submit(client, pair, config=None).status_code == 202  # still serving
    assert not staged(svc)


def test_config_values_are_bounded(client, pair):
    b = assert_problem(submit(client, pair, config={"registration": {"ransac_iterations": 3_000_000}}), 422,
                       "bad_config")
    assert "ransac_iterations" in b["detail"] and b["errors"][0]["loc"] == ["registration", "ransac_iterations"]
    assert_problem(submit(client, pair, config={"input": {"max_points": 10**9}}), 422, "bad_config")
    assert_problem(submit(client, pair, config={"views": {"width": 100_000}}), 422, "bad_config")
    assert_problem(submit(client, pair, config={"input": {"sample_spacing": 1e-6}}), 422, "bad_config")
    b = assert_problem(submit(client, pair, config={"alignment": {"ransac_iterations": 10**8}}), 422, "bad_config")
    assert b["errors"][0]["loc"] == ["alignment", "ransac_iterations"]
    b = assert_problem(submit(client, pair, config={"descriptor": {"dgcnn_weights": "/etc/passwd"}}), 422, "bad_config")
    assert "operator" in b["detail"]
    r = submit(client, pair, config={"registration": {"ransac_iterations": 20_000}})
    assert r.status_code == 202, r.text
    client.post(f"/v1/jobs/{r.json()['id']}/cancel")


def _pcd(data: bytes, kind: str) -> bytes:
    return (b"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
            b"COUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA " + kind.encode() + b"\n" + data)


def test_binary_pcd_and_other_signatures_are_accepted(client, tmp_path):
    import numpy as np

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    files = {
        "pcd": [_pcd(pts.tobytes(), "binary"), _pcd(b"\x08\x00\x00\x00\x24\x00\x00\x00" + b"\x00" * 8,
                                                   "binary_compressed"), _pcd(b"0 0 0\n1 0 0\n0 1 0\n", "ascii")],
        "ply": [b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                b"property float z\nend_header\n" + pts.tobytes()],
        "glb": [b"glTF" + (2).to_bytes(4, "little") + (28).to_bytes(4, "little") + b"\x00" * 16],
        "off": [b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n"],
    }
    buf = io.BytesIO()
    np.save(buf, pts)
    files["npy"] = [buf.getvalue()]
    xyz = tmp_path / "r.xyz"
    xyz.write_text("0 0 0\n1 0 0\n0 1 0\n")
    for kind, contents in files.items():
        for content in contents:
            p = tmp_path / "in.bin"
            p.write_bytes(content)
            r = submit(client, {"reference": p, "rescan": xyz}, config=None)
            assert r.status_code == 202, (kind, r.text)
            assert r.json()["inputs"]["reference"]["kind"] == kind
            client.post(f"/v1/jobs/{r.json()['id']}/cancel")
    for content in (b"\x89PNG\r\n\x1a\n" + b"\0" * 100, b"ply\nnot a header\n", b"glTF\x09\x00\x00\x00",
                    b"PK\x03\x04" + b"\0" * 50, b"VERSION 0.7\n\0\0\0"):
        p = tmp_path / "bad.bin"
        p.write_bytes(content)
        assert_problem(submit(client, {"reference": p, "rescan": xyz}, config=None), 415, "unsupported_media_type")


def _stalled_upload(base_url: str, key: str) -> socket.socket:
    """Headers and the start of a multipart body, then nothing."""
    host, port = base_url.rsplit("//", 1)[1].split(":")
    s = socket.create_connection((host, int(port)), timeout=30)
    s.sendall((f"POST /v1/jobs HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {key}\r\n"
               "Content-Type: multipart/form-data; boundary=zz\r\nContent-Length: 100000\r\n\r\n"
               "--zz\r\nContent-Disposition: form-data; name=\"label\"\r\n\r\nslow").encode())
    return s


def _read_status(s: socket.socket) -> tuple[int, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    return int(data.split(b" ", 2)[1]), data


def test_a_stalled_upload_is_408_and_uploads_are_bounded(svc, client, pair):
    socks = [_stalled_upload(svc.base_url, svc.key) for _ in range(MAX_UPLOADS)]
    try:
        time.sleep(0.5)  # all of them are being read now
        r = submit(client, pair, config=None)
        assert_problem(r, 503, "too_many_uploads")
        assert r.headers["retry-after"]
        extra = _stalled_upload(svc.base_url, svc.key)  # a stalled client over the bound: answered and let go
        try:
            status, _ = _read_status(extra)
            assert status == 503
            extra.settimeout(3)
            while extra.recv(65536):  # the server closes the connection (its file descriptor is freed)
                pass
        finally:
            extra.close()
        assert client.get("/healthz").status_code == 200
        t0 = time.monotonic()
        for s in socks:
            status, head = _read_status(s)
            assert status == 408 and PROBLEM.encode() in head.lower(), head
        assert time.monotonic() - t0 < BODY_TIMEOUT + 5
    finally:
        for s in socks:
            s.close()
    r = submit(client, pair, config=None)
    assert r.status_code == 202, r.text
    client.post(f"/v1/jobs/{r.json()['id']}/cancel")
    assert not staged(svc)


def test_generated_webhook_secret_is_private(tmp_path):
    from service.settings import Settings
    from service.webhooks import webhook_secret

    s = Settings(data_dir=tmp_path)
    value = webhook_secret(s)
    path = tmp_path / "webhook_secret"
    assert value.startswith("whsec_") and stat.S_IMODE(path.stat().st_mode) == 0o600
    os.chmod(path, 0o644)  # made by an older version
    assert webhook_secret(s) == value and stat.S_IMODE(path.stat().st_mode) == 0o600


def test_bounded_fuzz_answers_no_5xx_and_keeps_serving(svc, client, done, pair):
    """300 requests from scripts/chaos.py's generator (headers, multipart, JSON, paths, geometry
    headers; fixed seed), bounded in count and time: never a 5xx, never a dropped connection."""
    import random
    import sys

    from svc_harness import ROOT

    sys.path.insert(0, str(ROOT / "scripts"))
    from chaos import _fuzz_requests

    rnd = random.Random(7)
    seen, t_end = {}, time.time() + 120
    for _ in range(300):
        if time.time() > t_end:
            break
        method, path, headers, body = _fuzz_requests(rnd, pair, done)
        r = client.request(method, path, headers=headers, content=body, timeout=30)
        assert r.status_code < 500, (method, path[:100], r.status_code, r.text[:300])
        if r.status_code >= 400 and method != "HEAD":
            assert r.headers["content-type"].startswith(PROBLEM), (method, path[:100], r.status_code, r.headers)
        if r.status_code == 202:
            client.post(f"/v1/jobs/{r.json()['id']}/cancel")
        seen[r.status_code] = seen.get(r.status_code, 0) + 1
    assert sum(seen.values()) >= 100, seen  # the loop ran (bounded by count and time)
    assert len(seen) >= 4, seen  # and reached several kinds of answer
    assert client.get("/healthz").status_code == 200


def test_a_trickling_upload_is_408_once_past_the_idle_timeout(svc):
    """A byte every 0.5 s never trips the idle timeout; past it, the average rate (under
    OCM_BODY_MIN_RATE, 1024 bytes/s by default) does."""
    s = _stalled_upload(svc.base_url, svc.key)
    try:
        t0 = time.monotonic()
        s.settimeout(0.5)
        answer = b""
        while time.monotonic() - t0 < BODY_TIMEOUT + 8 and b"\r\n\r\n" not in answer:
            try:
                s.sendall(b"x")
            except OSError:
                break
            try:
                answer += s.recv(65536)
            except socket.timeout:
                pass
        took = time.monotonic() - t0
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert BODY_TIMEOUT <= took < BODY_TIMEOUT + 4, took
    finally:
        s.close()


def test_unparsable_requests_are_400_problem_json(svc):
    """Requests the HTTP parser itself refuses (ocm serve's protocol answers them, not the app)."""
    host, port = svc.base_url.rsplit("//", 1)[1].split(":")
    for raw in (b"GET /v1/jobs\xff HTTP/1.1\r\nHost: x\r\n\r\n",
                b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Length: -1\r\n\r\n",
                b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Length: 99999999999999999999\r\n\r\n"):
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(raw)
            data = b""
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 400"), data[:200]
        assert b"content-type: application/problem+json" in head.lower(), head
        problem = json.loads(body)
        assert problem["status"] == 400 and problem["code"] == "bad_http_request"
    with svc.client(None) as c:
        assert c.get("/healthz").status_code == 200
