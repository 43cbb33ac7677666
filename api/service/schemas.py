"""Request and response bodies of the HTTP API (JSON)."""

from __future__ import annotations

import math
from datetime import UTC, datetime

from pydantic import BaseModel, ConfigDict, Field, field_validator

from api.service.jobs import JobState
from geoservice.posebuild import Smoother
from geoservice.types import PoseMethod, PoseStatus, RelativePose


class ErrorOut(BaseModel):
    detail: str = Field(description="what is wrong, in one line")


# The error answers of the endpoints that take uploads (for their OpenAPI ``responses``).
UPLOAD_ERRORS = {413: {"model": ErrorOut, "description": "request too large"},
                 415: {"model": ErrorOut, "description": "not multipart, or a part of the wrong type"},
                 422: {"model": ErrorOut,
                       "description": "a field that cannot be used (undecodable, wrong calibration)"}}
NO_MODEL_ERROR = {503: {"model": ErrorOut, "description": "this server has no depth model"}}


class PoseOut(BaseModel):
    """A relative pose: T maps points of the TARGET camera frame into the SOURCE camera frame (metres)."""

    T: list[list[float]] | None = Field(description="4x4 row-major, target camera -> source camera; null on failure")
    status: PoseStatus = Field(description="ok and smoothed carry a usable T")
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


class PosePairsIn(BaseModel):
    """Many pairs of one drive at once, read from the pose cache only (a trainer's batch)."""

    model_config = ConfigDict(extra="forbid")
    drive: str = Field(min_length=1, max_length=512, description="drive name as in the cache (date/drive, "
                                                                  "sequences/NN) or its path under the data root")
    pairs: list[tuple[int, int]] = Field(min_length=1, max_length=4096,
                                         description="[target, source] frame pairs, target != source, frames >= 0")
    method: PoseMethod = Field("smoothed", description="which pose of the cache")

    @field_validator("pairs")
    @classmethod
    def _pairs(cls, v: list[tuple[int, int]]) -> list[tuple[int, int]]:
        for t, s in v:
            if t < 0 or s < 0 or t > 10_000_000 or s > 10_000_000:
                raise ValueError(f"frames must lie in 0..10000000, got [{t}, {s}]")
            if t == s:
                raise ValueError(f"target and source must differ, got [{t}, {s}]")
        return v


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

    drive: str = Field(min_length=1, max_length=512, examples=["kitti_raw/2011_09_26/2011_09_26_drive_0009_sync"],
                       description="path of the drive relative to the data root, or its name (date/drive)")
    offsets: list[int] = Field([-1, 1], min_length=1, max_length=16, description="source offsets of the pairs")
    graph_offsets: list[int] = Field([], max_length=16, description="extra offsets for the pose graph only")
    beams: int = Field(4, ge=1, le=256, description="LiDAR beams kept for the 3D points")
    smooth: Smoother = "gtsam"
    oxts_priors: bool = False
    workers: int | None = Field(None, ge=1, le=256, description="worker processes (capped by the server)")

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
