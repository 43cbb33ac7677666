"""``POST /v1/sparse-depth``: an uploaded scan reduced to N beams and projected into the image."""

from __future__ import annotations

import base64
import time
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, Form, Query, Request, UploadFile
from fastapi.responses import JSONResponse, Response

from api.service.io import inputs, render, uploads
from api.service.io.fields import Beams, beams_or_all
from api.service.io.schemas import OVERLOAD_ERROR, UPLOAD_ERRORS, LidarCounts, SparseDepthOut
from api.service.io.uploads import require_multipart
from api.service.state import ServiceState, State
from api.service.traffic.admission import request_timeout
from geoservice.errors import DataError

router = APIRouter(prefix="/v1", tags=["geometry"])

Size = Annotated[int | None, Form(ge=1, le=65535, description="image size, px (needed when calib has no S_rect_02, "
                                                              "e.g. an odometry calib.txt)")]


def _sparse(state: ServiceState, scan: bytes, calib: bytes, calib_velo: bytes | None, beams: int | None,
            width: int | None, height: int | None) -> tuple[inputs.LidarDepth, tuple[int, int], float]:
    t0 = time.perf_counter()
    cal = inputs.calibration(calib, calib_velo)
    if (width is None) != (height is None):
        raise DataError(None, "send both width and height, or neither")
    size = (width, height) if width is not None else cal.image_size
    if size is None:
        raise DataError("calib", "gives no image size (no S_rect_02): send width and height")
    if width is not None:
        cal.check_image_size(size, "width/height")
    inputs.check_pixels(size, "width/height" if width is not None else "calib", state.settings.max_image_pixels)
    ld = inputs.lidar_depth(inputs.scan(scan), cal, beams, size)
    return ld, size, time.perf_counter() - t0


@router.post("/sparse-depth", dependencies=[Depends(require_multipart), Depends(request_timeout)],
             response_class=Response,
             summary="N-beam sparse depth of a scan in the rectified colour image",
             responses={200: {"description": "KITTI depth PNG with the counts in X-Lidartouch-* headers, or "
                                             "the counts as JSON (format=json; png=true adds the PNG in base64)",
                              "model": SparseDepthOut, "content": {"image/png": {}}},
                        **UPLOAD_ERRORS, **OVERLOAD_ERROR})
async def sparse_depth(request: Request, state: State,
                       scan: Annotated[UploadFile, File(description="KITTI velodyne .bin")],
                       calib: Annotated[UploadFile, File(description="KITTI raw calib_cam_to_cam.txt (with "
                                                                      "calib_velo) or odometry calib.txt")],
                       calib_velo: Annotated[UploadFile | None, File(description="KITTI raw "
                                                                                  "calib_velo_to_cam.txt")] = None,
                       beams: Beams = 4, width: Size = None, height: Size = None,
                       format: Annotated[Literal["png", "json"], Query(description="answer format")] = "png",
                       png: Annotated[bool, Query(description="with format=json: include the PNG")] = False,
                       ) -> Response:
    scan_b = await uploads.read_file(scan, "scan", uploads.SCAN)
    calib_b = await uploads.read_file(calib, "calib", uploads.TEXT)
    velo_b = await uploads.read_file(calib_velo, "calib_velo", uploads.TEXT)
    ld, (w, h), seconds = await state.compute(request, "sparse_depth", _sparse, state, scan_b, calib_b, velo_b,
                                              beams_or_all(beams), width, height)
    request.state.compute_s = seconds
    state.metrics.compute.labels("sparse_depth").observe(seconds)
    if format == "json":
        body = SparseDepthOut(width=w, height=h, beams=beams_or_all(beams), counts=LidarCounts(**ld.counts),
                              png_base64=base64.b64encode(render.depth_png(ld.depth.depth)).decode() if png else None)
        return JSONResponse(body.model_dump())
    headers = {f"X-Lidartouch-{k.replace('_', '-')}": str(v) for k, v in ld.counts.items()}
    return Response(render.depth_png(ld.depth.depth), media_type="image/png", headers=headers)
