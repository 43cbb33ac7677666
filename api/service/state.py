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

from api.service.jobs import JobRunner, JobStore, RunnerConfig
from api.service.metrics import Metrics
from api.service.model import DepthModel
from api.service.pose_lookup import PoseLookup
from api.service.settings import Settings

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
    _limiter: anyio.CapacityLimiter | None = None

    @classmethod
    def open(cls, settings: Settings) -> ServiceState:
        """Load the model and open the stores; ValueError / DataError for a checkpoint that does not load."""
        metrics = Metrics()
        model = None
        if settings.checkpoint is not None:
            model = DepthModel.load(settings.checkpoint, settings.device, settings.precision, settings.compile)
            log.info("depth model %s loaded on %s", settings.checkpoint.name, settings.device)
        metrics.model_loaded.set(1 if model is not None else 0)
        state = cls(settings=settings, metrics=metrics, model=model,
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
        self._limiter = anyio.CapacityLimiter(self.settings.compute_threads)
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

    async def compute(self, request: Request | None, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn(*args)`` in a worker thread, at most ``compute_threads`` at a time (off the event loop);
        the time spent waiting for a thread is added to the request's ``queue_s``."""
        if self._limiter is None:  # an app driven without its lifespan
            self._limiter = anyio.CapacityLimiter(self.settings.compute_threads)
        submitted = time.perf_counter()
        began: list[float] = []

        def run() -> T:
            began.append(time.perf_counter())
            return fn(*args)

        try:
            return await to_thread.run_sync(run, limiter=self._limiter)
        finally:
            if request is not None and began:
                add_queue_time(request, began[0] - submitted)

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
        ready = not self.draining and not checks["pose_cache"].startswith("error") and checks["jobs"] != "stopped"
        return ready, checks


def add_queue_time(request: Request, seconds: float) -> None:
    """Count ``seconds`` of waiting (for a compute thread, for the model) in the request's timing."""
    request.state.queue_s = getattr(request.state, "queue_s", 0.0) + seconds


def get_state(request: Request) -> ServiceState:
    """Route dependency: the instance's state."""
    return request.app.state.service


State = Annotated[ServiceState, Depends(get_state)]
