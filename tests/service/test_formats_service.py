"""The formats users have, through the service with real parts (HTTP, Redis, a Celery worker
process): E57 and LAZ uploads run to the end; an RGB-D frame folder as a zip is checked and
unpacked by the API (zip bombs, path traversal, links, too many entries, broken archives and
folders that are no RGB-D layout answer 4xx problem+json before any job exists), then fused by
the worker, with the same result as `ocm detect` on the folder."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from svc_harness import FAST_CONFIG, PY, ROOT, comparable, submit, wait_final
from test_formats import _box_room, write_e57, write_generic_rgbd, write_las

PROBLEM = "application/problem+json"
RGBD_CONFIG = {**FAST_CONFIG, "input": {"sample_spacing": 0.03, "rgbd": {"voxel_size": 0.03, "max_views": 6}}}


@pytest.fixture(scope="module")
def svc(deployment_factory):
    d = deployment_factory("sqlite")
    d.start_api()
    d.start_worker(concurrency=1)
    d.key = d.new_key("formats")
    return d


@pytest.fixture()
def client(svc):
    with svc.client(svc.key) as c:
        yield c


def assert_problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert body["code"] == code and body["detail"], body
    return body


def zip_folder(folder: Path, dest: Path, top: str | None = None) -> Path:
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                rel = p.relative_to(folder).as_posix()
                z.write(p, f"{top}/{rel}" if top else rel)
    return dest


@pytest.fixture(scope="module")
def rgbd_pair(tmp_path_factory):
    """Two RGB-D folders of a small room, the box moved 0.5 m in the second; their zips."""
    d = tmp_path_factory.mktemp("rgbd")
    ref, res = d / "ref", d / "res"
    write_generic_rgbd(ref, _box_room(), n_frames=10)
    import open3d as o3d
    moved = o3d.geometry.TriangleMesh.create_box(3.0, 3.0, 2.5)
    moved.triangles = o3d.utility.Vector3iVector(np.asarray(moved.triangles)[:, ::-1])
    moved += o3d.geometry.TriangleMesh.create_box(0.8, 0.6, 0.7).translate((0.6, 1.8, 0.0))
    write_generic_rgbd(res, moved, n_frames=10)
    return {"ref": ref, "res": res, "ref_zip": zip_folder(ref, d / "ref.zip", top="kitchen"),
            "res_zip": zip_folder(res, d / "res.zip")}


def test_e57_and_laz_uploads_run_to_the_end(client, pair, tmp_path):
    from plyfile import PlyData

    def cloud(path):
        v = PlyData.read(path)["vertex"].data
        return np.stack([v[k] for k in "xyz"], axis=1).astype(np.float64)

    ref = cloud(pair["reference"])
    left = ref[:, 0] < np.median(ref[:, 0])
    write_e57(tmp_path / "ref.e57", [{"xyz": ref[left], "yaw": 20.0, "t": (0.5, 1.0, 1.5)},
                                     {"xyz": ref[~left], "yaw": 160.0, "t": (2.5, 1.0, 1.5)}])
    write_las(tmp_path / "res.laz", cloud(pair["rescan"]))
    r = submit(client, {"reference": tmp_path / "ref.e57", "rescan": tmp_path / "res.laz", "poses": pair["poses"]},
               config={**FAST_CONFIG, "input": {"sample_spacing": 0.03, "e57_scan": None}})
    assert r.status_code == 202, r.text
    assert r.json()["inputs"]["reference"]["kind"] == "e57" and r.json()["inputs"]["rescan"]["kind"] == "laz"
    job = wait_final(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    assert job["summary"]["objects"] >= 1
    result = client.get(f"/v1/jobs/{job['id']}/result").json()
    assert result["inputs"]["reference"]["scans_merged"] == [0, 1]
    assert result["inputs"]["rescan"]["format"] == "laz"
    # one scan chosen by the job's config
    r = submit(client, {"reference": tmp_path / "ref.e57", "rescan": tmp_path / "res.laz", "poses": pair["poses"]},
               config={**FAST_CONFIG, "input": {"sample_spacing": 0.03, "e57_scan": 5}})
    job = wait_final(client, r.json()["id"])
    assert job["status"] == "failed" and job["error"]["code"] == "bad_config", job
    assert "E57 scan 5 asked" in job["error"]["message"]


def test_broken_e57_and_las_refused_before_any_job(client, pair, tmp_path):
    import pye57
    from test_formats import room_points
    good_e57, good_las = tmp_path / "good.e57", tmp_path / "good.las"
    write_e57(good_e57, [{"xyz": room_points()}])
    write_las(good_las, room_points())
    empty_e57 = tmp_path / "empty.e57"
    pye57.E57(str(empty_e57), mode="w").close()
    bad_header = bytearray(good_las.read_bytes())
    bad_header[94:96] = (100).to_bytes(2, "little")   # a header size below the 227 bytes of LAS 1.2
    files = {
        "cut.e57": (good_e57.read_bytes()[:3000], "unreadable_file", "not a readable E57 file"),
        "empty.e57": (empty_e57.read_bytes(), "empty_geometry", "E57 without points"),
        "cut.las": (good_las.read_bytes()[:5000], "unreadable_file", "truncated"),
        "header.las": (bytes(bad_header), "unreadable_file", "not a readable LAS file"),
    }
    no_points = tmp_path / "none.las"
    write_las(no_points, np.zeros((0, 3)))
    files["none.las"] = (no_points.read_bytes(), "empty_geometry", "counts no point")
    before = client.get("/v1/jobs", params={"limit": 100}).json()["items"]
    for name, (content, code, words) in files.items():
        p = tmp_path / f"bad-{name}"
        p.write_bytes(content)
        body = assert_problem(submit(client, {**pair, "rescan": p}), 422, code)
        assert words in body["detail"] and body["field"] == "rescan", (name, body)
    assert client.get("/v1/jobs", params={"limit": 100}).json()["items"] == before


def test_rgbd_zips_fused_by_the_worker_as_by_ocm_detect(client, rgbd_pair, tmp_path):
    r = submit(client, {"reference": rgbd_pair["ref_zip"], "rescan": rgbd_pair["res_zip"]}, config=RGBD_CONFIG)
    assert r.status_code == 202, r.text
    inputs = r.json()["inputs"]
    assert inputs["reference"]["kind"] == "rgbd" and inputs["rescan"]["kind"] == "rgbd"
    assert inputs["reference"]["size"] == rgbd_pair["ref_zip"].stat().st_size
    job = wait_final(client, r.json()["id"], 300)
    assert job["status"] == "succeeded", job
    result = client.get(f"/v1/jobs/{job['id']}/result").json()
    inp = result["inputs"]
    assert inp["reference"]["format"] == "rgbd" and inp["reference"]["layout"] == "generic"
    assert inp["reference"]["frames"] == 10 and inp["reference"]["tsdf_voxel_m"] == 0.03
    assert inp["poses"] == "reference_frames" and inp["views"] == 6
    assert any(o["change"] == "moved" for o in result["objects"]), result["objects"]   # the box, 1 m along x
    # the same folders through the CLI give the same result
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(RGBD_CONFIG))
    out = tmp_path / "cli"
    p = subprocess.run([PY, "-m", "pipeline.cli", "detect", str(rgbd_pair["ref"]), str(rgbd_pair["res"]),
                        "--config", str(cfg), "--out", str(out), "--quiet"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert comparable(result) == comparable(json.loads((out / "result.json").read_text()))


def _zip_bytes(entries: list[tuple[str | zipfile.ZipInfo, bytes]], method=zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as z:
        for name, data in entries:
            z.writestr(name, data)
    return buf.getvalue()


def _frames(n: int = 2, prefix: str = "") -> list[tuple[str, bytes]]:
    out = [(f"{prefix}intrinsics.json", b'{"width": 4, "height": 4, "fx": 2, "fy": 2, "cx": 2, "cy": 2}')]
    for i in range(n):
        out += [(f"{prefix}color/{i}.png", b"x"), (f"{prefix}depth/{i}.png", b"x"), (f"{prefix}pose/{i}.txt", b"x")]
    return out


def test_bad_archives_refused_before_any_job(svc, client, tmp_path, rgbd_pair):
    link = zipfile.ZipInfo("pose/1.txt")
    link.external_attr = (0o120777 << 16)   # a symbolic link
    lying = bytearray(_zip_bytes(_frames(1) + [("notes.txt", b"y" * 1000)], zipfile.ZIP_STORED))
    cd = lying.rfind(b"PK\x01\x02")   # the last central directory entry: notes.txt, declare 10 bytes
    struct.pack_into("<I", lying, cd + 24, 10)
    cases = {
        "traversal": (_zip_bytes(_frames() + [("../../evil.txt", b"x")]), 422, "bad_archive", "climbs out"),
        "absolute": (_zip_bytes(_frames() + [("/etc/evil", b"x")]), 422, "bad_archive", "absolute path"),
        "link": (_zip_bytes(_frames(1) + [(link, b"/etc/passwd")]), 422, "bad_archive", "symbolic link"),
        "bomb": (_zip_bytes(_frames() + [("depth/big.png", bytes(30 << 20))]), 413, "archive_too_large", "zip bomb"),
        "many": (_zip_bytes([(f"f/{i}", b"") for i in range(20_001)], zipfile.ZIP_STORED), 413, "archive_too_large",
                 "20001 entries"),
        "lying": (bytes(lying), 422, "bad_archive", "cannot be unpacked"),
        "broken": (_zip_bytes(_frames())[:200], 422, "bad_archive", "not a readable zip"),
        "no_intrinsics": (_zip_bytes(_frames()[1:]), 422, "bad_rgbd", "no intrinsics.json"),
        "unmatched": (_zip_bytes(_frames(3)[:-1]), 422, "bad_rgbd", "3 depth images but 2 poses"),
        "not_rgbd": (_zip_bytes([("readme.txt", b"hello")]), 422, "bad_rgbd", "not an RGB-D frame folder"),
    }
    before = client.get("/v1/jobs", params={"limit": 100}).json()["items"]
    for name, (content, status, code, words) in cases.items():
        p = tmp_path / f"{name}.zip"
        p.write_bytes(content)
        r = submit(client, {"reference": p, "rescan": rgbd_pair["res_zip"]}, config=RGBD_CONFIG)
        body = assert_problem(r, status, code)
        assert words in body["detail"] and body["field"] == "reference", (name, body)
    assert client.get("/v1/jobs", params={"limit": 100}).json()["items"] == before   # no job was made
    uploads = svc.data_dir / "uploads"
    assert not uploads.exists() or not any(uploads.iterdir())   # every staged upload removed
    assert not (tmp_path.parent / "evil.txt").exists() and not (svc.data_dir / "evil.txt").exists()


def test_rgbd_config_bounds(client, rgbd_pair):
    r = submit(client, {"reference": rgbd_pair["ref_zip"], "rescan": rgbd_pair["res_zip"]},
               config={"input": {"rgbd": {"max_resolution": 2048}}})
    body = assert_problem(r, 422, "bad_config")
    assert "input.rgbd.max_resolution: at most 384" in body["detail"]
