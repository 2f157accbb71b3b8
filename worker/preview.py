"""The browser viewer's previews: one decimated point file per side, written when a job succeeds.

``<job>/preview/reference.ply`` and ``<job>/preview/rescan.ply`` hold that scan's static
working points (the changed objects' points are left out: the viewer draws each object from
its own ``objects/<id>_<side>.ply``), at most ``OCM_PREVIEW_POINTS`` of them (a seeded uniform
subsample, in random order: any prefix of the file is a uniform subsample too), coloured grey (lighter where the scan is lighter), as binary little-endian PLY
with float x y z and uchar red green blue. They live beside the result folder, not in it, so
the result (and its archive) stay what ``ocm detect`` writes.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from pipeline.io import write_points_ply

SIDES = ("reference", "rescan")


def grey(colors: np.ndarray | None, n: int) -> np.ndarray:
    """(n, 3) grey levels: 0.35 + 0.4 x the scan's brightness, 0.6 where it has no colour."""
    if colors is None:
        return np.full((n, 3), 0.6)
    return np.repeat(0.35 + 0.4 * np.asarray(colors, dtype=float).mean(axis=1, keepdims=True), 3, axis=1)


def static_mask(n: int, objects, side: str) -> np.ndarray:
    keep = np.ones(n, dtype=bool)
    for o in objects:
        s = getattr(o, side)
        if s is not None:
            keep[np.asarray(s.index, dtype=np.int64)] = False
    return keep


def write_previews(result, job_dir: Path, max_points: int, seed: int = 0) -> dict:
    """Write ``job_dir/preview/`` for a :class:`pipeline.ChangeResult` (atomically: a temporary
    folder renamed into place); returns what ``preview/preview.json`` says (points per side)."""
    job_dir = Path(job_dir)
    tmp = job_dir / f".preview-{uuid.uuid4().hex[:8]}"
    info = {"max_points": int(max_points), "sides": {}}
    try:
        rng = np.random.default_rng(seed)
        for side in SIDES:
            points = np.asarray(getattr(result, f"{side}_points"))
            colors = getattr(result, f"{side}_colors")
            keep = np.flatnonzero(static_mask(len(points), result.objects, side))
            total = len(keep)
            # in random order: any prefix is a uniform subsample (the viewer draws one while orbiting)
            keep = rng.permutation(keep)[:max_points]
            write_points_ply(tmp / f"{side}.ply", points[keep], grey(None if colors is None else colors[keep],
                                                                       len(keep)))
            info["sides"][side] = {"points": int(len(keep)), "static_points": int(total),
                                   "working_points": int(len(points))}
        (tmp / "preview.json").write_text(json.dumps(info, indent=2))
        dest = job_dir / "preview"
        shutil.rmtree(dest, ignore_errors=True)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return info


def remove_previews(job_dir: Path) -> None:
    """What an earlier attempt left (a redelivered job starts over cleanly)."""
    job_dir = Path(job_dir)
    shutil.rmtree(job_dir / "preview", ignore_errors=True)
    for p in job_dir.glob(".preview-*"):
        shutil.rmtree(p, ignore_errors=True)
