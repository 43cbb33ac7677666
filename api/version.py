"""The installed version of the lidartouch package (for ``--version``, the OpenAPI document, /healthz)."""

from __future__ import annotations

from functools import cache
from importlib.metadata import PackageNotFoundError, version


@cache
def package_version() -> str:
    try:
        return version("lidartouch")
    except PackageNotFoundError:
        return "unknown"
