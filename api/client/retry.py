"""How a client of the lidartouch service waits on an overloaded server (503 with ``Retry-After``).

One policy for every client: the Python client of the service (:mod:`api.client.service`) and the
trainer's pose source on it (:mod:`api.client.poses`). A 503 is retried at most ``retries``
times, each after the server's ``Retry-After`` (capped at ``max_wait_s``) stretched by a random
``jitter`` so that clients refused together do not come back together; then the 503 is the answer.
"""

from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass(frozen=True)
class RetryPolicy:
    """retries: 503 answers retried before giving up; max_wait_s: the longest wait honoured (s);
    jitter: each wait is Retry-After x (1 + jitter x U(0, 1)); default_wait_s: the wait when the
    server sent no usable Retry-After."""

    retries: int = 3
    max_wait_s: float = 30.0
    jitter: float = 0.5
    default_wait_s: float = 1.0

    def wait_s(self, retry_after: str | None, rng: random.Random | None = None) -> float:
        """Seconds to wait before the next try, from the answer's ``Retry-After`` (delta seconds)."""
        try:
            base = float(retry_after) if retry_after is not None else self.default_wait_s
        except ValueError:
            base = self.default_wait_s
        if not base >= 0:   # NaN or negative
            base = self.default_wait_s
        u = (rng or random).random()
        return min(self.max_wait_s, base) * (1.0 + self.jitter * u)


def gave_up(what: str, retries: int, detail: str) -> str:
    """The one-line message of a client that stops retrying an overloaded server."""
    return f"{what}: the service is overloaded (503 after {retries} retries): {detail}"
