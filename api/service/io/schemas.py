"""Request and response bodies of the HTTP API (JSON)."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, field_validator

from api.service.jobs.store import JobState
from geoservice.poses.estimate import Smoother
from geoservice.types import PoseMethod, PoseStatus, RelativePose


class ValidationProblem(BaseModel):
    loc: list[str] = Field(description="where: the part of the request and the field")
    msg: str
    type: str


class ErrorOut(BaseModel):
    """Every error answer of the service."""

    detail: str = Field(description="what is wrong, in one line")
    errors: list[ValidationProblem] | None = Field(None, description="request validation errors: every problem "
                                                                     "(absent for other errors)")


# The error answers of the endpoints that take uploads (for their OpenAPI ``responses``).
UPLOAD_ERRORS = {413: {"model": ErrorOut, "description": "request too large"},
                 415: {"model": ErrorOut, "description": "not multipart, or a part of the wrong type"},
                 422: {"model": ErrorOut,
                       "description": "a field that cannot be used (undecodable, wrong calibration)"}}
RETRY_AFTER = {"Retry-After": {"description": "seconds after which the queue should have room",
                               "schema": {"type": "integer"}}}
OVERLOADED = "the queue of this kind of work is full, or the request waited past its deadline (Retry-After)"
OVERLOAD_ERROR = {503: {"model": ErrorOut, "description": OVERLOADED, "headers": RETRY_AFTER}}
NO_MODEL_ERROR = {503: {"model": ErrorOut, "description": f"this server has no depth model; or {OVERLOADED}",
                        "headers": RETRY_AFTER}}


class PoseOut(BaseModel):
    """A relative pose: T maps points of the TARGET camera frame into the SOURCE camera frame (metres)."""

    T: list[list[float]] | None = Field(description="4x4 row-major, target camera -> source camera; null on failure")
    status: PoseStatus = Field(description="ok, few_inliers, smoothed and dropped_by_smoothing carry a usable T")
    method: PoseMethod = Field(description="pnp (raw RANSAC PnP), filtered or smoothed (GTSAM pose graph)")
    usable: bool
    translation_m: float | None = Field(description="|t| in metres")
    inliers: int
    inlier_ratio: float
    rmse_px: float | None
    correspondences: int
    covariance: list[list[float]] | None = Field(description="6x6, GTSAM Pose3 tangent (rotation rad, translation m)")
    reason: str

    @classmethod
    def of(cls, p: RelativePose) -> PoseOut:
        finite = math.isfinite(p.rmse_px)
        return cls(T=None if p.T is None else p.T.tolist(), status=p.status, method=p.method, usable=p.usable,
                   translation_m=None if p.T is None else p.translation_norm, inliers=p.inliers,
                   inlier_ratio=p.inlier_ratio, rmse_px=p.rmse_px if finite else None,
                   correspondences=p.correspondences,
                   covariance=None if p.covariance is None else p.covariance.tolist(), reason=p.reason)


class CachedPoseOut(PoseOut):
    drive: str
    target: int
    source: int
    cached: bool = Field(description="true: read from the pose cache; false: computed now (raw PnP)")


def _json_integer(v):
    """A JSON Schema integer: a number with no fraction (2.0 too), never a string or a boolean
    (pydantic's lax int takes "2" and true, strict int refuses 2.0)."""
    if isinstance(v, str | bool):
        raise ValueError("must be an integer (a JSON number), not a string or a boolean")
    return v


def json_int(**constraints):
    """An integer field type of a JSON body with ``constraints`` (ge, le) in its schema."""
    return Annotated[int, Field(**constraints), BeforeValidator(_json_integer)]


Frame = json_int(ge=0, le=10_000_000)
# A drive under the data root or in the cache: relative, "/"-separated names of at most 255 bytes that
# start with neither "." nor "~" (no "..", no hidden or home paths), no backslash or NUL. The server's
# path confinement (api.service.traffic.security.confine) enforces it, with the reason in words; the pattern
# only says it in the schema.
DRIVE_PATTERN = r"^[^/\\.~\x00][^/\\\x00]{0,254}(/[^/\\.\x00][^/\\\x00]{0,254})*$"
DriveName = Annotated[str, Field(min_length=1, max_length=512, json_schema_extra={"pattern": DRIVE_PATTERN})]
# A source offset of a pose job: non-zero, at most 100 frames away.
Offset = Annotated[int, Field(ge=-100, le=100, json_schema_extra={"not": {"const": 0}}),
                   BeforeValidator(_json_integer)]


class PosePairsIn(BaseModel):
    """Many pairs of one drive at once, read from the pose cache only (a trainer's batch)."""

    model_config = ConfigDict(extra="forbid")
    drive: DriveName = Field(description="drive name as in the cache (date/drive, "
                                                                  "sequences/NN) or its path under the data root")
    pairs: list[tuple[Frame, Frame]] = Field(min_length=1, max_length=4096,
                                             description="[target, source] frame pairs (a frame against itself: "
                                                         "the identity)")
    method: PoseMethod = Field("smoothed", description="which pose of the cache")


class CachedPosesOut(BaseModel):
    drive: str
    poses: list[CachedPoseOut | None] = Field(description="one per requested pair, in order; null where the "
                                                           "cache has no pose of the pair")


class LidarCounts(BaseModel):
    rings: int = Field(description="rings found in the scan from the azimuth wrap")
    points: int
    points_kept: int = Field(description="points on the kept beams")
    points_in_image: int
    pixels: int = Field(description="pixels with a depth after the z-buffer")
    beams_in_image: int
    dropped_nonfinite: int


class SparseDepthOut(BaseModel):
    width: int
    height: int
    beams: int | None
    counts: LidarCounts
    png_base64: str | None = Field(None, description="the KITTI depth PNG, base64 (format=json&png=true)")


class DepthStats(BaseModel):
    width: int
    height: int
    valid_pixels: int
    min_m: float | None
    max_m: float | None
    mean_m: float | None
    median_m: float | None
    p5_m: float | None
    p95_m: float | None
    lidar_pixels: int = Field(description="pixels of the LiDAR input (0 without LiDAR)")
    lidar_abs_rel: float | None = Field(description="mean |depth - lidar| / lidar at the LiDAR pixels")
    lidar_within_10pct: float | None = Field(description="fraction of LiDAR pixels within 10% of the LiDAR depth")
    model_ms: float
    model: dict


class ModelOut(BaseModel):
    name: str
    needs_lidar: bool
    info: dict


class ModelsOut(BaseModel):
    models: list[ModelOut]


class HealthOut(BaseModel):
    status: str
    version: str
    uptime_s: float


class ReadyOut(BaseModel):
    ready: bool
    checks: dict[str, str]


class PoseJobRequest(BaseModel):
    """A pose build of one drive under the data root into the service's pose cache."""

    model_config = ConfigDict(extra="forbid")

    drive: DriveName = Field(examples=["kitti_raw/2011_09_26/2011_09_26_drive_0009_sync"],
                             description="path of the drive relative to the data root, or its name (date/drive)")
    offsets: list[Offset] = Field([-1, 1], min_length=1, max_length=16, json_schema_extra={"uniqueItems": True},
                                  description="source offsets of the pairs")
    graph_offsets: list[Offset] = Field([], max_length=16, json_schema_extra={"uniqueItems": True},
                                        description="extra offsets for the pose graph only")
    beams: json_int(ge=1, le=256) = Field(4, description="LiDAR beams kept for the 3D points")
    smooth: Smoother = "gtsam"
    oxts_priors: StrictBool = False
    workers: json_int(ge=1, le=256) | None = Field(None, description="worker processes (capped by the server)")

    @field_validator("offsets", "graph_offsets")
    @classmethod
    def _offsets(cls, v: list[int]) -> list[int]:
        if any(o == 0 or abs(o) > 100 for o in v):
            raise ValueError("offsets must be non-zero and at most 100 frames away")
        if len(set(v)) != len(v):
            raise ValueError("offsets must not repeat")
        return v


class JobProgress(BaseModel):
    done: int
    total: int
    fraction: float


class PoseJobOut(BaseModel):
    id: str
    state: JobState
    drive: str
    path: str = Field(description="the drive's folder relative to the data root")
    request: dict
    progress: JobProgress
    result: dict | None = Field(description="the build's counts once it succeeded")
    error: str | None
    note: str | None
    interruptions: int = Field(description="server restarts the job lived through while running")
    created: datetime
    started: datetime | None
    finished: datetime | None


class PoseJobsOut(BaseModel):
    jobs: list[PoseJobOut]


def utc(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, tz=UTC)
