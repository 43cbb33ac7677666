"""Pose jobs: an SQLite job store that survives restarts (the runner that executes the jobs:
:mod:`api.service.jobs.runner`).

A job is a pose build (:func:`geoservice.poses.build.build_poses`) of one drive into the service's
pose cache. The runner runs one job at a time in a child process (``python -m
api.service.jobs.worker``, in its own process group), so a job can be stopped at once and a crash
inside it cannot take the server down. The pose cache is written one transaction per chunk, so a
stopped build resumes where it was.

States: ``queued`` -> ``running`` -> ``succeeded`` | ``failed``. A running job belongs to the runner
that claimed it (``owner``), which beats its ``heartbeat`` every second. On a graceful shutdown the
runner stops the child and puts the job back in the queue; when a server dies, its running jobs
go silent and the next runner to look resumes them (queued again), or marks them failed after
``max_interruptions`` such deaths. No job is ever dropped.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from geoservice import jsonio
from geoservice.poses.estimate import PoseBuildParams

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
