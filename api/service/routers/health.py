"""``/healthz`` (the process answers), ``/readyz`` (model and cache loaded), ``/metrics`` (Prometheus)."""

from __future__ import annotations

import time

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from api.service.io.schemas import HealthOut, ReadyOut
from api.service.state import State
from api.version import package_version

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthOut, summary="liveness: the process answers")
def healthz(state: State) -> HealthOut:
    return HealthOut(status="ok", version=package_version(), uptime_s=round(time.time() - state.started, 3))


@router.get("/readyz", response_model=ReadyOut, responses={503: {"model": ReadyOut, "description": "not ready"}},
            summary="readiness: the model is loaded, the pose cache readable, the job runner alive")
def readyz(state: State) -> JSONResponse:
    ready, checks = state.readiness()
    return JSONResponse(ReadyOut(ready=ready, checks=checks).model_dump(), status_code=200 if ready else 503)


@router.get("/metrics", response_class=Response, summary="Prometheus metrics",
            responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}}})
def metrics(state: State) -> Response:
    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
