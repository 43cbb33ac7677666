"""Multipart form fields shared by the endpoints (as FastAPI dependencies, so the OpenAPI schema lists them)."""

from __future__ import annotations

from typing import Annotated

from fastapi import File, Form, HTTPException, Query, UploadFile

from api.service.io import uploads
from api.service.io.inputs import GeometryUploads, field_problem
from api.service.io.schemas import DRIVE_PATTERN

DriveQuery = Annotated[str, Query(min_length=1, max_length=512, json_schema_extra={"pattern": DRIVE_PATTERN},
                                  description="drive name as in the pose cache (date/drive, sequences/NN) or its path "
                                              "relative to the data root")]
FrameQuery = Annotated[int, Query(ge=0, le=10_000_000)]

ScanFile = Annotated[UploadFile | None, File(description="KITTI velodyne .bin of the (target) frame")]
CalibFile = Annotated[UploadFile | None, File(
    description="KITTI raw calib_cam_to_cam.txt (with calib_velo), or a KITTI odometry calib.txt alone")]
CalibVeloFile = Annotated[UploadFile | None, File(description="KITTI raw calib_velo_to_cam.txt")]
SparseFile = Annotated[UploadFile | None, File(description="KITTI depth PNG (uint16, metres x 256) of the "
                                                           "(target) frame, instead of scan")]


def _focal(what: str):
    return Annotated[float | None, Form(gt=0, le=1e6, allow_inf_nan=False, description=what)]


def _centre(what: str):
    return Annotated[float | None, Form(ge=-1e6, le=1e6, allow_inf_nan=False, description=what)]


Fx = _focal("focal length x, px (with sparse_depth, instead of calib)")
Fy = _focal("focal length y, px")
Cx = _centre("principal point x, px")
Cy = _centre("principal point y, px")
Beams = Annotated[int, Form(ge=0, le=256, description="LiDAR beams kept (the official choice of rings; 0 = all)")]


async def geometry_fields(scan: ScanFile = None, calib: CalibFile = None, calib_velo: CalibVeloFile = None,
                          sparse_depth: SparseFile = None,
                          fx: Fx = None, fy: Fy = None, cx: Cx = None, cy: Cy = None) -> GeometryUploads:
    """The LiDAR / calibration fields: 422 for a combination that cannot work, 415 for a wrong part type."""
    given = [v for v in (fx, fy, cx, cy) if v is not None]
    problem = field_problem(scan is not None, calib is not None, calib_velo is not None, sparse_depth is not None,
                            len(given))
    if problem:
        raise HTTPException(422, problem)
    return GeometryUploads(
        scan=await uploads.read_file(scan, "scan", uploads.SCAN),
        calib=await uploads.read_file(calib, "calib", uploads.TEXT),
        calib_velo=await uploads.read_file(calib_velo, "calib_velo", uploads.TEXT),
        sparse_depth=await uploads.read_file(sparse_depth, "sparse_depth", uploads.DEPTH_PNG),
        intrinsics=(fx, fy, cx, cy) if len(given) == 4 else None)


def beams_or_all(beams: int) -> int | None:
    return None if beams == 0 else beams
