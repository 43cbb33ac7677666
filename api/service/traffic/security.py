"""Authentication by API key, and confinement of client-given paths to the data root."""

from __future__ import annotations

import secrets
from pathlib import Path, PurePosixPath
from typing import Annotated

from fastapi import HTTPException, Request, Security
from fastapi.security import APIKeyHeader

from api.service.traffic.asgi import drain, send_json_error

API_KEY_HEADER = "X-API-Key"

api_key_scheme = APIKeyHeader(name=API_KEY_HEADER, auto_error=False,
                              description="one of the keys of LIDARTOUCH_API_KEYS (when the server has keys)")


class PathError(ValueError):
    """A client path that is not allowed (absolute, ``..``, outside the root); str() says why."""


def key_problem(keys: tuple[str, ...], given: str | None) -> str | None:
    """Why ``given`` is refused for a server with ``keys`` (None: accepted). Constant-time compare."""
    if not keys:
        return None
    if not given:
        return f"missing API key: send it in the {API_KEY_HEADER} header"
    ok = False
    for k in keys:  # every key is compared, so the time does not tell which prefix matched
        ok |= secrets.compare_digest(k.encode(), given.encode())
    return None if ok else "invalid API key"


def require_api_key(request: Request, key: Annotated[str | None, Security(api_key_scheme)]) -> None:
    """Route dependency: 401 unless the request carries a configured key. (The key middleware
    already refused such requests before their body was read; this documents the scheme in the
    OpenAPI schema and protects routers mounted without the middleware.)"""
    problem = key_problem(request.app.state.service.settings.api_keys, key)
    if problem:
        raise HTTPException(401, problem, headers={"WWW-Authenticate": API_KEY_HEADER})


def confine(root: Path, relative: str) -> Path:
    """``root / relative`` resolved, refusing absolute paths, ``..``, and symlinks out of ``root``."""
    if not relative or "\x00" in relative or "\\" in relative:
        raise PathError("must be a non-empty path relative to the data root, with / separators")
    rel = PurePosixPath(relative)
    if rel.is_absolute() or relative.startswith("~"):
        raise PathError("must be relative to the data root, not absolute")
    if any(part == ".." for part in rel.parts):
        raise PathError("must not contain '..'")
    if any(len(part.encode()) > 255 for part in rel.parts) or len(relative) > 1024:
        raise PathError("is too long (names of at most 255 bytes, 1024 in all)")
    root = root.resolve()
    path = (root / rel).resolve()
    if path != root and root not in path.parents:
        raise PathError("leads outside the data root (through a symbolic link)")
    return path


class ApiKeyMiddleware:
    """Refuse ``/v1`` requests without a valid key before their body is read (401)."""

    def __init__(self, app, keys: tuple[str, ...], prefix: str = "/v1") -> None:
        self.app, self.keys, self.prefix = app, keys, prefix

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and self.keys and scope["path"].startswith(self.prefix):
            given = next((v.decode("latin-1") for k, v in scope["headers"] if k == API_KEY_HEADER.lower().encode()),
                         None)
            problem = key_problem(self.keys, given)
            if problem:
                await drain(receive)
                await send_json_error(send, 401, problem, {"WWW-Authenticate": API_KEY_HEADER})
                return
        await self.app(scope, receive, send)
