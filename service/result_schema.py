"""result.json, schema version 1, as pydantic models: the contract of ``GET /v1/jobs/{id}/result``.

The pipeline writes the file (``pipeline/result.py``, ``ChangeResult.to_dict``); the service
serves it byte for byte and never imports the pipeline's heavy modules, so the schema lives
here (pydantic only). Fields the pipeline may add later are allowed (JSON Schema's default);
the required ones are what every method writes. A test validates real results against it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, conlist

Vector3 = conlist(float, min_length=3, max_length=3)
Matrix4 = conlist(conlist(float, min_length=4, max_length=4), min_length=4, max_length=4)

SCHEMA_VERSION = 1


class ResultObjectSide(BaseModel):
    """An object's points on one side (metres, the reference scan's frame)."""

    points: str = Field(description="Its point file in the result folder (GET .../files/{points}), "
                        "e.g. objects/0_rescan.ply: binary little-endian PLY, float x y z (+ uchar colour).")
    num_points: int = Field(ge=0)
    centroid: Vector3
    bbox_min: Vector3
    bbox_max: Vector3


class ResultObject(BaseModel):
    id: int = Field(ge=0, description="The object's id (its objects/<id>_*.ply files).")
    change: Literal["moved", "added", "removed", "changed"]
    score: float = Field(ge=0, le=1, description="Moved: the share of its points the transform carries onto the "
                         "other side; otherwise the share the other scan does not explain without motion.")
    transform: Matrix4 | None = Field(description="Moved objects: 4x4 row-major rigid transform carrying the "
                                      "reference-side points onto the rescan-side position; null otherwise.")
    reference: ResultObjectSide | None = Field(description="Where it stood; null for an added object.")
    rescan: ResultObjectSide | None = Field(description="Where it stands; null for a removed object.")


class ResultTransform(BaseModel):
    """One of step 2's dominant rigid motions (reference -> rescan), most supported first."""

    matrix: Matrix4
    inliers: int = Field(ge=0, description="Descriptor matches this motion explains.")


class ResultScanInput(BaseModel):
    kind: str = Field(description="What was read: mesh or points.")
    points: int = Field(ge=0, description="Working points after sampling/thinning.")


class ResultAlignment(BaseModel):
    """The rescan -> reference alignment applied before detection."""

    mode: str | None = Field(None, description="auto, refine or off.")
    method: str | None = Field(None, description="How the pose was found (identity, structure, ...).")
    matrix: Matrix4 | None = Field(None, description="4x4 row-major, rescan -> reference.")
    fitness: float | None = None
    inlier_rmse_m: float | None = None
    overlap: float | None = None
    confidence: float | None = None
    given_transform: bool | None = Field(None, description="True when a rescan_to_reference transform was given.")


class ResultUp(BaseModel):
    """The estimated up direction of the scans."""

    vector: Vector3 | None = None
    axis: str | None = None
    tilt_deg: float | None = None
    method: str | None = Field(None, description="poses or floor.")
    confidence: float | None = None
    turned_to_z_up: bool | None = None


class ResultInputs(BaseModel):
    """What was read and how it was prepared; further keys depend on the method (coverage,
    threshold_m, descriptor, supervoxels, matches, ...)."""

    model_config = ConfigDict(extra="allow")

    reference: ResultScanInput
    rescan: ResultScanInput
    alignment: ResultAlignment | None = None
    up: ResultUp | None = None
    views: int | None = Field(None, description="Viewpoints rendered.")
    poses: str | None = Field(None, description="given or generated.")


class ResultV1(BaseModel):
    """The pipeline's result.json (schema_version 1). All coordinates are in metres in the reference
    scan's frame."""

    model_config = ConfigDict(extra="allow", title="Result")

    schema_version: Literal[1]
    method: str = Field(description="ours, palazzolo, taneja, c2c, ransac-inliers or gt-transforms.")
    frame: Literal["reference"]
    objects: list[ResultObject]
    transforms: list[ResultTransform] = Field(description="Step 2's motion hypotheses (not the objects' "
                                                  "motions: use each moved object's own transform).")
    timings_s: dict[str, float] = Field(description="Seconds per stage, and total.")
    config: dict[str, Any] = Field(description="The complete pipeline configuration used.")
    inputs: ResultInputs
