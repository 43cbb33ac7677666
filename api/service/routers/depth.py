"""``POST /v1/depth``: the depth network on an uploaded frame, or the classical completion of its
LiDAR (``model=classical``, no network); ``GET /v1/models``."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, HTTPException, Query, Request, UploadFile
from fastapi.responses import JSONResponse, Response

from api.service.io import inputs, render, uploads
from api.service.io.fields import Beams, DriveQuery, FrameQuery, beams_or_all, geometry_fields
from api.service.io.inputs import GeometryUploads
from api.service.io.schemas import NO_MODEL_ERROR, UPLOAD_ERRORS, DepthStats, ErrorOut, ModelOut, ModelsOut
from api.service.io.uploads import require_multipart
from api.service.pose_lookup import NotFound
from api.service.state import ServiceState, State, add_queue_time
from api.service.traffic.admission import request_timeout
from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import (
    AccumulateParams,
    accumulated_map,
    accumulated_returns,
    complete_accumulated,
)
from geoservice.depth.completion import complete
from geoservice.depth.sparsify import SparsifyParams
from geoservice.types import SparseDepth

router = APIRouter(prefix="/v1", tags=["depth"])

CLASSICAL = "classical"
# Past frames a request may add: each costs a scan read and its share of the filters (~40 ms).
MAX_ACCUMULATE = 20
# What model=classical answers with: the best-measured completion of docs/geometry.md.
CLASSICAL_INFO = {"method": "ground", "description": "ring interpolation of the scan's kept beams (inverse depth "
                  "linear between the rings per column, the ground plane below the lowest), no learning: the "
                  "baseline of a learned model"}
ModelName = Annotated[Literal["default", "classical"],
                      Query(description="'default': the server's network (LIDARTOUCH_CHECKPOINT); 'classical': the "
                                        "classical completion of the uploaded scan (no network; needs scan + calib)")]


@router.get("/models", response_model=ModelsOut, summary="the depth models this server answers with")
def models(state: State) -> ModelsOut:
    classical = ModelOut(name=CLASSICAL, needs_lidar=True, info=CLASSICAL_INFO)
    if state.model is None:
        return ModelsOut(models=[classical])
    return ModelsOut(models=[ModelOut(name="default", needs_lidar=state.model.needs_lidar, info=state.model.info),
                             classical])


@dataclass(frozen=True)
class _Answer:
    body: bytes | dict
    media_type: str
    model_s: float
    waited_s: float


def _predict(state: ServiceState, image_bytes: bytes, geo: GeometryUploads, beams: int | None, fmt: str,
             preview: bool, classical: bool) -> _Answer:
    limit = state.settings.max_image_pixels
    rgb = inputs.image(image_bytes, "image", limit)
    h, w = rgb.shape[:2]
    lidar = inputs.lidar_input(geo, (w, h), beams, limit)
    if classical:
        if not isinstance(lidar.sparse, SparseDepth):
            raise HTTPException(422, "model=classical completes a scan: send scan with calib")
        t0 = time.perf_counter()
        depth = complete(lidar.sparse, CLASSICAL_INFO["method"])
        model_s, waited_s, info, max_depth = time.perf_counter() - t0, 0.0, {"name": CLASSICAL, **CLASSICAL_INFO}, None
    else:
        model = state.model   # a LiDAR model without LiDAR was refused before decoding (depth())
        depth, model_s, waited_s = model.predict(rgb, lidar.sparse, lidar.K)
        info, max_depth = model.info, model.info.get("max_depth")
    return _answer(depth, lidar.depth_map, fmt, preview, info, max_depth, model_s, waited_s)


def _answer(depth, lidar_map, fmt: str, preview: bool, info: dict, max_depth: float | None, model_s: float,
            waited_s: float) -> _Answer:
    """The body of a depth map in the asked format."""
    if preview:
        return _Answer(render.preview_png(depth, max_depth), "image/png", model_s, waited_s)
    if fmt == "npy":
        return _Answer(render.npy(depth), render.NPY_MEDIA_TYPE, model_s, waited_s)
    if fmt == "json":
        stats = render.depth_stats(depth, lidar_map)
        return _Answer(DepthStats(**stats, model_ms=round(model_s * 1000, 3), model=info).model_dump(),
                       "application/json", model_s, waited_s)
    return _Answer(render.depth_png(depth), "image/png", model_s, waited_s)


def _drive_depth(state: ServiceState, name: str, frame: int, accumulate: int, beams: int, fmt: str,
                 preview: bool) -> _Answer:
    drive, poses = state.poses.trajectory(name)
    if frame not in set(drive.scan_frames):
        raise NotFound(f"{drive.name} has no scan {frame}")
    t0 = time.perf_counter()
    params = AccumulateParams.for_completion(Window(accumulate, 0))
    acc = accumulated_returns(drive, frame, poses, params, SparsifyParams(beams=beams))
    size = drive.calibration.image_size
    depth = complete_accumulated(acc.returns, size, CLASSICAL_INFO["method"], drive.calibration.K)
    info = {"name": CLASSICAL, **CLASSICAL_INFO, "accumulate": str(params.window), "drive": drive.name,
            "frame": frame, "window_frames": acc.frames}
    return _answer(depth, accumulated_map(acc.returns, size), fmt, preview, info, None, time.perf_counter() - t0, 0.0)


@router.get("/depth", dependencies=[Depends(request_timeout)], response_class=Response,
            summary="the classical completion of a frame of a pose-cache drive with the beams of its past frames",
            responses={200: {"description": "as POST /v1/depth", "model": DepthStats,
                             "content": {"image/png": {}, render.NPY_MEDIA_TYPE: {}}},
                       404: {"model": ErrorOut, "description": "unknown drive or frame, or a drive without poses"},
                       422: {"model": ErrorOut, "description": "invalid parameters"}})
async def drive_depth(request: Request, state: State,
                      drive: DriveQuery, frame: FrameQuery,
                      accumulate: Annotated[int, Query(ge=0, le=MAX_ACCUMULATE,
                                                       description="past frames whose beams join the frame's")] = 5,
                      beams: Annotated[int, Query(ge=1, le=64)] = 4,
                      model: Annotated[Literal["classical"], Query(description="classical only: no network "
                                                                               "reads a drive on the server")]
                      = "classical",
                      format: Annotated[Literal["png", "npy", "json"], Query(description="answer format")] = "png",
                      preview: Annotated[bool, Query(description="a colourised PNG instead")] = False) -> Response:
    answer = await state.compute(request, "sparse_depth", _drive_depth, state, drive, frame, accumulate, beams,
                                 format, preview)
    request.state.compute_s = answer.model_s
    state.metrics.compute.labels("depth_classical").observe(answer.model_s)
    if isinstance(answer.body, dict):
        return JSONResponse(answer.body)
    return Response(answer.body, media_type=answer.media_type)


@router.post("/depth", dependencies=[Depends(require_multipart), Depends(request_timeout)],
             response_class=Response,
             summary="depth map of a frame (PNG/JPEG), optionally with its LiDAR scan or sparse depth",
             responses={200: {"description": "KITTI depth PNG (uint16, metres x 256; default), float32 .npy "
                                             "(format=npy), statistics (format=json) or a colour preview "
                                             "(preview=true)",
                              "model": DepthStats, "content": {"image/png": {}, render.NPY_MEDIA_TYPE: {}}},
                        **UPLOAD_ERRORS, **NO_MODEL_ERROR})
async def depth(request: Request, state: State,
                image: Annotated[UploadFile, File(description="the rectified colour image: PNG, JPEG or .npy "
                                                              "(H, W, 3) uint8 RGB (no decoding)")],
                geo: Annotated[GeometryUploads, Depends(geometry_fields)],
                beams: Beams = 4,
                format: Annotated[Literal["png", "npy", "json"], Query(description="answer format")] = "png",
                preview: Annotated[bool, Query(description="a colourised PNG instead of the depth values (format is "
                                                                     "then not used)")] = False,
                model: ModelName = "default",
                ) -> Response:
    classical = model == CLASSICAL
    if classical and geo.scan is None:
        raise HTTPException(422, "model=classical completes a scan: send scan with calib")
    if not classical and state.model is None:
        raise HTTPException(503, "this server has no depth model (start it with LIDARTOUCH_CHECKPOINT); "
                                 "model=classical needs none")
    if not classical and state.model.needs_lidar and not geo.has_lidar:   # refused before any decoding
        raise HTTPException(422, "this model needs LiDAR: send scan with calib, or sparse_depth")
    if not classical and state.model.needs_intrinsics and geo.calib is None and geo.intrinsics is None:
        raise HTTPException(422, "this model back-projects its LiDAR: send calib, or fx, fy, cx and cy")
    image_bytes = await uploads.read_file(image, "image", uploads.IMAGE)
    answer = await state.compute(request, "sparse_depth" if classical else "depth", _predict, state, image_bytes, geo,
                                 beams_or_all(beams), format, preview, classical)
    request.state.compute_s = answer.model_s
    add_queue_time(request, answer.waited_s)
    state.metrics.compute.labels("depth_classical" if classical else "depth_model").observe(answer.model_s)
    if isinstance(answer.body, dict):
        return JSONResponse(answer.body)
    return Response(answer.body, media_type=answer.media_type)
