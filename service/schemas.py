"""The API contract: pydantic models of what the service answers."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class Progress(BaseModel):
    stage: str | None = Field(None, description="Pipeline stage now running (load, views, render, detect, "
                              "supervoxels, descriptors, registration, optimization, objects); null while queued.")
    fraction: float = Field(0.0, ge=0, le=1, description="Overall processing progress (uploads are not counted).")


class JobError(BaseModel):
    code: str = Field(description="Machine-readable, e.g. unreadable_file, empty_geometry, bad_poses, timeout, "
                      "attempts_exhausted, internal_error.")
    message: str


class Summary(BaseModel):
    objects: int
    moved: int
    added: int
    removed: int
    changed: int


class InputFile(BaseModel):
    kind: str = Field(description="Format sniffed from the first bytes (ply, obj, glb, off, pcd, xyz, npy, e57, las, "
                      "laz, json), or rgbd for a zip of an RGB-D frame folder (size and sha256 are the zip's).")
    size: int
    sha256: str


class JobLinks(BaseModel):
    self: str
    events: str
    cancel: str
    result: str
    archive: str
    files: str = Field(description="Prefix of the result folder's files, e.g. {files}/objects/0_rescan.ply.")


class Job(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    status: JobStatus
    label: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    progress: Progress
    attempts: int
    error: JobError | None
    summary: Summary | None
    timings_s: dict[str, float] = Field(default_factory=dict, description="Seconds per pipeline stage (last attempt).")
    cancel_requested: bool = False
    inputs: dict[str, InputFile] = Field(default_factory=dict)
    links: JobLinks


class JobList(BaseModel):
    items: list[Job]
    next_cursor: str | None = Field(description="Pass as ?cursor= for the next page; null on the last.")


class ProblemDetail(BaseModel):
    """RFC 9457 problem details (served as application/problem+json)."""

    model_config = ConfigDict(extra="allow")

    type: str
    title: str
    status: int
    detail: str
    code: str | None = None
    instance: str | None = None


class Health(BaseModel):
    status: Literal["ok", "unavailable"]
    checks: dict[str, str] = Field(default_factory=dict)


class JobForm(BaseModel):
    """The multipart form of POST /v1/jobs (documented; parsed as a stream)."""

    reference: bytes = Field(description="Reference scan (PLY, OBJ, GLB, OFF, PCD, XYZ, NPY, E57, LAS or LAZ), or a zip "
                             "of an RGB-D frame folder (checked before the job exists: 413 archive_too_large, "
                             "422 bad_archive / bad_rgbd).",
                             json_schema_extra={"format": "binary"})
    rescan: bytes = Field(description="Rescan (same formats).", json_schema_extra={"format": "binary"})
    poses: bytes | None = Field(None, description="The pipeline's poses JSON.", json_schema_extra={"format": "binary"})
    rescan_to_reference: bytes | None = Field(None, description="4x4 rescan-to-reference transform (JSON, or 16 numbers as text).",
                                              json_schema_extra={"format": "binary"})
    config: str | None = Field(None, description="The pipeline's config as a JSON object; unknown keys are refused (422).")
    callback_url: str | None = Field(None, description="Gets a signed POST (Standard Webhooks) when the job ends.")
    label: str | None = Field(None, max_length=500, description="Free text, e.g. site/room; filter with ?label=.")
