"""The API contract of /v1/scenes: pydantic models (see service/routers/scenes.py)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field

from service.schemas import Job, Summary


class SceneReference(BaseModel):
    visit: int = Field(description="0: the scan uploaded with the scene; k: revisit k, promoted.")
    revisit_id: str | None = Field(None, description="The promoted revisit's job id (null for visit 0).")
    kind: str = Field(description="Format of the stored reference (a promoted one is a PLY point cloud).")
    size: int
    sha256: str
    has_poses: bool = Field(description="Poses uploaded with the reference: used by revisits sent without poses.")
    since: datetime | None = None


class ScenePromotion(BaseModel):
    visit: int
    revisit_id: str | None = None
    since: datetime | None = None


class SceneLinks(BaseModel):
    self: str
    revisits: str = Field(description="POST a rescan here.")
    history: str
    objects: str
    reference: str = Field(description="POST {\"revisit_id\": ...} here to promote a revisit.")


class Scene(BaseModel):
    id: str
    label: str | None
    metadata: dict | None = Field(description="The JSON object given at creation.")
    created_at: datetime
    updated_at: datetime
    reference: SceneReference
    references: list[ScenePromotion] = Field(description="Every reference the scene has had, oldest first.")
    revisits: int = Field(description="Revisits submitted so far (the last visit number).")
    links: SceneLinks


class SceneList(BaseModel):
    items: list[Scene]
    next_cursor: str | None = Field(description="Pass as ?cursor= for the next page; null on the last.")


class HistoryEntry(BaseModel):
    visit: int
    compare_to: Literal["reference", "previous"]
    baseline_visit: int = Field(description="The visit it was compared to (0: the first reference).")
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    summary: Summary | None
    job: Job


class SceneHistory(BaseModel):
    scene_id: str
    reference: SceneReference
    references: list[ScenePromotion]
    items: list[HistoryEntry] = Field(description="Every revisit in visit order.")


class Motion(BaseModel):
    distance_m: float
    rotation_deg: float


class ObjectState(BaseModel):
    visit: int = Field(description="0: the first reference; k: revisit k.")
    name: str | None = Field(description="\"reference\", or the revisit's job id.")
    present: bool
    event: Literal["seen", "unchanged", "moved", "added", "removed", "absent"] = Field(
        description="What happened since the visit before (seen: the first state known).")
    source: Literal["observed", "inferred"] = Field(
        description="observed: the visit's result reported the object; inferred: not reported, so it stands "
        "as at that visit's baseline.")
    object_id: int | None = Field(description="The object's id in the visit's result.json (observed only).")
    centroid: list[float] | None = Field(None, description="Where it stands (m, the scene's frame).")
    bbox_min: list[float] | None = None
    bbox_max: list[float] | None = None
    seen_points: int | None = None
    transform: list[list[float]] | None = Field(
        description="4x4, row-major: carries the object's points where it was first seen onto where it stands "
        "at this visit (the visits' transforms chained); null when absent or not known.")
    motion_since_previous: Motion | None = None


class TrackedObject(BaseModel):
    id: int
    moves: int = Field(description="How many times it moved (states with event moved).")
    present: bool = Field(description="Present at the last visit.")
    first_seen: int | None
    centroid: list[float] | None = Field(description="Where it stands at the last visit where present.")
    states: list[ObjectState]


class TrackedObjectList(BaseModel):
    visits: list[int] = Field(description="The succeeded revisits the tracks are made of.")
    items: list[TrackedObject]


class PromoteRequest(BaseModel):
    revisit_id: str = Field(pattern=r"^[0-9a-f]{32}$", description="A succeeded revisit of this scene.")


class SceneForm(BaseModel):
    """The multipart form of POST /v1/scenes (documented; parsed as a stream)."""

    reference: bytes = Field(description="The reference scan: the formats and units of POST /v1/jobs's reference.",
                             json_schema_extra={"format": "binary"})
    poses: bytes | None = Field(None, description="The reference's camera poses (JSON, as for jobs); revisits "
                                "sent without poses are rendered from them.", json_schema_extra={"format": "binary"})
    label: str | None = Field(None, max_length=500, description="Free text, e.g. site-a/room-3; filter with ?label=.")
    metadata: str | None = Field(None, description="A JSON object (at most 64 KiB) kept with the scene.")
    config: str | None = Field(None, description="The pipeline's config (JSON object) for the scene's revisits "
                               "(a revisit's own config replaces it).")


class RevisitForm(BaseModel):
    """The multipart form of POST /v1/scenes/{id}/revisits (documented; parsed as a stream)."""

    rescan: bytes = Field(description="The new scan of the scene (the formats of POST /v1/jobs); need not be "
                          "aligned: the alignment stage puts it in the reference's frame.",
                          json_schema_extra={"format": "binary"})
    poses: bytes | None = Field(None, description="The rescan's poses (JSON); default: the reference's.",
                                json_schema_extra={"format": "binary"})
    rescan_to_reference: bytes | None = Field(None, description="A 4x4 rescan-to-reference transform, as for jobs.",
                                              json_schema_extra={"format": "binary"})
    compare_to: Literal["reference", "previous"] | None = Field(
        None, description="reference (default): the scene's reference now; previous: the last succeeded revisit.")
    config: str | None = Field(None, description="The pipeline's config (JSON object); default: the scene's.")
    callback_url: str | None = Field(None, description="As for jobs: a signed POST when the revisit ends.")
    label: str | None = Field(None, max_length=500, description="Free text; default: the scene's label.")
