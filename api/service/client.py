"""The Python client of a lidartouch service: httpx, with the overload policy of :mod:`learn.retry`.

A 503 with ``Retry-After`` (a full queue, a deadline passed) is retried after that many seconds with
jitter, a bounded number of times; then :class:`ServiceBusy` says so in one line. Any other answer is
returned as it is.
"""

from __future__ import annotations

import io
import random
import time
from typing import Any

import httpx
import numpy as np

from api.service.admission import TIMEOUT_HEADER
from learn.retry import RetryPolicy, gave_up


class ServiceBusy(RuntimeError):
    """The service stayed overloaded for every retry of the policy."""


class ServiceClient:
    """Requests to ``base_url`` (``http://host:port``); ``api_key`` sent as ``X-API-Key``;
    ``deadline_s`` sent as ``X-Request-Timeout`` (how long a request may queue on the server)."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 120.0,
                 policy: RetryPolicy | None = None, deadline_s: float | None = None, seed: int | None = None) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        if deadline_s is not None:
            headers[TIMEOUT_HEADER] = f"{deadline_s:g}"
        self.http = httpx.Client(base_url=base_url, timeout=timeout_s, headers=headers)
        self.policy = policy or RetryPolicy()
        self.rng = random.Random(seed)
        self.retried = 0

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """The answer to ``method path`` (httpx keyword arguments), 503s retried per the policy;
        :class:`ServiceBusy` after the last retry."""
        for attempt in range(self.policy.retries + 1):
            r = self.http.request(method, path, **kwargs)
            if r.status_code != 503 or "Retry-After" not in r.headers:
                return r
            if attempt == self.policy.retries:
                break
            self.retried += 1
            time.sleep(self.policy.wait_s(r.headers.get("Retry-After"), self.rng))
        raise ServiceBusy(gave_up(f"{method} {path}", self.policy.retries, _detail(r)))

    def depth(self, files: dict, **params: Any) -> np.ndarray:
        """(H, W) float32 depth in metres of a frame (``files``: the multipart fields of ``/v1/depth``:
        image, and scan + calib or sparse_depth); other answers raise httpx.HTTPStatusError."""
        r = self.request("POST", "/v1/depth", files=files, params={**params, "format": "npy"})
        r.raise_for_status()
        return np.load(io.BytesIO(r.content), allow_pickle=False)


def _detail(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail", r.reason_phrase))
    except ValueError:
        return r.reason_phrase

