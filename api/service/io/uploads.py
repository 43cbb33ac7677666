"""Reading uploads: the request size limit (413), the request and part content types (415).

What the bytes hold is checked later, where they are decoded (:mod:`api.service.io.inputs`, 422).
"""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import HTTPException, Request, UploadFile
from starlette.types import ASGIApp, Receive, Scope, Send

from api.service.traffic.asgi import DRAIN_LIMIT, drain, send_json_error

# Part content types that say nothing about the content: accepted for every field.
_GENERIC = {"", "application/octet-stream", "binary/octet-stream", "application/x-www-form-urlencoded"}


def too_large_message(limit: int) -> str:
    return (f"request body is larger than this server's limit of {limit / 2 ** 20:g} MiB "
            "(LIDARTOUCH_MAX_UPLOAD_MB)")


class BodyLimitMiddleware:
    """413 for a request body over ``limit`` bytes: at once when Content-Length says so, else as
    soon as the streamed body passes the limit."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = next((v for k, v in scope["headers"] if k == b"content-length"), None)
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await send_json_error(send, 400, "Content-Length is not a number")
                return
            if size > self.limit:
                await drain(receive, min(size, DRAIN_LIMIT))
                await send_json_error(send, 413, too_large_message(self.limit))
                return
        seen = 0

        async def limited() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    if message.get("more_body", False):
                        await drain(receive)
                    raise HTTPException(413, too_large_message(self.limit))
            return message

        await self.app(scope, limited, send)


def require_multipart(request: Request) -> None:
    """Route dependency: 415 unless the request is ``multipart/form-data``."""
    ctype = request.headers.get("content-type", "")
    if ctype.split(";")[0].strip().lower() != "multipart/form-data":
        shown = ctype.split(";")[0].strip() or "none"
        raise HTTPException(415, f"expected a multipart/form-data request (files as form fields), got {shown}")


@dataclass(frozen=True)
class Kind:
    """What a file field holds: its name in messages and the part content types it accepts."""

    what: str
    types: frozenset[str]
    prefixes: tuple[str, ...] = ()

    def accepts(self, ctype: str) -> bool:
        return ctype in _GENERIC or ctype in self.types or ctype.startswith(self.prefixes)


IMAGE = Kind("a PNG, JPEG or .npy image", frozenset({"image/png", "image/jpeg", "image/jpg", "image/pjpeg",
                                                     "application/x-npy"}))
DEPTH_PNG = Kind("a KITTI depth PNG (16-bit)", frozenset({"image/png"}))
SCAN = Kind("a KITTI velodyne .bin scan", frozenset({"application/x-binary"}), ("application/x-",))
TEXT = Kind("a KITTI calibration text file", frozenset(), ("text/",))


async def read_file(upload: UploadFile | None, field: str, kind: Kind) -> bytes | None:
    """The bytes of a file field (None when absent); 415 for a part declared as another type, 422 for
    an empty file or a plain form value where a file is expected."""
    if upload is None:
        return None
    if isinstance(upload, str | bytes):
        raise HTTPException(422, f"field {field}: expected a file upload ({kind.what}), got a plain form value")
    ctype = (upload.content_type or "").split(";")[0].strip().lower()
    if not kind.accepts(ctype):
        raise HTTPException(415, f"field {field}: content type {ctype} is not {kind.what}")
    data = await upload.read()
    if not data:
        raise HTTPException(422, f"field {field}: the file is empty")
    return data
