"""Error answers: always JSON ``{"detail": "one line"}``, never a stack trace.

Bad data (:class:`~geoservice.errors.DataError`) is 422 with its message; request validation is
422 with the first problem in words (and the list in ``errors``); anything unexpected is logged
with its traceback on the server and answered 500 with an id to find it in the log.
"""

from __future__ import annotations

import logging
import uuid

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Route

from api.service.pose_lookup import NotFound
from api.service.traffic.security import PathError
from geoservice.errors import DataError

log = logging.getLogger("lidartouch.service")


def _where(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or "request"


def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
              for e in exc.errors()]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    detail = f"{_where(first['loc'])}: {first['msg']}"
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more problems)"
    return JSONResponse({"detail": " ".join(detail.split()), "errors": errors}, status_code=422)


def _data_error(request: Request, exc: DataError) -> JSONResponse:
    return JSONResponse({"detail": request.app.state.service.redact(str(exc))}, status_code=422)


def _path_error(request: Request, exc: PathError) -> JSONResponse:
    return JSONResponse({"detail": f"drive: {exc}"}, status_code=422)


def _not_found(request: Request, exc: NotFound) -> JSONResponse:
    return JSONResponse({"detail": request.app.state.service.redact(str(exc))}, status_code=404)


def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    ref = uuid.uuid4().hex[:12]
    log.error("internal error %s on %s %s", ref, request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": f"internal error (reference {ref} in the server log)"}, status_code=500)


async def _http_error(request: Request, exc: StarletteHTTPException):
    """FastAPI's answer, except that a 405 lists in ``Allow`` every method of the path (Starlette lists
    those of the first route of the path only, e.g. POST for GET + POST /v1/pose-jobs)."""
    if exc.status_code != 405:
        return await http_exception_handler(request, exc)
    methods: set[str] = set()
    for route in request.app.routes:
        if isinstance(route, Route) and route.methods and route.path_regex.match(request.url.path):
            methods |= route.methods
    return JSONResponse({"detail": "Method Not Allowed"}, status_code=405,
                        headers={"Allow": ", ".join(sorted(methods))})


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(DataError, _data_error)
    app.add_exception_handler(PathError, _path_error)
    app.add_exception_handler(NotFound, _not_found)
    app.add_exception_handler(Exception, _unexpected)
