"""``POST /v1/pose`` (the pose of an uploaded pair), ``GET /v1/poses`` (cached, or computed on a miss) and
``POST /v1/poses/batch`` (many cached pairs of a drive at once)."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Annotated

from fastapi import APIRouter, Depends, File, HTTPException, Query, Request, UploadFile

from api.service.io import inputs, uploads
from api.service.io.fields import Beams, DriveQuery, FrameQuery, beams_or_all, geometry_fields
from api.service.io.inputs import GeometryUploads
from api.service.io.schemas import (
    OVERLOAD_ERROR,
    UPLOAD_ERRORS,
    CachedPoseOut,
    CachedPosesOut,
    ErrorOut,
    PoseOut,
    PosePairsIn,
)
from api.service.io.uploads import require_multipart
from api.service.state import ServiceState, State
from api.service.traffic.admission import request_timeout
from geoservice.errors import DataError
from geoservice.poses.estimate import PoseBuildParams, estimate_pose
from geoservice.types import PoseMethod, RelativePose

router = APIRouter(prefix="/v1", tags=["poses"])

DEFAULT_BEAMS = PoseBuildParams().beams
ImageFile = Annotated[UploadFile, File(description="rectified colour image: PNG, JPEG or .npy (H, W, 3) uint8 RGB")]


def _pose(state: ServiceState, target: bytes, source: bytes, geo: GeometryUploads,
          beams: int | None) -> tuple[RelativePose, float]:
    limit = state.settings.max_image_pixels
    # Grey, decoded as a build decodes the PNG files of a drive: the same bytes give the same pose.
    grey_t = inputs.image(target, "image_target", limit, grey=True)
    grey_s = inputs.image(source, "image_source", limit, grey=True)
    if grey_t.shape != grey_s.shape:
        raise DataError("image_source", f"is {grey_s.shape[1]}x{grey_s.shape[0]} but image_target is "
                                        f"{grey_t.shape[1]}x{grey_t.shape[0]}")
    h, w = grey_t.shape
    lidar = inputs.lidar_input(geo, (w, h), beams, limit)
    t0 = time.perf_counter()
    pose = estimate_pose(grey_t, grey_s, lidar.depth_map, lidar.K, replace(PoseBuildParams(), beams=beams))
    return pose, time.perf_counter() - t0


@router.post("/pose", dependencies=[Depends(require_multipart), Depends(request_timeout)], response_model=PoseOut,
             summary="metric pose (target camera -> source camera) of an image pair, from the target's LiDAR",
             description="SIFT on both grey images, matches, 3D points from the target's N-beam LiDAR, RANSAC PnP: "
                         "the raw pose of a pair exactly as `lidartouch poses build` computes it (method pnp).",
             responses={**UPLOAD_ERRORS, **OVERLOAD_ERROR})
async def pose(request: Request, state: State, image_target: ImageFile, image_source: ImageFile,
               geo: Annotated[GeometryUploads, Depends(geometry_fields)],
               beams: Beams = DEFAULT_BEAMS) -> PoseOut:
    if not geo.has_lidar:
        raise HTTPException(422, "the target's LiDAR is needed: send scan with calib, or sparse_depth with "
                                 "calib or fx/fy/cx/cy")
    if geo.calib is None and geo.intrinsics is None:
        raise HTTPException(422, "intrinsics are needed: send calib, or fx, fy, cx, cy")
    target = await uploads.read_file(image_target, "image_target", uploads.IMAGE)
    source = await uploads.read_file(image_source, "image_source", uploads.IMAGE)
    p, seconds = await state.compute(request, "pose", _pose, state, target, source, geo, beams_or_all(beams))
    request.state.compute_s = seconds
    state.metrics.compute.labels("pose").observe(seconds)
    return PoseOut.of(p)


@router.get("/poses", response_model=CachedPoseOut, dependencies=[Depends(request_timeout)],
            summary="the pose of a pair of a drive: from the pose cache, or computed now on a miss",
            responses={404: {"model": ErrorOut, "description": "unknown drive or frame"},
                       422: {"model": ErrorOut, "description": "invalid parameters"}, **OVERLOAD_ERROR})
async def get_pose(request: Request, state: State,
                   drive: DriveQuery, target: FrameQuery, source: FrameQuery,
                   method: Annotated[PoseMethod, Query(description="which pose of the cache")] = "smoothed",
                   compute: Annotated[bool, Query(description="compute the raw PnP pose on a cache miss")] = True,
                   ) -> CachedPoseOut:
    t0 = time.perf_counter()
    name, p, cached = await state.compute(request, "pose", state.poses.lookup, drive, target, source, method, compute)
    if not cached:
        request.state.compute_s = time.perf_counter() - t0 - getattr(request.state, "queue_s", 0.0)
        state.metrics.compute.labels("pose").observe(request.state.compute_s)
    state.metrics.pose_lookups.labels("cache" if cached else "computed").inc()
    return _served(state, p, name, target, source, cached)


def _served(state: ServiceState, p: RelativePose, drive: str, target: int, source: int, cached: bool
            ) -> CachedPoseOut:
    """A pose as the service answers it: server paths in its reason redacted."""
    out = PoseOut.of(p).model_dump() | {"reason": state.redact(p.reason)}
    return CachedPoseOut(**out, drive=drive, target=target, source=source, cached=cached)


@router.post("/poses/batch", response_model=CachedPosesOut, dependencies=[Depends(request_timeout)],
             summary="the cached poses of many pairs of a drive (null where the cache has none)",
             responses={404: {"model": ErrorOut, "description": "unknown drive"},
                        422: {"model": ErrorOut, "description": "invalid body"}, **OVERLOAD_ERROR})
async def get_poses(request: Request, state: State, body: PosePairsIn) -> CachedPosesOut:
    name, poses = await state.compute(request, "pose", state.poses.lookup_many, body.drive, body.pairs, body.method)
    return CachedPosesOut(drive=name, poses=[None if p is None else _served(state, p, name, t, s, True)
                                             for (t, s), p in zip(body.pairs, poses, strict=True)])
