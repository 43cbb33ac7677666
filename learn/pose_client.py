"""Poses from the lidartouch HTTP service instead of a pose cache file.

:class:`HttpPoseSource` has the ``get`` of :class:`geoservice.posecache.PoseCache`, so the trainer
reads poses through ``GET /v1/poses`` of a running ``lidartouch serve`` exactly as it reads them from
a file. Plain ``urllib``: the learning module does not depend on the web stack.
"""

from __future__ import annotations

import json
import math
import time
import urllib.error
import urllib.parse
import urllib.request

import numpy as np

from geoservice.errors import DataError
from geoservice.types import POSE_METHODS, PoseMethod, PoseStatus, RelativePose


class HttpPoseSource:
    """Relative poses served by ``base_url`` (e.g. ``http://127.0.0.1:8000``).

    ``get`` returns None when the service has no such pose (404: unknown drive or frames); any other
    failure (unreachable server, refused key, server error) raises DataError naming the URL. A
    connection error is retried ``retries`` times, ``backoff_s`` apart, doubling.
    """

    def __init__(self, base_url: str, api_key: str | None = None, method: str = "smoothed", timeout_s: float = 120.0,
                 retries: int = 2, backoff_s: float = 0.5) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url must start with http:// or https://, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.method = method
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s

    def __repr__(self) -> str:
        return f"HttpPoseSource({self.base_url!r}, method={self.method!r})"

    def close(self) -> None:
        """Nothing to release (one connection per request); there for the PoseCache interface."""

    def __enter__(self) -> HttpPoseSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _url(self, drive: str, target: int, source: int, method: str) -> str:
        query = urllib.parse.urlencode({"drive": drive, "target": int(target), "source": int(source),
                                        "method": method})
        return f"{self.base_url}/v1/poses?{query}"

    def _fetch(self, url: str) -> dict | None:
        headers = {"Accept": "application/json"}
        if self.api_key:
            headers["X-API-Key"] = self.api_key
        delay = self.backoff_s
        for attempt in range(self.retries + 1):
            try:
                with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=self.timeout_s) as r:
                    return json.loads(r.read().decode("utf-8"))
            except urllib.error.HTTPError as exc:
                if exc.code == 404:
                    return None
                raise DataError(url, f"the pose service answered {exc.code}: {_detail(exc)}") from None
            except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
                if attempt == self.retries:
                    reason = getattr(exc, "reason", exc)
                    raise DataError(url, f"the pose service cannot be reached ({reason})") from None
                time.sleep(delay)
                delay *= 2
            except (ValueError, UnicodeDecodeError):
                raise DataError(url, "the pose service did not answer JSON") from None
        return None  # not reached

    def get(self, drive: str, target: int, source: int, method: str | None = None) -> RelativePose | None:
        """The pose T (target camera -> source camera) of a pair, or None when the service has none."""
        url = self._url(drive, target, source, method or self.method)
        body = self._fetch(url)
        return None if body is None else pose_from_json(body, int(target), int(source))


def _detail(exc: urllib.error.HTTPError) -> str:
    try:
        return str(json.loads(exc.read().decode("utf-8")).get("detail", exc.reason))
    except (ValueError, UnicodeDecodeError, AttributeError):
        return str(exc.reason)


def _method(value) -> PoseMethod:
    if value not in POSE_METHODS:
        raise ValueError(f"unknown pose method {value!r}")
    return value


def pose_from_json(body: dict, target: int, source: int) -> RelativePose:
    """A RelativePose from the JSON of ``GET /v1/poses``."""
    def matrix(v, n: int) -> np.ndarray | None:
        if v is None:
            return None
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (n, n):
            raise ValueError(f"expected a {n}x{n} matrix, got shape {a.shape}")
        return a

    try:
        rmse = body.get("rmse_px")
        return RelativePose(target=int(body.get("target", target)), source=int(body.get("source", source)),
                            T=matrix(body.get("T"), 4), status=PoseStatus(body["status"]),
                            method=_method(body["method"]),
                            inliers=int(body.get("inliers", 0)), inlier_ratio=float(body.get("inlier_ratio", 0.0)),
                            rmse_px=math.nan if rmse is None else float(rmse),
                            correspondences=int(body.get("correspondences", 0)),
                            covariance=matrix(body.get("covariance"), 6), reason=str(body.get("reason", "")))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(None, f"the pose service answered a pose that cannot be read ({exc})") from None
