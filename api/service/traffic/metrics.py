"""Prometheus metrics of one service instance, and the middleware that times every request.

Each app has its own registry (several apps can live in one process, as in the tests). With
``serve --workers N`` every worker process keeps its own counters: a scrape sees the worker that
answered it.

The middleware also adds a ``Server-Timing`` header to every answer: ``total`` (from the request
to the answer, uploads and encoding included) and, for requests that compute, ``queue`` (waiting for
a compute thread or for the model, which answers one request at a time) and ``compute`` (the model or
the geometry alone), in milliseconds: total - queue - compute is the API's own overhead.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class _JobsCollector:
    """Pose jobs per state, read from the job store at scrape time."""

    def __init__(self, counts: Callable[[], dict[str, int]]) -> None:
        self.counts = counts

    def collect(self):
        g = GaugeMetricFamily("lidartouch_pose_jobs", "Pose jobs in the job store, by state", labels=["state"])
        for state, n in sorted(self.counts().items()):
            g.add_metric([state], n)
        yield g


class Metrics:
    """The service's counters, histograms and gauges in their own registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        r = self.registry
        self.requests = Counter("lidartouch_http_requests", "HTTP requests answered", ["method", "route", "status"],
                                registry=r)
        self.latency = Histogram("lidartouch_http_request_seconds", "Time from request to the end of the answer",
                                 ["route"], buckets=_BUCKETS, registry=r)
        self.in_flight = Gauge("lidartouch_http_requests_in_flight", "Requests being answered", registry=r)
        self.compute = Histogram("lidartouch_compute_seconds", "Computation time of a request, API excluded",
                                 ["kind"], buckets=_BUCKETS, registry=r)
        self.pose_lookups = Counter("lidartouch_pose_lookups", "GET /v1/poses answers by origin", ["origin"],
                                    registry=r)
        self.model_loaded = Gauge("lidartouch_model_loaded", "1 when a depth model is loaded", registry=r)
        self.queued = Gauge("lidartouch_queue_depth", "Requests waiting for a compute slot, by kind", ["kind"],
                            registry=r)
        self.computing = Gauge("lidartouch_in_compute", "Requests in compute, by kind", ["kind"], registry=r)
        self.rejected = Counter("lidartouch_rejected", "Requests answered 503 before compute, by kind and reason "
                                "(queue_full, deadline)", ["kind", "reason"], registry=r)
        self.queue_wait = Histogram("lidartouch_queue_wait_seconds", "Time a request waited for a compute slot",
                                    ["kind"], buckets=_BUCKETS, registry=r)

    def watch_jobs(self, counts: Callable[[], dict[str, int]]) -> None:
        self.registry.register(_JobsCollector(counts))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts and times every HTTP request by route template; adds the Server-Timing header."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500
        state = scope.setdefault("state", {})
        state["arrived"] = t0   # a request's deadline counts from here (api/service/traffic/admission.py)

        async def timed_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                timing = f"total;dur={(time.perf_counter() - t0) * 1000:.3f}"
                for name in ("queue", "compute"):
                    seconds = state.get(f"{name}_s")
                    if seconds is not None:
                        timing += f", {name};dur={seconds * 1000:.3f}"
                message = {**message, "headers": [*message.get("headers", []), (b"server-timing", timing.encode())]}
            await send(message)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, timed_send)
        finally:
            self.metrics.in_flight.dec()
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(scope["method"], route, str(status)).inc()
            self.metrics.latency.labels(route).observe(time.perf_counter() - t0)
