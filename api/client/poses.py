"""Poses from the lidartouch HTTP service instead of a pose cache file.

:class:`HttpPoseSource` is a :class:`learn.data.pose_source.PoseSource`, as
:class:`geoservice.poses.cache.PoseCache` is, so the trainer reads poses from a running ``lidartouch
serve`` exactly as it reads them from a file. A dataset announces its pairs (:meth:`HttpPoseSource.expect`):
they are fetched in blocks through ``POST /v1/poses/batch`` on first use and kept for the process;
other pairs go through ``GET /v1/poses``. Requests go through :class:`api.client.service.ServiceClient`
(httpx, the overload policy of :mod:`api.client.retry`), one client per process: the source is
pickled into the data loader's workers without its connection.
"""

from __future__ import annotations

import bisect
import math
import os
import time

import httpx
import numpy as np

from api.client.retry import RetryPolicy, gave_up
from api.client.service import ServiceBusy, ServiceClient, answer_detail
from geoservice.errors import DataError
from geoservice.types import POSE_METHODS, PoseMethod, PoseStatus, RelativePose


class HttpPoseSource:
    """Relative poses served by ``base_url`` (e.g. ``http://127.0.0.1:8000``).

    ``get`` returns None when the service has no such pose (404: unknown frames; a pair the cache lacks);
    an unknown drive of announced pairs, an unreachable server, a refused key or a server error raise
    DataError naming the URL. A connection error is retried ``retries`` times, ``backoff_s`` apart,
    doubling; an overloaded server (503) as ``overload`` says (:class:`api.client.retry.RetryPolicy`: its
    Retry-After, with jitter, a bounded number of times: :meth:`ServiceClient.request`). ``block``:
    announced pairs fetched per request.
    """

    def __init__(self, base_url: str, api_key: str | None = None, method: str = "smoothed", timeout_s: float = 120.0,
                 retries: int = 2, backoff_s: float = 0.5, block: int = 256,
                 overload: RetryPolicy | None = None) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url must start with http:// or https://, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.method = method
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.block = max(1, int(block))
        self.overload = overload or RetryPolicy()
        # Announced pairs per drive, sorted (block k = pairs k*block .. (k+1)*block - 1); fetched poses,
        # per (drive, t, s, method).
        self._pairs: dict[str, list[tuple[int, int]]] = {}
        self._memo: dict[tuple[str, int, int, str], RelativePose | None] = {}
        self._http: ServiceClient | None = None
        self._http_pid: int | None = None

    def expect(self, drive: str, pairs: list[tuple[int, int]]) -> None:
        """Announce the (target, source) pairs of ``drive`` that will be asked for: each is then fetched
        with the others of its block of ``block`` pairs, in one request, the first time one is asked."""
        self._pairs[drive] = sorted({(int(t), int(s)) for t, s in pairs})

    def _block_of(self, drive: str, pair: tuple[int, int]) -> int | None:
        """The block of an announced pair (None: not announced)."""
        announced = self._pairs.get(drive, [])
        i = bisect.bisect_left(announced, pair)
        return i // self.block if i < len(announced) and announced[i] == pair else None

    def __repr__(self) -> str:
        return f"HttpPoseSource({self.base_url!r}, method={self.method!r})"

    def close(self) -> None:
        """Close this process's connection (a later request opens another)."""
        if self._http is not None:
            self._http.close()
            self._http = None

    def __enter__(self) -> HttpPoseSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _client(self) -> ServiceClient:
        """This process's client (made on first use: a data loader's worker makes its own)."""
        if self._http is None or self._http_pid != os.getpid():
            self._http = ServiceClient(self.base_url, self.api_key, self.timeout_s, self.overload)
            self._http_pid = os.getpid()
        return self._http

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_http": None, "_http_pid": None}

    def _fetch(self, path: str, params: dict | None = None, body: dict | None = None) -> dict | None:
        """The JSON answer of ``GET path?params`` (or ``POST path`` of ``body``); None for a 404."""
        url = f"{self.base_url}{path}"
        delay = self.backoff_s
        for lost in range(self.retries + 1):
            try:
                r = self._client().request("GET" if body is None else "POST", path, params=params, json=body)
                break
            except ServiceBusy as exc:
                raise DataError(url, gave_up("the pose service", exc.retries, exc.detail)) from None
            except httpx.TransportError as exc:
                if lost == self.retries:
                    raise DataError(url, f"the pose service cannot be reached ({exc})") from None
                time.sleep(delay)
                delay *= 2
        if r.status_code == 404:
            return None
        if r.status_code != 200:
            raise DataError(url, f"the pose service answered {r.status_code}: {answer_detail(r)}")
        try:
            return r.json()
        except ValueError:
            raise DataError(url, "the pose service did not answer JSON") from None

    def get(self, drive: str, target: int, source: int, method: str | None = None) -> RelativePose | None:
        """The pose T (target camera -> source camera) of a pair, or None when the service has none."""
        method = method or self.method
        key = (drive, int(target), int(source), method)
        if key in self._memo:
            return self._memo[key]
        block = self._block_of(drive, (int(target), int(source)))
        if block is None:
            body = self._fetch("/v1/poses", {"drive": drive, "target": int(target), "source": int(source),
                                             "method": method})
            return None if body is None else pose_from_json(body, int(target), int(source))
        self._fetch_block(drive, block, method)
        return self._memo[key]

    def _fetch_block(self, drive: str, block: int, method: str) -> None:
        pairs = self._pairs[drive][block * self.block:(block + 1) * self.block]
        url = f"{self.base_url}/v1/poses/batch"
        body = self._fetch("/v1/poses/batch", body={"drive": drive, "pairs": [list(p) for p in pairs],
                                                     "method": method})
        if body is None:
            raise DataError(url, f"the pose service does not know the drive {drive!r}")
        poses = body.get("poses")
        if not isinstance(poses, list) or len(poses) != len(pairs):
            raise DataError(url, "the pose service answered a batch that does not match the pairs asked")
        for (t, s), p in zip(pairs, poses, strict=True):
            self._memo[(drive, t, s, method)] = None if p is None else pose_from_json(p, t, s)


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
