"""The API contract: pydantic models of what the service answers."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


# the values of progress.stage: the pipeline's stages in the order they run (the last three only for
# the baseline methods), and "done" once the pipeline has finished (a test keeps this to pipeline.STAGES)
PROGRESS_STAGES = ("load", "alignment", "views", "render", "detect", "supervoxels", "descriptors", "registration",
                   "optimization", "objects", "taneja", "ransac-inliers", "c2c", "done")


class Progress(BaseModel):
    stage: str | None = Field(None, description="The pipeline stage running now, one of: " + ", ".join(
        PROGRESS_STAGES[:-1]) + " (the last three for baseline methods only); \"done\" once the pipeline has "
        "finished (the result is being written, or the job has succeeded); null while queued. A string, not an "
        "enum: a later pipeline may add stages.", examples=["registration"])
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
    files: str = Field(description="The result folder's file listing (GET); each file is {files}/{path}, "
                       "e.g. {files}/objects/0_rescan.ply.")


class JobScene(BaseModel):
    """The scene a revisit job belongs to (POST /v1/scenes/{id}/revisits)."""

    id: str
    visit: int = Field(description="The revisit's number in its scene: 1, 2, ...")
    compare_to: Literal["reference", "previous"]
    baseline_visit: int = Field(description="The visit it is compared to: 0 the first reference, k revisit k "
                                "(a promoted reference, or the previous visit).")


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
    scene: JobScene | None = Field(None, description="Set for a scene's revisit; null for a pair job.")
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
    code: str = Field(description="Machine-readable; type is https://objects-can-move.dev/problems/{code}. "
                      "E.g. not_found, unauthorized, bad_config, range_not_satisfiable, broker_unavailable.")
    instance: str | None = Field(None, description="The request path.")


class Health(BaseModel):
    status: Literal["ok", "unavailable"]
    checks: dict[str, str] = Field(default_factory=dict)


class JobForm(BaseModel):
    """The multipart form of POST /v1/jobs (documented; parsed as a stream)."""

    reference: bytes = Field(description="The earlier scan: a triangle mesh (PLY, OBJ, GLB/glTF binary, OFF) or a point "
                             "cloud (PLY without faces, PCD, XYZ/TXT with 3 or 6 columns, NPY N x 3 or N x 6, E57 "
                             "with one or several scans, LAS/LAZ), in metres, z up; or a zip of an RGB-D frame folder "
                             "(7-Scenes, 3RScan or the generic layout; fused by TSDF, its frames' poses the views; "
                             "checked before the job exists: 413 archive_too_large, 422 bad_archive / bad_rgbd); the "
                             "format is sniffed from the first bytes (not the file name); at most "
                             "OCM_MAX_UPLOAD_BYTES (415/413 otherwise).", json_schema_extra={"format": "binary"})
    rescan: bytes = Field(description="The new scan: the same formats and units. Need not be aligned to the reference "
                          "(the alignment stage finds its pose).", json_schema_extra={"format": "binary"})
    poses: bytes | None = Field(None, description="Camera poses (JSON): row-major 4x4 camera-to-world matrices in "
                                "metres, convention opencv (default) or opengl, optional intrinsics per frame; "
                                "without it viewpoints are generated.", json_schema_extra={"format": "binary"})
    rescan_to_reference: bytes | None = Field(None, description="A 4x4 rescan-to-reference transform, row-major, "
                                              "metres: JSON (list of lists or {\"matrix\": ...}) or 16 numbers as "
                                              "text; applied first, the alignment starts from it.",
                                              json_schema_extra={"format": "binary"})
    config: str | None = Field(None, description="The pipeline's config as a JSON object (`ocm config` prints the "
                               "defaults); unknown keys, values out of this service's bounds or nesting deeper than "
                               "32 levels are refused (422 bad_config).")
    callback_url: str | None = Field(None, description="http(s) URL that gets a signed POST (Standard Webhooks) when "
                                     "the job ends; loopback, private and link-local targets are refused (422).")
    label: str | None = Field(None, max_length=500, description="Free text, e.g. site-a/room-3; filter with ?label=.")


class ResultFile(BaseModel):
    """One regular file of a job's result folder."""

    path: str = Field(description="Relative to the result folder, e.g. objects/0_rescan.ply.")
    size: int = Field(ge=0, description="Bytes.")
    content_type: Literal["application/json", "application/octet-stream"] = Field(
        description="What GET {href} answers with (PLY point files are application/octet-stream).")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the content (hex).")
    href: str = Field(description="Where to GET it: /v1/jobs/{id}/files/{path}.")


class ResultFileList(BaseModel):
    """The result folder's regular files (symbolic links are neither followed nor listed), sorted by path."""

    items: list[ResultFile]
