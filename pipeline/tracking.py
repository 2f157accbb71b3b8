"""Object identity across the visits of a scene: :func:`track_objects`.

A scene has a reference (visit 0) and revisits 1, 2, ... Each revisit was compared to a
*baseline* visit (the reference, a promoted revisit, or the previous visit), and its result
(``result.json`` and ``objects/``) is in the scene's frame: every rescan is aligned to the
reference, and a promoted revisit's aligned rescan keeps that frame. So one object's points at
different visits can be compared directly.

The visits are taken in order. Each changed object of a visit is linked to a tracked object:

- with a baseline side (moved, removed, changed): the tracked object whose points at the
  baseline visit (its first points carried by its transform at that visit, or what was seen of
  it there) overlap the changed object's baseline-side points best, if at least
  ``MIN_OVERLAP`` of the smaller set lies within ``NEAR_M`` of the other; else a new tracked
  object that stood there at the baseline visit;
- added: a tracked object absent at the baseline visit whose last known points overlap the added
  points (it came back), else a new tracked object.

A tracked object that the visit does not report stands as it stood at the baseline visit.
Its transform at a visit carries its first points (where it was first seen) onto where it stands:
a move's transform chained onto its transform at the baseline visit. Each state says what
happened since the visit before (``moved`` when it stands more than ``MOVE_M`` or ``MOVE_DEG``
elsewhere), so "moved three times" is ``moves == 3``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

NEAR_M = 0.05
MIN_OVERLAP = 0.3
MOVE_M = 0.05
MOVE_DEG = 5.0


@dataclass
class VisitObject:
    """A changed object of one visit's result: ``change``, ``transform`` (4x4 or None),
    ``reference`` / ``rescan`` points (N, 3) m or None (baseline side / this visit's side)."""

    id: int
    change: str
    transform: np.ndarray | None
    reference: np.ndarray | None
    rescan: np.ndarray | None


@dataclass
class Visit:
    """``index`` (1, 2, ...), ``baseline`` (the visit index compared to; 0 = the first
    reference), ``name`` (a job id or folder name) and the changed objects."""

    index: int
    baseline: int
    name: str
    objects: list[VisitObject]


def _read_ply_points(path: Path) -> np.ndarray:
    from .io import _read_ply
    vertices, _, _ = _read_ply(path)
    return np.asarray(vertices, dtype=float)


def load_visit(result_dir: str | Path, index: int, baseline: int, name: str) -> Visit:
    """A :class:`Visit` from a result folder (result.json and its objects/ point files)."""
    result_dir = Path(result_dir)
    data = json.loads((result_dir / "result.json").read_text())
    objs = []
    for o in data.get("objects", []):
        sides = {}
        for side in ("reference", "rescan"):
            s = o.get(side)
            sides[side] = _read_ply_points(result_dir / s["points"]) if s else None
        t = o.get("transform")
        objs.append(VisitObject(int(o["id"]), o["change"], None if t is None else np.asarray(t, dtype=float),
                                sides["reference"], sides["rescan"]))
    return Visit(index, baseline, name, objs)


def overlap(a: np.ndarray | None, b: np.ndarray | None, near: float = NEAR_M) -> float:
    """Share of the smaller of the two point sets within ``near`` (m) of the other; 0 if either is empty."""
    if a is None or b is None or not len(a) or not len(b):
        return 0.0
    small, large = (a, b) if len(a) <= len(b) else (b, a)
    d, _ = cKDTree(large).query(small, distance_upper_bound=near)
    return float(np.isfinite(d).mean())


@dataclass
class State:
    present: bool | None            # None: not known at this visit
    points: np.ndarray | None = None
    transform: np.ndarray | None = None
    source: str = "inferred"        # observed: the visit reported it; inferred: as at the baseline
    object_id: int | None = None    # the visit's result object it is (observed only)


@dataclass
class Track:
    id: int
    first_points: np.ndarray
    states: dict[int, State] = field(default_factory=dict)


def _rotation_deg(m: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(m[:3, :3]) - 1) / 2, -1, 1))))


def _moved(a: State, b: State, first_points: np.ndarray) -> tuple[bool, float, float]:
    """Whether the object stands elsewhere at ``b`` than at ``a``: by the transforms when both are
    known (its first points' centroid carried by each), else by the centroids of its points."""
    if a.transform is not None and b.transform is not None:
        rel = b.transform @ np.linalg.inv(a.transform)
        c = a.transform[:3, :3] @ first_points.mean(axis=0) + a.transform[:3, 3]
        dist = float(np.linalg.norm(rel[:3, :3] @ c + rel[:3, 3] - c))
        deg = _rotation_deg(rel)
    else:
        dist, deg = float(np.linalg.norm(b.points.mean(axis=0) - a.points.mean(axis=0))), 0.0
    return dist > MOVE_M or deg > MOVE_DEG, dist, deg


def _carried(first_points: np.ndarray, s: State) -> np.ndarray | None:
    """Where the object stands in state ``s``: its first points carried by the state's transform
    (what was seen of it when the transform is not known)."""
    if not s.present:
        return None
    if s.transform is not None:
        return first_points @ s.transform[:3, :3].T + s.transform[:3, 3]
    return s.points


def track_objects(visits: list[Visit]) -> list[Track]:
    """Link the changed objects of ``visits`` (in order of ``index``) into tracked objects."""
    visits = sorted(visits, key=lambda v: v.index)
    baselines = {0: None, **{v.index: v.baseline for v in visits}}
    order = [0] + [v.index for v in visits]
    tracks: list[Track] = []

    def at(t: Track, u: int) -> State:
        return t.states.get(u) or State(None)

    def fill_back(t: Track, upto: int) -> None:
        """States of earlier visits that did not report it: as at their baseline."""
        for u in order:
            if u >= upto:
                break
            if u not in t.states and baselines.get(u) is not None and baselines[u] in t.states:
                s = t.states[baselines[u]]
                t.states[u] = State(s.present, s.points, s.transform)

    for v in visits:
        b = v.baseline
        claimed: dict[int, tuple[State, int]] = {}
        for o in v.objects:
            if o.reference is not None:      # seen at the baseline: match its points there
                best, score = None, 0.0
                for t in tracks:
                    s = at(t, b)
                    if s.present and t.id not in claimed:
                        sc = max(overlap(_carried(t.first_points, s), o.reference), overlap(s.points, o.reference))
                        if sc > score:
                            best, score = t, sc
                if best is None or score < MIN_OVERLAP:
                    best = Track(len(tracks), o.reference)
                    best.states[b] = State(True, o.reference, np.eye(4), "observed")
                    fill_back(best, v.index)
                    tracks.append(best)
                base = at(best, b)
                if o.change == "removed":
                    new = State(False, None, None, "observed")
                elif o.change == "moved" and o.transform is not None:
                    chained = None if base.transform is None else o.transform @ base.transform
                    new = State(True, o.rescan if o.rescan is not None else base.points, chained, "observed")
                else:   # changed in place
                    new = State(True, o.rescan if o.rescan is not None else base.points, base.transform, "observed")
                claimed[best.id] = (new, o.id)
            else:                            # added: maybe one that was gone came back
                best, score = None, 0.0
                for t in tracks:
                    s = at(t, b)
                    if t.id in claimed or s.present:
                        continue
                    last = next((t.states[u] for u in reversed(order) if u in t.states and t.states[u].present),
                                None)
                    sc = 0.0 if last is None else max(overlap(_carried(t.first_points, last), o.rescan),
                                                      overlap(last.points, o.rescan))
                    if sc > score:
                        best, score, lastpos = t, sc, last
                if best is None or score < MIN_OVERLAP:
                    best = Track(len(tracks), o.rescan)
                    tracks.append(best)
                    fill_back(best, v.index)
                    transform = np.eye(4)
                else:       # back where it was last seen: its transform there
                    transform = lastpos.transform if score >= 0.5 else None
                claimed[best.id] = (State(True, o.rescan, transform, "observed"), o.id)
        for t in tracks:
            if t.id in claimed:
                t.states[v.index] = claimed[t.id][0]
                t.states[v.index].object_id = claimed[t.id][1]  # noqa: the result's object id
            elif b in t.states:
                s = t.states[b]
                t.states[v.index] = State(s.present, s.points, s.transform)
    return tracks


def track_dict(t: Track, visit_names: dict[int, str]) -> dict:
    """A tracked object as JSON: its states at every visit where known, what happened since the
    visit before, and the number of moves."""
    states, prev, moves = [], None, 0
    for u in sorted(t.states):
        s = t.states[u]
        if s.present is None:
            continue
        event = "seen" if prev is None else "unchanged"
        motion = None
        if prev is not None:
            if prev.present and not s.present:
                event = "removed"
            elif not prev.present and s.present:
                event = "added"
            elif not prev.present and not s.present:
                event = "absent"
            else:
                moved, dist, deg = _moved(prev, s, t.first_points)
                motion = {"distance_m": round(dist, 4), "rotation_deg": round(deg, 2)}
                if moved:
                    event = "moved"
                    moves += 1
        elif s.present and u > 0 and s.source == "observed":
            event = "added"
        entry = {"visit": u, "name": visit_names.get(u), "present": bool(s.present), "event": event,
                 "source": s.source, "object_id": s.object_id}
        where = _carried(t.first_points, s)
        if where is not None and len(where):
            entry.update(centroid=np.round(where.mean(axis=0), 4).tolist(),
                         bbox_min=np.round(where.min(axis=0), 4).tolist(),
                         bbox_max=np.round(where.max(axis=0), 4).tolist(),
                         seen_points=int(len(s.points)) if s.points is not None else 0)
        entry["transform"] = None if s.transform is None or not s.present else np.round(s.transform, 6).tolist()
        if motion is not None:
            entry["motion_since_previous"] = motion
        states.append(entry)
        prev = s
    last = states[-1] if states else None
    return {"id": t.id, "moves": moves, "present": bool(last and last["present"]),
            "first_seen": states[0]["visit"] if states else None,
            "centroid": last.get("centroid") if last else None, "states": states}


def tracks_json(visits: list[Visit], visit_names: dict[int, str] | None = None) -> list[dict]:
    """Every tracked object of the visits as JSON (see :func:`track_dict`)."""
    names = {0: "reference", **{v.index: v.name for v in visits}, **(visit_names or {})}
    return [track_dict(t, names) for t in track_objects(visits)]
