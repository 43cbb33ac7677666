"""The runner of pose jobs: a thread of the server that claims queued jobs of the store
(:mod:`api.service.jobs.store`) one at a time and runs each in a child process (``python -m
api.service.jobs.worker``, in its own process group, at a lower CPU priority), so that a job can be
stopped at once and a crash inside it cannot take the server down."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from api.service.jobs.store import Job, JobState, JobStore

# The CPU priority (nice) of a job worker and its pool, below the server's.
JOB_NICENESS = 10
# How often a running job's runner looks for a shutdown (seconds).
STOP_POLL_S = 0.1
log = logging.getLogger("lidartouch.service.jobs")


@dataclass(frozen=True)
class RunnerConfig:
    """What a job worker needs: where things are and how much of the machine it may use."""

    jobs_db: Path
    pose_cache: Path
    data_root: Path
    workers: int
    chunk_size: int
    stale_s: float = 10.0
    max_interruptions: int = 3
    heartbeat_s: float = 1.0


class JobRunner:
    """A thread that claims queued jobs one at a time and runs each in a job-worker process."""

    def __init__(self, store: JobStore, config: RunnerConfig) -> None:
        self.store, self.config = store, config
        self.owner = f"{os.uname().nodename}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.current: str | None = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        resumed, failed = self.store.recover(self.config.stale_s, self.config.max_interruptions)
        for job_id in resumed:
            log.warning("pose job %s was running when its server stopped: resumed", job_id)
        for job_id in failed:
            log.error("pose job %s was interrupted too often: marked failed", job_id)
        self._thread = threading.Thread(target=self._loop, name="lidartouch-job-runner", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        self._wake.set()

    def stop(self, timeout: float = 15.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _loop(self) -> None:
        last_recovery = time.monotonic()
        while not self._stop.is_set():
            try:
                if time.monotonic() - last_recovery > self.config.stale_s:
                    self.store.recover(self.config.stale_s, self.config.max_interruptions)
                    last_recovery = time.monotonic()
                job = self.store.claim(self.owner)
                if job is None:
                    self._wake.wait(1.0)
                    self._wake.clear()
                    continue
                self._run(job)
            except Exception:  # the runner must outlive any one failure (a locked database, a full disk)
                log.exception("pose job runner: unexpected error; continuing")
                self._stop.wait(1.0)

    def _command(self, job: Job) -> list[str]:
        c = self.config
        workers = min(int(job.request.get("workers") or c.workers), c.workers)
        return [sys.executable, "-m", "api.service.jobs.worker", "--jobs-db", str(c.jobs_db), "--job", job.id,
                "--owner", self.owner, "--cache", str(c.pose_cache), "--data-root", str(c.data_root),
                "--workers", str(workers), "--chunk-size", str(c.chunk_size), "--parent-pid", str(os.getpid())]

    def _run(self, job: Job) -> None:
        log.info("pose job %s: %s started (%d pairs)", job.id, job.drive, job.total)
        self.current = job.id
        proc = subprocess.Popen(self._command(job), stdin=subprocess.DEVNULL, start_new_session=True)
        # Below the requests' priority: a pose build is hours of CPU, a request waits for its answer. Set
        # from here, not in the child before exec (unsafe in a threaded server); its pool inherits it.
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, proc.pid, JOB_NICENESS)
        try:
            beat = time.monotonic()
            while (rc := proc.poll()) is None:
                # A shutdown stops the worker within STOP_POLL_S, not a heartbeat later (which let a fast
                # job run to its end after the server had been asked to stop).
                if self._stop.wait(STOP_POLL_S):
                    _stop_group(proc)
                    self.store.requeue(job.id, self.owner, "interrupted by a server shutdown; resumes when a "
                                                           "server runs again")
                    log.warning("pose job %s: stopped by the shutdown, back in the queue", job.id)
                    return
                if time.monotonic() - beat >= self.config.heartbeat_s:
                    self.store.heartbeat(job.id, self.owner)
                    beat = time.monotonic()
        finally:
            self.current = None
        if rc != 0:  # pool workers of a worker that died would go on computing for nobody
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
        after = self.store.get(job.id)
        if after is not None and after.state == JobState.RUNNING and after.owner == self.owner:
            how = f"signal {-rc}" if rc < 0 else f"exit code {rc}"
            self.store.finish(job.id, self.owner, JobState.FAILED, error=f"the job worker died ({how})")
            after = self.store.get(job.id)
        log.info("pose job %s: %s", job.id, after.state if after is not None else "gone")


def _stop_group(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM to the job worker's process group (it and its pool workers), SIGKILL after ``grace_s``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=grace_s)
            return
        except subprocess.TimeoutExpired:
            continue
