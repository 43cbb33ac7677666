"""A chunk's PnP poses, computed in a worker (a local process, a Ray task, or this process on threads):
the features of its frames once, the target points of its targets, the pose of every pair."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
from threadpoolctl import threadpool_limits

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.kitti.drive import open_drive
from geoservice.poses.estimate import PoseBuildParams, frame_features, frame_target_points, pair_pose
from geoservice.poses.features import Features
from geoservice.poses.matching import TargetPoints
from geoservice.types import PoseStatus, RelativePose


@dataclass
class _Frame:
    """What a chunk needs of one frame: its features (every frame) and its target points (targets), or
    why they failed. A source needs only its image; a target also needs its scan, so the two kinds of
    error are kept apart."""

    features: Features | None = None
    image_error: str = ""
    target: TargetPoints | None = None
    target_error: str = ""


@contextlib.contextmanager
def one_library_thread() -> Iterator[None]:
    """One OpenCV thread and one BLAS thread for this process while the block runs: for code that
    already fills the cores with its own threads or processes. The descriptor product of a pair is big
    enough for the BLAS to spread it over every core, so two pairs side by side ran four threads on two
    cores: the real drive's 98 pairs took 0.84-0.98 s on two threads with the BLAS's own threads,
    0.44-0.57 s with one each (three runs each, alternating; the poses are the same, bit for bit)."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1, user_api="blas"):
            yield
    finally:
        cv2.setNumThreads(before)


def _on_threads(fn: Callable, items: list, threads: int) -> list:
    """``[fn(x) for x in items]`` on ``threads`` threads of one OpenCV and BLAS thread each: frames side
    by side use two cores better than OpenCV's own threads inside one SIFT (measured on the real drive:
    81 ms/frame against 121 ms/frame). OpenCV and the BLAS under the matching release the GIL."""
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with one_library_thread(), ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, items))


def compute_chunk(drive_path: str, pairs: list[tuple[int, int]], params: PoseBuildParams,
                  threads: int = 1) -> list[RelativePose]:
    """PnP poses of ``pairs`` (their targets are one chunk); an unreadable input fails its pairs only.
    ``threads``: threads for the frames and the pairs (1 inside worker processes, which already fill
    the cores)."""
    drive = open_drive(drive_path)
    K = drive.calibration.K
    targets = {t for t, _ in pairs}
    sp = SparsifyParams(beams=params.beams, rings=params.rings)

    def prepare(f: int) -> tuple[int, _Frame]:
        frame = _Frame()
        try:
            frame.features = frame_features(drive.image(f, grey=True), K, params)
        except DataError as exc:
            frame.image_error = str(exc)
            return f, frame
        if f in targets:
            try:
                sd, _ = frame_sparse_depth(drive, f, sp)
                frame.target = frame_target_points(frame.features, sd.depth, K, params)
            except DataError as exc:
                frame.target_error = str(exc)
        return f, frame

    frames = dict(_on_threads(prepare, sorted({x for p in pairs for x in p}), threads))

    def pose(pair: tuple[int, int]) -> RelativePose:
        t, s = pair
        bad = frames[t].image_error or frames[t].target_error or frames[s].image_error
        if bad:
            return RelativePose(t, s, None, PoseStatus.INPUT_ERROR, reason=bad)
        return pair_pose(frames[t].target, frames[s].features, K, params, t, s)

    return _on_threads(pose, list(pairs), threads)


def chunk_task(args) -> list[RelativePose]:
    if multiprocessing.parent_process() is not None or _in_ray_worker():
        # The workers already use every core: oversubscribed threads make SIFT and the matching
        # slower, not faster.
        with one_library_thread():
            return compute_chunk(*args)
    return compute_chunk(*args, threads=os.cpu_count() or 1)


def _in_ray_worker() -> bool:
    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized() and ray.get_runtime_context().worker.mode == ray.WORKER_MODE
