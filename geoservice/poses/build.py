"""Batch pose building: SIFT once per frame, RANSAC PnP for every pair, rejection, smoothing, cache.

Work is cut into chunks of consecutive target frames (:mod:`geoservice.poses.plan`). A worker (a
local process, or a Ray task) computes the features of the chunk's frames once, the target points of
its targets, and the PnP pose of every pair whose target is in the chunk
(:mod:`geoservice.poses.compute`); only the main process writes the cache, one transaction per chunk,
so a killed build resumes with the chunks that are missing. When every pair of a drive is in, its
filtered and smoothed poses are computed and written in one transaction
(:mod:`geoservice.poses.finalise`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from geoservice.errors import DataError
from geoservice.parallel import run_tasks
from geoservice.poses.cache import PoseCache
from geoservice.poses.compute import chunk_task
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.finalise import DriveReport, drive_report, finalize_drive
from geoservice.poses.plan import DrivePlan, chunk_pairs, local_processes
from geoservice.types import RelativePose


def build_poses(plans: list[DrivePlan], cache: PoseCache, params: PoseBuildParams, workers: int = 1,
                executor: str = "local", ray_address: str | None = None,
                progress: Callable[[int], None] | None = None, chunk_size: int | None = None) -> list[DriveReport]:
    """Compute the missing poses of every plan into the cache; returns one report per drive."""
    reports = []
    for plan in plans:
        t0 = time.perf_counter()
        name = plan.drive.name
        cache.register_drive(name, str(plan.drive.path), plan.drive.layout, len(plan.frames))
        done = cache.done_pairs(name)
        todo = [p for p in plan.pairs if p not in done]
        if progress and len(plan.pairs) - len(todo):
            progress(len([p for p in plan.requested if p in done]))
        if todo:
            _ = plan.drive.calibration  # a broken calibration fails the drive once, not every pair
        procs = workers if executor == "ray" else local_processes(len({t for t, _ in todo}), workers)
        chunks = chunk_pairs(todo, procs, chunk_size)
        requested = set(plan.requested)

        def write(results: list[RelativePose], requested=requested, name=name) -> None:
            cache.add_poses(name, results, requested)
            if progress:
                progress(sum((p.target, p.source) in requested for p in results))

        _run_chunks([(str(plan.drive.path), c, params) for c in chunks], write, procs, executor, ray_address)
        finalize_drive(cache, plan, params)
        reports.append(drive_report(cache, plan, time.perf_counter() - t0, len(todo)))
    return reports


def _run_chunks(tasks: list[tuple], write: Callable[[list[RelativePose]], None], workers: int, executor: str,
                ray_address: str | None) -> None:
    if not tasks:
        return
    if executor == "ray":
        _run_ray(tasks, write, workers, ray_address)
    else:
        for result in run_tasks(chunk_task, tasks, workers, ordered=False):
            write(result)


def _run_ray(tasks: list[tuple], write, workers: int, address: str | None) -> None:
    try:
        import ray
    except ImportError:
        raise DataError(None, "--executor ray needs Ray: pip install 'lidartouch[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": max(1, workers)}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
        started = True
    try:
        remote = ray.remote(chunk_task)
        pending = [remote.remote(t) for t in tasks]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            write(ray.get(ready[0]))
    finally:
        if started:
            ray.shutdown()
