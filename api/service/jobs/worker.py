"""The process that runs one pose job: ``python -m api.service.jobs.worker --jobs-db ... --job ID ...``.

Started by :class:`api.service.jobs.JobRunner` in its own process group. It builds the job's drive
into the pose cache, writes its progress and its result (or a one-line error) into the job store,
and exits; it kills itself and its pool workers when the server that started it goes away.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from api.service.jobs.store import JobState, JobStore, job_params
from api.service.traffic.security import PathError, confine
from geoservice.errors import DataError
from geoservice.kitti.drive import open_drive
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.finalise import DriveReport
from geoservice.poses.plan import plan_drive

log = logging.getLogger("lidartouch.service.job_worker")


def report_dict(r: DriveReport) -> dict:
    """The counts of a finished build, JSON-ready (at most 20 failed pairs listed)."""
    return {"pairs": r.pairs, "ok": r.ok, "failed": r.failed, "rejected": r.rejected, "filled": r.filled,
            "median_translation_m": round(r.median_t, 6),  # NaN without a usable pose: stored as null
            "computed": r.computed, "seconds": round(r.seconds, 3), "failures": r.failures[:20]}


def _watch_parent(parent: int, every_s: float = 0.2) -> None:
    """Die with the whole process group as soon as the server process is gone (it was killed)."""
    while True:
        if os.getppid() != parent:
            os.killpg(os.getpgrp(), signal.SIGKILL)
        time.sleep(every_s)


def run_job(store: JobStore, job_id: str, owner: str, cache_path: Path, data_root: Path, workers: int,
            chunk_size: int) -> int:
    """Build the job's drive; 0 when it succeeded, 1 when it failed (the reason is in the store)."""
    job = store.get(job_id)
    if job is None:
        log.error("pose job %s is not in %s", job_id, store.path)
        return 1
    try:
        drive = open_drive(confine(data_root, job.drive_path))
        params = job_params(job.request)
        plan = plan_drive(drive, params)
        total = len(plan.requested)
        done = 0
        store.progress(job_id, owner, 0, total)

        def advance(n: int) -> None:
            nonlocal done
            done += int(n)
            store.progress(job_id, owner, min(done, total), total)

        with PoseCache(cache_path, params.to_dict()) as cache:
            reports = build_poses([plan], cache, params, workers=workers, progress=advance, chunk_size=chunk_size)
        store.progress(job_id, owner, total, total)
        store.finish(job_id, owner, JobState.SUCCEEDED, result=report_dict(reports[0]))
        return 0
    except (DataError, PathError) as exc:
        store.finish(job_id, owner, JobState.FAILED, error=f"drive: {exc}" if isinstance(exc, PathError) else str(exc))
    except Exception as exc:
        log.exception("pose job %s failed", job_id)
        store.finish(job_id, owner, JobState.FAILED, error=f"internal error ({type(exc).__name__}); see the server log")
    return 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m api.service.jobs.worker", description=__doc__)
    p.add_argument("--jobs-db", required=True)
    p.add_argument("--job", required=True)
    p.add_argument("--owner", required=True)
    p.add_argument("--cache", required=True)
    p.add_argument("--data-root", required=True)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--chunk-size", type=int, default=8)
    p.add_argument("--parent-pid", type=int, help="the server's process id (default: the parent's)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # The server's pid comes from the command line: a server killed before this line ran has
    # already left this process to another parent.
    threading.Thread(target=_watch_parent, args=(args.parent_pid or os.getppid(),), daemon=True).start()
    store = JobStore(args.jobs_db)
    try:
        return run_job(store, args.job, args.owner, Path(args.cache), Path(args.data_root), max(1, args.workers),
                       max(1, args.chunk_size))
    finally:
        store.close()


if __name__ == "__main__":
    sys.exit(main())
