"""The app factory: routers, middlewares, error handlers and the lifespan of one service instance."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI
from fastapi_offline import FastAPIOffline
from starlette.formparsers import MultiPartParser

from api.service.io.uploads import BodyLimitMiddleware
from api.service.openapi import install_contract
from api.service.routers import depth, health, jobs, poses, sparse_depth
from api.service.settings import Settings, load_settings
from api.service.state import ServiceState
from api.service.traffic.admission import AdmissionMiddleware
from api.service.traffic.errors import install_error_handlers
from api.service.traffic.metrics import MetricsMiddleware
from api.service.traffic.security import ApiKeyMiddleware, require_api_key
from api.version import package_version

DESCRIPTION = """Classical-geometry poses and sparse depth from a camera and a few-beam LiDAR, and depth from a
LiDARTouch network. Images are PNG/JPEG, scans KITTI velodyne `.bin`, calibration KITTI text files, depth maps KITTI
depth PNGs (uint16, metres x 256). Poses map points of the TARGET camera frame into the SOURCE camera frame.
Every error is JSON `{"detail": "..."}` saying what is wrong."""


def create_app(settings: Settings) -> FastAPI:
    """An app for ``settings``; loads the model now (ValueError / DataError for a bad checkpoint)."""
    state = ServiceState.open(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await state.start()
        try:
            yield
        finally:
            await state.stop()

    # FastAPI's own /docs and /redoc load Swagger UI and ReDoc from a CDN: blank in an air-gapped
    # deployment. FastAPIOffline serves the copies its package ships (under /static-offline-docs).
    app = FastAPIOffline(title="lidartouch", description=DESCRIPTION, version=package_version(), lifespan=lifespan)
    app.state.service = state
    install_error_handlers(app)
    install_contract(app, settings)
    app.include_router(health.router)
    secured = [Depends(require_api_key)]
    for module in (depth, sparse_depth, poses, jobs):
        app.include_router(module.router, dependencies=secured)
    # Added innermost first: metrics see every answer, the key is checked before the size and the
    # admission, and none reads a body it refuses.
    app.add_middleware(AdmissionMiddleware, gates=state.gates)
    app.add_middleware(BodyLimitMiddleware, limit=settings.max_upload_bytes)
    app.add_middleware(ApiKeyMiddleware, keys=settings.api_keys)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)
    # Uploaded files stay in memory up to the body limit (which bounds them): Starlette's default
    # spools a part over 1 MiB (a scan, an image as .npy) to a temporary file and reads it back.
    MultiPartParser.spool_max_size = max(MultiPartParser.spool_max_size, settings.max_upload_bytes)
    return app


def create_app_from_env() -> FastAPI:
    """The factory uvicorn calls in every worker of ``lidartouch serve --workers N``."""
    return create_app(load_settings())
