"""A scene on disk: one reference scan and its revisits (``ocm scene``), without the service.

Layout of a scene folder::

    scene.json                   the reference in use, the poses and config, every visit in order
    reference/v<k>/reference.*   each reference the scene has had (v0: the first; v<k>: revisit k promoted)
    cache/                       the reference's own products (pipeline/reference.py), for the current one
    visits/<k>/result/           revisit k's result folder (as ``ocm detect --out`` writes it)
    visits/<k>/aligned_rescan.ply  its rescan in the scene's frame (a later baseline or reference)

Every revisit is aligned to the scene's reference by the alignment stage, so results, tracked
objects and later references all share the first reference's frame. ``compare_to``:
``reference`` (the current reference, whose own work is cached) or ``previous`` (the last
visit's aligned rescan). Tracked objects across visits: :mod:`pipeline.tracking`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from .errors import InputError
from .reference import ReferenceCache, file_digest
from .tracking import load_visit, tracks_json

SCENE_FILE = "scene.json"
COMPARE_TO = ("reference", "previous")


def write_aligned_rescan(result, path: str | Path) -> None:
    """The run's rescan points (already in the reference's frame) as a PLY point cloud."""
    from .io import write_points_ply
    write_points_ply(path, result.rescan_points, result.rescan_colors)


def _write_json(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def load_scene(folder: str | Path) -> dict:
    folder = Path(folder)
    p = folder / SCENE_FILE
    if not p.is_file():
        raise InputError(f"scene: {folder} is not a scene folder (no {SCENE_FILE}; make one with "
                         "`ocm scene init`)", "not_a_scene")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"scene: {p} is not valid JSON ({exc})", "bad_scene") from None


def init_scene(folder: str | Path, reference: str | Path, poses: str | Path | None = None,
               config: str | Path | None = None, label: str | None = None) -> dict:
    """Make a scene folder with ``reference`` (copied in) as visit 0's scan."""
    from .io import load_scan
    from .pipeline import _as_config
    folder, reference = Path(folder), Path(reference)
    if (folder / SCENE_FILE).exists():
        raise InputError(f"scene: {folder} holds a scene already", "scene_exists")
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise InputError(f"scene: {folder} is a file or a non-empty folder", "bad_out")
    cfg = _as_config(config)      # a malformed config fails before anything is written
    load_scan(reference, cfg.input, "reference")    # so does an unreadable reference
    folder.mkdir(parents=True, exist_ok=True)
    ref_dir = folder / "reference" / "v0"
    ref_dir.mkdir(parents=True)
    shutil.copyfile(reference, ref_dir / f"reference{reference.suffix.lower()}")
    if poses is not None:
        shutil.copyfile(poses, ref_dir / "poses.json")
    scene = {"version": 1, "label": label, "created_at": _now(),
             "reference": {"visit": 0, "file": f"reference/v0/reference{reference.suffix.lower()}",
                           "sha256": file_digest(reference),
                           "poses": "reference/v0/poses.json" if poses is not None else None},
             "config": cfg.model_dump(mode="json") if config is not None else None,
             "references": [{"visit": 0, "at": _now()}], "visits": []}
    _write_json(folder / SCENE_FILE, scene)
    return scene


def revisit(folder: str | Path, rescan: str | Path, poses: str | Path | None = None,
            compare_to: str = "reference", config: str | Path | None = None, progress=None) -> dict:
    """Run a revisit of the scene: the rescan against its baseline; returns the visit's entry."""
    from .pipeline import _as_config, detect_changes
    folder = Path(folder)
    scene = load_scene(folder)
    if compare_to not in COMPARE_TO:
        raise InputError(f"scene: compare_to must be one of {', '.join(COMPARE_TO)}", "bad_compare_to")
    cfg = _as_config(config if config is not None else scene.get("config"))
    index = len(scene["visits"]) + 1
    ref = scene["reference"]
    cache = None
    if compare_to == "previous":
        if not scene["visits"]:
            raise InputError("scene: --compare-to previous needs an earlier visit; this scene has none yet",
                             "no_previous_visit")
        prev = scene["visits"][-1]
        baseline_file, baseline, baseline_poses = folder / prev["aligned_rescan"], prev["visit"], None
    else:
        baseline_file, baseline = folder / ref["file"], ref["visit"]
        baseline_poses = folder / ref["poses"] if ref.get("poses") else None
        cache = ReferenceCache(folder / "cache", ref["sha256"])
    vdir = folder / "visits" / str(index)
    if vdir.exists():
        shutil.rmtree(vdir)     # an earlier run of this visit that did not finish
    result = detect_changes(baseline_file, rescan, poses=poses if poses is not None else baseline_poses,
                            config=cfg, progress=progress, reference_cache=cache)
    vdir.mkdir(parents=True)
    result.write(vdir / "result")
    write_aligned_rescan(result, vdir / "aligned_rescan.ply")
    entry = {"visit": index, "compare_to": compare_to, "baseline": baseline, "rescan": str(Path(rescan).name),
             "at": _now(), "result": f"visits/{index}/result", "aligned_rescan": f"visits/{index}/aligned_rescan.ply",
             "summary": result.summary(), "timings_s": {k: round(v, 3) for k, v in result.timings_s.items()},
             "reference_cache": {"hits": sorted(set(cache.hits)), "stored": sorted(set(cache.stored))}
             if cache is not None else None}
    scene = load_scene(folder)
    scene["visits"].append(entry)
    _write_json(folder / SCENE_FILE, scene)
    return entry


def promote(folder: str | Path, visit: int) -> dict:
    """Make revisit ``visit``'s aligned rescan the scene's reference (the history is kept)."""
    folder = Path(folder)
    scene = load_scene(folder)
    match = [v for v in scene["visits"] if v["visit"] == visit]
    if not match:
        raise InputError(f"scene: no visit {visit}", "no_such_visit")
    ref_dir = folder / "reference" / f"v{visit}"
    ref_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(folder / match[0]["aligned_rescan"], ref_dir / "reference.ply")
    scene["reference"] = {"visit": visit, "file": f"reference/v{visit}/reference.ply",
                          "sha256": file_digest(ref_dir / "reference.ply"), "poses": None}
    scene["references"].append({"visit": visit, "at": _now()})
    shutil.rmtree(folder / "cache", ignore_errors=True)   # the old reference's products
    _write_json(folder / SCENE_FILE, scene)
    return scene


def history(folder: str | Path, with_tracks: bool = True) -> dict:
    """The scene's visits in order and, with ``with_tracks``, its tracked objects."""
    folder = Path(folder)
    scene = load_scene(folder)
    out = {"label": scene.get("label"), "reference": scene["reference"], "references": scene["references"],
           "visits": scene["visits"]}
    if with_tracks:
        visits = [load_visit(folder / v["result"], v["visit"], v["baseline"], f"visit {v['visit']}")
                  for v in scene["visits"]]
        out["objects"] = tracks_json(visits)
    return out
