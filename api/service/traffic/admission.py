"""Admission control: per kind of work, a bounded number of requests in compute and a bounded queue.

Each kind (depth, pose, sparse depth, pose jobs) has its own :class:`Gate`, so one kind's queue never
holds another's requests. :class:`AdmissionMiddleware` takes a request in at the door, before its
upload is read: when its kind holds as many requests as it may (in compute, waiting, or admitted and
on their way), it is refused at once (503 with ``Retry-After``, the seconds its queue needs to drain at
the measured service time): refusing after parsing 64 uploads of 1.3 MB took up to 0.9 s. One that
waits past its deadline (``LIDARTOUCH_REQUEST_DEADLINE_S``, or a client's ``X-Request-Timeout`` when
lower, counted from its arrival) leaves the queue with a 503 before its compute starts. Without bounds
a burst of 200 clients held 200 requests and answered all of them late (docs/service.md).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Annotated, Literal, get_args

import anyio
from fastapi import Header, HTTPException, Request
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from api.service.traffic.metrics import Metrics

Kind = Literal["depth", "pose", "sparse_depth", "jobs"]
KINDS: tuple[Kind, ...] = get_args(Kind)
TIMEOUT_HEADER = "X-Request-Timeout"
# The weight of the newest compute time in the service time's running mean.
EWMA = 0.2


class Overloaded(HTTPException):
    """503 with Retry-After: a full queue, or a deadline passed in it."""

    def __init__(self, kind: str, detail: str, retry_after_s: int) -> None:
        super().__init__(503, detail, headers={"Retry-After": str(retry_after_s)})
        self.kind = kind


@dataclass
class Gate:
    """``concurrency`` requests of one kind in compute at a time, ``queue`` more waiting."""

    kind: str
    concurrency: int
    queue: int
    metrics: Metrics | None = None
    running: int = 0
    waiting: int = 0
    admitted: int = 0           # taken in at the door, not yet at the gate (reading their upload)
    service_s: float = 0.1      # running mean of the compute time, seconds (a first guess until measured)
    _slots: anyio.Semaphore | None = field(default=None, repr=False)

    @property
    def held(self) -> int:
        return self.running + self.waiting + self.admitted

    @property
    def full(self) -> bool:
        """The gate holds as many requests as it may (a new one would be refused)."""
        return self.held >= self.concurrency + self.queue

    def admit(self) -> Overloaded | None:
        """Take a request in at the door (its place counts until it reaches :meth:`slot` or
        :meth:`leave`), or the 503 that refuses it."""
        if self.full:
            return self._refuse_full()
        self.admitted += 1
        return None

    def leave(self) -> None:
        """An admitted request that ends without reaching :meth:`slot` (an invalid upload)."""
        self.admitted -= 1

    def retry_after(self) -> int:
        """Whole seconds for what is in the gate to be served, at least 1."""
        ahead = self.running + self.waiting
        return max(1, math.ceil(ahead * self.service_s / max(1, self.concurrency)))

    def observe(self, seconds: float) -> None:
        """Count a compute time in the service time's running mean."""
        self.service_s += EWMA * (seconds - self.service_s)

    def _refuse(self, reason: str, detail: str) -> Overloaded:
        if self.metrics is not None:
            self.metrics.rejected.labels(self.kind, reason).inc()
        return Overloaded(self.kind, detail, self.retry_after())

    def _refuse_full(self) -> Overloaded:
        return self._refuse("queue_full", f"the {self.kind} queue is full ({self.queue} waiting); retry later")

    def _gauges(self) -> None:
        if self.metrics is not None:
            self.metrics.queued.labels(self.kind).set(self.waiting)
            self.metrics.computing.labels(self.kind).set(self.running)

    def _try_acquire(self) -> bool:
        try:
            self._slots.acquire_nowait()
        except anyio.WouldBlock:
            return False
        return True

    @contextlib.asynccontextmanager
    async def slot(self, deadline_s: float, admitted: bool = False) -> AsyncIterator[float]:
        """Hold a compute slot for the block; yields the seconds waited for it. A free slot is taken at
        once; otherwise the request waits at most ``deadline_s`` seconds (none when that is <= 0). Raises
        :class:`Overloaded` at once when the queue is full, or when the wait ends without a slot (the
        block never runs then). ``admitted``: the request holds a place from :meth:`admit`."""
        if self._slots is None:
            self._slots = anyio.Semaphore(self.concurrency)
        if admitted:
            self.admitted -= 1
        elif self.full:
            raise self._refuse_full()
        t0 = time.perf_counter()
        got = self.waiting == 0 and self._try_acquire()   # a free slot is taken whatever the deadline
        if not got:
            if deadline_s <= 0:
                raise self._refuse("deadline", f"the request's deadline passed before it reached the {self.kind} "
                                               "queue")
            self.waiting += 1
            self._gauges()
            try:
                with anyio.move_on_after(deadline_s):
                    await self._slots.acquire()
                    got = True
            finally:
                self.waiting -= 1
        waited = time.perf_counter() - t0
        if self.metrics is not None:
            self.metrics.queue_wait.labels(self.kind).observe(waited)
        if not got:
            self._gauges()
            raise self._refuse("deadline", f"waited {waited:.2f} s in the {self.kind} queue, past the request's "
                                           f"deadline; its compute never started")
        self.running += 1
        self._gauges()
        try:
            yield waited
        finally:
            self.running -= 1
            self._slots.release()
            self._gauges()


def deadline_of(request: Request | None, default_s: float) -> float:
    """Seconds left to ``request`` before its deadline: ``default_s`` (or the client's
    ``X-Request-Timeout`` when lower, as :func:`request_timeout` checked it) from its arrival."""
    if request is None:
        return default_s
    asked = getattr(request.state, "request_timeout", None)
    limit = default_s if asked is None else min(default_s, asked)
    arrived = getattr(request.state, "arrived", None)
    return limit - (0.0 if arrived is None else time.perf_counter() - arrived)


# float, not float | None: an absent header is None, but the OpenAPI document declares a number only (a
# client cannot send a null header; with "| None" schema-driven clients send the string "null").
TimeoutHeader = Annotated[float, Header(
    gt=0, le=3600, description="seconds this request may wait for compute from its arrival (the server's "
                               "LIDARTOUCH_REQUEST_DEADLINE_S when lower or absent); past it: 503")]


def request_timeout(request: Request, x_request_timeout: TimeoutHeader = None) -> None:
    """Route dependency: declares and checks the ``X-Request-Timeout`` header (a 422 when it is not seconds
    in (0, 3600]) and keeps it for :func:`deadline_of`."""
    request.state.request_timeout = x_request_timeout


# The requests that compute, by method and path: their kind of work.
ROUTES: dict[tuple[str, str], Kind] = {
    ("POST", "/v1/depth"): "depth", ("POST", "/v1/pose"): "pose", ("GET", "/v1/poses"): "pose",
    ("POST", "/v1/poses/batch"): "pose", ("POST", "/v1/sparse-depth"): "sparse_depth",
    ("POST", "/v1/pose-jobs"): "jobs"}
ADMITTED = "admitted_kind"   # request.state: the kind whose gate holds the request's place


def kind_of(scope: Scope) -> Kind | None:
    """The kind of work of a request, from its method and path (``model=classical`` depth is geometry)."""
    kind = ROUTES.get((scope.get("method", ""), scope.get("path", "").rstrip("/") or "/"))
    if kind == "depth" and b"model=classical" in scope.get("query_string", b""):
        return "sparse_depth"
    return kind


class AdmissionMiddleware:
    """Refuses a request whose kind's gate is full before its body is read (503, Retry-After, the
    service's one-line error body); the admitted request's place is released if it never reaches its
    gate."""

    def __init__(self, app: ASGIApp, gates: dict[str, Gate]) -> None:
        self.app, self.gates = app, gates

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = kind_of(scope) if scope["type"] == "http" else None
        gate = self.gates.get(kind) if kind else None
        if gate is None:
            await self.app(scope, receive, send)
            return
        refused = gate.admit()
        if refused is not None:
            await JSONResponse({"detail": refused.detail}, 503, headers=refused.headers)(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        state[ADMITTED] = kind
        try:
            await self.app(scope, receive, send)
        finally:
            if state.pop(ADMITTED, None) is not None:   # never reached the gate
                gate.leave()


def make_gates(concurrency: dict[str, int], queues: dict[str, int], metrics: Metrics | None) -> dict[str, Gate]:
    """One :class:`Gate` per kind."""
    return {k: Gate(k, concurrency[k], queues[k], metrics) for k in KINDS}
