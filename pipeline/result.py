"""The result of a run, and the result folder it is written to.

Folder layout (see README, "Result folder")::

    result.json                 schema below
    objects/<id>_reference.ply  the object's points where it stood (not for added objects)
    objects/<id>_rescan.ply     the object's points where it stands (not for removed objects)
    changes.ply                 both scans; colour by object (static points grey), int
                                properties ``scan`` (0 reference, 1 rescan) and ``object`` (-1 static)
    stages/                     with debug: intermediate results of every stage

Point files are binary little-endian PLY with float x y z (+ uchar colour). All
coordinates are in the reference scan's frame.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import write_points_ply
from .objects import ChangedObject
from .registration import RigidTransform

SCHEMA_VERSION = 1


def _palette(i: int) -> np.ndarray:
    golden = 0.618033988749895
    h = (i * golden) % 1.0
    import colorsys
    return np.array(colorsys.hsv_to_rgb(h, 0.85, 0.95))


def _matrix(m: np.ndarray | None):
    return None if m is None else np.round(np.asarray(m, dtype=float), 6).tolist()


@dataclass
class ChangeResult:
    """What :func:`pipeline.detect_changes` returns.

    objects : discovered objects; transforms : the dominant transforms of step 2;
    timings_s : seconds per stage and "total"; config : the configuration used (JSON dict);
    inputs : what was read; reference_points / rescan_points (N, 3) and their colours: the
    working points, for ``changes.ply``; stages : name -> arrays kept for ``--debug``.
    """

    objects: list[ChangedObject]
    transforms: list[RigidTransform]
    timings_s: dict[str, float]
    config: dict
    inputs: dict
    reference_points: np.ndarray
    rescan_points: np.ndarray
    reference_colors: np.ndarray | None = None
    rescan_colors: np.ndarray | None = None
    method: str = "ours"
    stages: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The result.json content."""
        objs = []
        for o in self.objects:
            entry = {"id": o.id, "change": o.change, "score": o.score, "transform": _matrix(o.transform)}
            for side in ("reference", "rescan"):
                s = getattr(o, side)
                entry[side] = None if s is None else {"points": f"objects/{o.id}_{side}.ply", **s.summary()}
            objs.append(entry)
        return {"schema_version": SCHEMA_VERSION, "method": self.method, "frame": "reference",
                "objects": objs,
                "transforms": [{"matrix": _matrix(t.matrix), "inliers": int(t.inliers)} for t in self.transforms],
                "timings_s": {k: round(float(v), 3) for k, v in self.timings_s.items()},
                "config": self.config, "inputs": self.inputs}

    def summary(self) -> dict:
        """Counts of objects by change type."""
        out = {"objects": len(self.objects), "moved": 0, "added": 0, "removed": 0, "changed": 0}
        for o in self.objects:
            out[o.change] += 1
        return out

    def write(self, out_dir: str | os.PathLike, debug: bool = False) -> Path:
        """Write the result folder (atomic per file); returns its path. An earlier result in the
        folder is replaced: its point files under ``objects/`` and ``stages/`` are removed first."""
        out = Path(out_dir)
        for sub in ("objects", "stages"):
            for old in (out / sub).glob("*.ply"):
                old.unlink()
        (out / "objects").mkdir(parents=True, exist_ok=True)
        for o in self.objects:
            for side in ("reference", "rescan"):
                s = getattr(o, side)
                if s is not None:
                    write_points_ply(out / "objects" / f"{o.id}_{side}.ply", s.points, s.colors)
        self._write_changes(out / "changes.ply")
        if debug:
            for name, (points, extra) in self.stages.items():
                write_points_ply(out / "stages" / f"{name}.ply", points, None, extra)
        tmp = out / "result.json.tmp"
        tmp.write_text(json.dumps(self.to_dict(), indent=2))
        tmp.replace(out / "result.json")
        return out

    def _write_changes(self, path: Path) -> None:
        n_s, n_r = len(self.reference_points), len(self.rescan_points)
        obj = np.full(n_s + n_r, -1, dtype=np.int32)
        for o in self.objects:
            if o.reference is not None:
                obj[o.reference.index] = o.id
            if o.rescan is not None:
                obj[n_s + o.rescan.index] = o.id
        colors = np.full((n_s + n_r, 3), 0.6)
        base = [self.reference_colors, self.rescan_colors]
        for k, (start, n) in enumerate(((0, n_s), (n_s, n_r))):
            if base[k] is not None:
                colors[start:start + n] = 0.35 + 0.4 * base[k].mean(axis=1, keepdims=True)
        for o in self.objects:
            colors[obj == o.id] = _palette(o.id)
        scan = np.r_[np.zeros(n_s, dtype=np.int32), np.ones(n_r, dtype=np.int32)]
        write_points_ply(path, np.concatenate([self.reference_points, self.rescan_points]), colors,
                         {"scan": scan, "object": obj})
