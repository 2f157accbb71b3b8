"""worker/preview.py: the viewer's decimated preview files (the service end to end is in
tests/service/test_viewer.py)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
from plyfile import PlyData

from worker.preview import remove_previews, write_previews


def _result(n_ref=5000, n_res=3000, seed=1):
    rng = np.random.default_rng(seed)
    ref = rng.random((n_ref, 3)) * [4, 3, 2.5]
    res = rng.random((n_res, 3)) * [4, 3, 2.5]
    side = lambda idx: SimpleNamespace(index=np.asarray(idx))  # noqa: E731
    objects = [SimpleNamespace(reference=side(range(0, 400)), rescan=side(range(100, 300))),
               SimpleNamespace(reference=None, rescan=side(range(2000, 2100)))]
    return SimpleNamespace(reference_points=ref, rescan_points=res, reference_colors=rng.random((n_ref, 3)),
                           rescan_colors=None, objects=objects)


def _xyz(path):
    v = PlyData.read(str(path))["vertex"].data
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(float), v


def test_previews_hold_static_points_decimated_in_random_order(tmp_path):
    r = _result()
    info = write_previews(r, tmp_path, max_points=2000)
    assert info == json.loads((tmp_path / "preview" / "preview.json").read_text())
    assert info["sides"] == {"reference": {"points": 2000, "static_points": 4600, "working_points": 5000},
                             "rescan": {"points": 2000, "static_points": 2700, "working_points": 3000}}
    for side, objs in (("reference", range(0, 400)), ("rescan", list(range(100, 300)) + list(range(2000, 2100)))):
        pts, v = _xyz(tmp_path / "preview" / f"{side}.ply")
        src = getattr(r, f"{side}_points").astype(np.float32).astype(float)  # as the PLY stores them
        # every preview point is one of the side's points, none of an object's
        key = {tuple(p) for p in np.round(src, 5)}
        obj = {tuple(p) for p in np.round(src[list(objs)], 5)}
        got = {tuple(p) for p in np.round(pts, 5)}
        assert len(got) == 2000 and got <= key and not got & obj
        # grey (equal channels), lighter where the scan is lighter; 0.6 without colour
        assert (v["red"] == v["green"]).all() and (v["green"] == v["blue"]).all()
        if side == "rescan":
            assert set(np.unique(v["red"])) == {153}
        # random order: a prefix is spread like the whole (not the first rows of the scan)
        assert np.abs(pts[:200].mean(axis=0) - pts.mean(axis=0)).max() < 0.25
    # the same result gives the same files (seeded)
    first = (tmp_path / "preview" / "reference.ply").read_bytes()
    write_previews(r, tmp_path, max_points=2000)
    assert (tmp_path / "preview" / "reference.ply").read_bytes() == first
    assert not list(tmp_path.glob(".preview-*"))


def test_small_scans_are_kept_whole_and_previews_removed(tmp_path):
    r = _result(n_ref=500, n_res=2200)
    info = write_previews(r, tmp_path, max_points=200_000)
    assert info["sides"]["reference"]["points"] == 100 and info["sides"]["rescan"]["points"] == 1900
    (tmp_path / ".preview-stale").mkdir()
    remove_previews(tmp_path)
    assert not (tmp_path / "preview").exists() and not list(tmp_path.glob(".preview-*"))
