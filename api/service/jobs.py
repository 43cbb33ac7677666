"""Pose jobs: an SQLite job store that survives restarts, and the runner that executes the jobs.

A job is a pose build (:func:`geoservice.poses.build.build_poses`) of one drive into the service's
pose cache. The runner runs one job at a time in a child process (``python -m
api.service.job_worker``, in its own process group), so a job can be stopped at once and a crash
inside it cannot take the server down. The pose cache is written one transaction per chunk, so a
stopped build resumes where it was.

States: ``queued`` -> ``running`` -> ``succeeded`` | ``failed``. A running job belongs to the runner
that claimed it (``owner``), which beats its ``heartbeat`` every second. On a graceful shutdown the
runner stops the child and puts the job back in the queue; when a server dies, its running jobs
go silent and the next runner to look resumes them (queued again), or marks them failed after
``max_interruptions`` such deaths. No job is ever dropped.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from geoservice import jsonio
from geoservice.poses.estimate import PoseBuildParams

# The CPU priority (nice) of a job worker and its pool, below the server's.
JOB_NICENESS = 10
log = logging.getLogger("lidartouch.service.jobs")


class JobState(StrEnum):
    """The life of a job: queued -> running -> succeeded | failed (stored and answered as its value)."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, state TEXT NOT NULL, request TEXT NOT NULL,
    drive TEXT NOT NULL, drive_path TEXT NOT NULL, done INTEGER NOT NULL DEFAULT 0,
    total INTEGER NOT NULL DEFAULT 0, result TEXT, error TEXT, note TEXT, owner TEXT, heartbeat REAL,
    interruptions INTEGER NOT NULL DEFAULT 0, created REAL NOT NULL, started REAL, finished REAL);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, created);
"""


def job_params(request: dict) -> PoseBuildParams:
    """The build parameters of a pose-job request (the defaults of ``lidartouch poses build``)."""
    return PoseBuildParams.from_options(request["beams"], request["offsets"], request.get("graph_offsets", ()),
                                        request.get("smooth", "gtsam"), request.get("oxts_priors", False))


@dataclass(frozen=True)
class Job:
    id: str
    kind: str
    state: JobState
    request: dict
    drive: str
    drive_path: str          # relative to the data root
    done: int
    total: int
    result: dict | None
    error: str | None
    note: str | None
    owner: str | None
    heartbeat: float | None
    interruptions: int
    created: float
    started: float | None
    finished: float | None


_COLUMNS = ("id, kind, state, request, drive, drive_path, done, total, result, error, note, owner, heartbeat, "
            "interruptions, created, started, finished")


def _job(row) -> Job:
    d = dict(zip([c.strip() for c in _COLUMNS.split(",")], row, strict=True))
    d["request"] = json.loads(d["request"])
    d["result"] = None if d["result"] is None else json.loads(d["result"])
    d["state"] = JobState(d["state"])
    return Job(**d)


class JobStore:
    """The jobs of a service in one SQLite file (WAL: the job workers write progress concurrently)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.db = sqlite3.connect(str(self.path), timeout=30.0, check_same_thread=False, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self.db.close()

    def _write(self, sql: str, args: tuple = ()) -> int:
        with self._lock:
            return self.db.execute(sql, args).rowcount

    # --- reading -------------------------------------------------------------------------------------
    def get(self, job_id: str) -> Job | None:
        with self._lock:
            row = self.db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else _job(row)

    def list(self, limit: int = 100, state: JobState | None = None) -> list[Job]:
        q, args = f"SELECT {_COLUMNS} FROM jobs", []
        if state is not None:
            q += " WHERE state = ?"
            args.append(state)
        q += " ORDER BY created DESC, id LIMIT ?"
        args.append(int(limit))
        with self._lock:
            return [_job(r) for r in self.db.execute(q, args).fetchall()]

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self.db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()
        return {s.value: 0 for s in JobState} | dict(rows)

    # --- the life of a job -----------------------------------------------------------------------------
    def create(self, request: dict, drive: str, drive_path: str, total: int, kind: str = "poses") -> Job:
        job_id = uuid.uuid4().hex
        self._write("INSERT INTO jobs (id, kind, state, request, drive, drive_path, total, created) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (job_id, kind, JobState.QUEUED, jsonio.dumps(request, sort_keys=True), drive, drive_path,
                     int(total), time.time()))
        return self.get(job_id)

    def claim(self, owner: str) -> Job | None:
        """The oldest queued job, now running for ``owner`` (atomic: two runners never share a job)."""
        with self._lock:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                row = self.db.execute("SELECT id FROM jobs WHERE state = ? ORDER BY created, id LIMIT 1",
                                      (JobState.QUEUED,)).fetchone()
                if row is not None:
                    now = time.time()
                    self.db.execute("UPDATE jobs SET state = ?, owner = ?, heartbeat = ?, "
                                    "started = COALESCE(started, ?) WHERE id = ?",
                                    (JobState.RUNNING, owner, now, now, row[0]))
                self.db.execute("COMMIT")
            except BaseException:
                self.db.execute("ROLLBACK")
                raise
        return None if row is None else self.get(row[0])

    def heartbeat(self, job_id: str, owner: str) -> bool:
        return bool(self._write("UPDATE jobs SET heartbeat = ? WHERE id = ? AND owner = ? AND state = ?",
                                (time.time(), job_id, owner, JobState.RUNNING)))

    def progress(self, job_id: str, owner: str, done: int, total: int) -> bool:
        return bool(self._write("UPDATE jobs SET done = ?, total = ? WHERE id = ? AND owner = ? AND state = ?",
                                (int(done), int(total), job_id, owner, JobState.RUNNING)))

    def finish(self, job_id: str, owner: str, state: JobState, result: dict | None = None,
               error: str | None = None) -> bool:
        """Mark a running job of ``owner`` succeeded or failed (False when it is no longer its job)."""
        if state not in (JobState.SUCCEEDED, JobState.FAILED):
            raise ValueError(f"a job finishes as {JobState.SUCCEEDED} or {JobState.FAILED}, not {state}")
        return bool(self._write("UPDATE jobs SET state = ?, result = ?, error = ?, finished = ?, owner = NULL "
                                "WHERE id = ? AND owner = ? AND state = ?",
                                (state, None if result is None else jsonio.dumps(result), error, time.time(), job_id,
                                 owner, JobState.RUNNING)))

    def requeue(self, job_id: str, owner: str, note: str) -> bool:
        """Give a running job back to the queue (a graceful shutdown; not counted as an interruption)."""
        return bool(self._write("UPDATE jobs SET state = ?, owner = NULL, note = ? WHERE id = ? AND owner = ? "
                                "AND state = ?", (JobState.QUEUED, note, job_id, owner, JobState.RUNNING)))

    def recover(self, stale_s: float, max_interruptions: int, now: float | None = None) -> tuple[list[str], list[str]]:
        """Running jobs whose runner has been silent for ``stale_s`` seconds: queued again, or failed
        after ``max_interruptions``. Returns (resumed ids, failed ids)."""
        now = time.time() if now is None else now
        resumed, failed = [], []
        with self._lock:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                rows = self.db.execute("SELECT id, interruptions FROM jobs WHERE state = ? AND "
                                       "COALESCE(heartbeat, 0) < ?", (JobState.RUNNING, now - stale_s)).fetchall()
                for job_id, n in rows:
                    n += 1
                    if n > max_interruptions:
                        self.db.execute("UPDATE jobs SET state = ?, owner = NULL, interruptions = ?, finished = ?, "
                                        "error = ? WHERE id = ?",
                                        (JobState.FAILED, n, now, f"the server running it stopped {n} times; giving up",
                                         job_id))
                        failed.append(job_id)
                    else:
                        note = f"resumed after the server running it stopped (interruption {n} of {max_interruptions})"
                        self.db.execute("UPDATE jobs SET state = ?, owner = NULL, interruptions = ?, note = ? "
                                        "WHERE id = ?", (JobState.QUEUED, n, note, job_id))
                        resumed.append(job_id)
                self.db.execute("COMMIT")
            except BaseException:
                self.db.execute("ROLLBACK")
                raise
        return resumed, failed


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
        return [sys.executable, "-m", "api.service.job_worker", "--jobs-db", str(c.jobs_db), "--job", job.id,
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
            while True:
                try:
                    rc = proc.wait(timeout=self.config.heartbeat_s)
                    break
                except subprocess.TimeoutExpired:
                    self.store.heartbeat(job.id, self.owner)
                if self._stop.is_set():
                    _stop_group(proc)
                    self.store.requeue(job.id, self.owner, "interrupted by a server shutdown; resumes when a "
                                                           "server runs again")
                    log.warning("pose job %s: stopped by the shutdown, back in the queue", job.id)
                    return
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
