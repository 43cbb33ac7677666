"""What one service instance holds: settings, the model, the pose cache reader, the jobs, the metrics."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, TypeVar

import anyio
from anyio import to_thread
from fastapi import Depends, Request

from api.service.heap import HeapTrimmer, limit_arenas
from api.service.jobs.runner import JobRunner, RunnerConfig
from api.service.jobs.store import JobStore
from api.service.model import DepthModel
from api.service.pose_lookup import PoseLookup
from api.service.settings import Settings
from api.service.traffic.admission import ADMITTED, Gate, Kind, deadline_of, make_gates
from api.service.traffic.metrics import Metrics

log = logging.getLogger("lidartouch.service")
T = TypeVar("T")


@dataclass
class ServiceState:
    settings: Settings
    metrics: Metrics
    poses: PoseLookup
    model: DepthModel | None = None
    jobs: JobStore | None = None
    runner: JobRunner | None = None
    started: float = field(default_factory=time.time)
    draining: bool = False
    gates: dict[str, Gate] = field(default_factory=dict)
    heap: HeapTrimmer = field(default_factory=HeapTrimmer)
    _limiter: anyio.CapacityLimiter | None = None

    @classmethod
    def open(cls, settings: Settings) -> ServiceState:
        """Load the model and open the stores; ValueError / DataError for a checkpoint that does not load."""
        metrics = Metrics()
        limit_arenas()      # before the model's and the requests' threads exist (api.service.heap)
        model = None
        if settings.checkpoint is not None:
            model = DepthModel.load(settings.checkpoint, settings.device, settings.precision, settings.compile)
            log.info("depth model %s loaded: %s", settings.checkpoint.name, model.predictor.describe())
            warning = model.predictor.warning   # reads the CPU's flags: once
            if warning:
                log.warning("%s", warning)
        metrics.model_loaded.set(1 if model is not None else 0)
        s = settings
        gates = make_gates({"depth": s.depth_concurrency, "pose": s.compute_threads, "sparse_depth": s.compute_threads,
                            "jobs": s.compute_threads},
                           {"depth": s.depth_queue, "pose": s.pose_queue, "sparse_depth": s.sparse_depth_queue,
                            "jobs": s.jobs_queue}, metrics)
        state = cls(settings=settings, metrics=metrics, model=model, gates=gates,
                    poses=PoseLookup(settings.pose_cache, settings.data_root, settings.pose_memory))
        if settings.jobs_enabled:
            state.jobs = JobStore(settings.jobs_path)
            metrics.watch_jobs(state.jobs.counts)
            state.runner = JobRunner(state.jobs, RunnerConfig(
                jobs_db=settings.jobs_path, pose_cache=settings.pose_cache, data_root=settings.data_root,
                workers=settings.job_workers, chunk_size=settings.job_chunk_size, stale_s=settings.job_stale_s,
                max_interruptions=settings.job_max_interruptions))
        return state

    async def start(self) -> None:
        self._limiter = anyio.CapacityLimiter(self._threads())
        self.heap.start()
        if self.runner is not None:
            self.runner.start()

    async def stop(self) -> None:
        self.draining = True
        if self.runner is not None:
            await to_thread.run_sync(self.runner.stop)
        self.poses.close()
        if self.jobs is not None:
            self.jobs.close()
        if self.model is not None:
            await to_thread.run_sync(self.model.close)
        self.heap.stop()

    def _threads(self) -> int:
        """Worker threads for compute: every kind's concurrency at once."""
        return sum(g.concurrency for g in self.gates.values())

    async def compute(self, request: Request | None, kind: Kind, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn(*args)`` in a worker thread (off the event loop) once the ``kind``'s gate admits it
        (:mod:`api.service.traffic.admission`: 503 with Retry-After when its queue is full or the request's
        deadline passes in it); the time spent waiting is added to the request's ``queue_s``."""
        if self._limiter is None:  # an app driven without its lifespan
            self._limiter = anyio.CapacityLimiter(self._threads())
        gate = self.gates[kind]
        admitted = request is not None and getattr(request.state, ADMITTED, None) == kind
        if admitted:
            delattr(request.state, ADMITTED)   # the place moves from the door to the gate
        async with gate.slot(deadline_of(request, self.settings.request_deadline_s), admitted) as waited:
            if request is not None:
                add_queue_time(request, waited)
            t0 = time.perf_counter()
            try:
                return await to_thread.run_sync(lambda: fn(*args), limiter=self._limiter)
            finally:
                gate.observe(time.perf_counter() - t0)

    def redact(self, text: str | None) -> str | None:
        """``text`` with the data root's location replaced by ``<data root>`` (answers do not show server paths)."""
        root = self.settings.data_root
        return text if text is None or root is None else text.replace(str(root), "<data root>")

    def readiness(self) -> tuple[bool, dict[str, str]]:
        """(ready, state of each part): the model loaded, the pose cache readable, the job runner alive."""
        checks: dict[str, str] = {"model": "loaded" if self.model is not None else "not configured"}
        try:
            checks["pose_cache"] = self.poses.status()
        except Exception as exc:  # sqlite3 / DataError: reported, never raised by a probe
            checks["pose_cache"] = f"error: {type(exc).__name__}"
        if self.runner is None:
            checks["jobs"] = "not configured"
        else:
            checks["jobs"] = "running" if self.runner.alive else "stopped"
        if self.draining:
            checks["server"] = "shutting down"
        depth = self.gates.get("depth")
        depth_full = depth is not None and self.model is not None and depth.full
        if depth is not None and self.model is not None:
            checks["depth_queue"] = f"{depth.waiting}/{depth.queue} waiting" + (" (full)" if depth_full else "")
        ready = (not self.draining and not checks["pose_cache"].startswith("error") and checks["jobs"] != "stopped"
                 and not depth_full)
        return ready, checks


def add_queue_time(request: Request, seconds: float) -> None:
    """Count ``seconds`` of waiting (for a compute thread, for the model) in the request's timing."""
    request.state.queue_s = getattr(request.state, "queue_s", 0.0) + seconds


def get_state(request: Request) -> ServiceState:
    """Route dependency: the instance's state."""
    return request.app.state.service


State = Annotated[ServiceState, Depends(get_state)]
