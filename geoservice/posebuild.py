"""Batch pose building: SIFT once per frame, RANSAC PnP for every pair, rejection, smoothing, cache.

Work is cut into chunks of consecutive target frames. A worker (a local process, or a Ray task)
computes the features of the chunk's frames once, the target points of its targets, and the PnP
pose of every pair whose target is in the chunk; only the main process writes the cache, one
transaction per chunk, so a killed build resumes with the chunks that are missing. When every pair
of a drive is in, its filtered and smoothed poses are computed and written in one transaction.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Literal, get_args

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from geoservice.drive import Drive, open_drive
from geoservice.errors import DataError
from geoservice.features import FeatureParams, Features, detect_sift
from geoservice.matching import MatchParams, TargetPoints, correspondences, target_points
from geoservice.parallel import run_tasks
from geoservice.pnp import PnPParams, solve_pnp
from geoservice.posecache import PoseCache
from geoservice.rejection import RejectionParams, reject_outliers
from geoservice.smoothing import SmoothingParams, smooth
from geoservice.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.types import PoseStatus, RelativePose

# What the pose graph is smoothed with, as the command line and the service name it.
Smoother = Literal["gtsam", "none"]
SMOOTHERS: tuple[Smoother, ...] = get_args(Smoother)


@dataclass(frozen=True)
class PoseBuildParams:
    """Everything that decides the poses of a cache (recorded in it).

    offsets: the requested pairs (target, target + offset); graph_offsets: extra offsets computed
    only to strengthen the pose graph (e.g. +-2, +-3); smooth: "gtsam" or None; oxts_priors: GPS
    position and roll/pitch priors in the graph when the drive has OXTS.
    """

    beams: int | None = 4
    rings: tuple[int, ...] | None = None
    offsets: tuple[int, ...] = (-1, 1)
    graph_offsets: tuple[int, ...] = ()
    features: FeatureParams = field(default_factory=FeatureParams)
    match: MatchParams = field(default_factory=MatchParams)
    pnp: PnPParams = field(default_factory=PnPParams)
    rejection: RejectionParams = field(default_factory=RejectionParams)
    smooth: str | None = "gtsam"
    smoothing: SmoothingParams = field(default_factory=SmoothingParams)
    oxts_priors: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rings"] = None if self.rings is None else list(self.rings)
        d["offsets"] = list(self.offsets)
        d["graph_offsets"] = list(self.graph_offsets)
        return d

    @classmethod
    def from_options(cls, beams: int = 4, offsets: Sequence[int] = (-1, 1), graph_offsets: Sequence[int] = (),
                     smooth: Smoother = "gtsam", oxts_priors: bool = False) -> PoseBuildParams:
        """The parameters of a build as ``lidartouch poses build`` and a pose job state them; the rest at
        their defaults."""
        if smooth not in SMOOTHERS:
            raise ValueError(f"smooth must be one of {SMOOTHERS}, not {smooth!r}")
        return cls(beams=int(beams), offsets=tuple(int(o) for o in offsets),
                   graph_offsets=tuple(int(o) for o in graph_offsets), smooth=None if smooth == "none" else smooth,
                   oxts_priors=bool(oxts_priors))

    @classmethod
    def from_dict(cls, d: dict) -> PoseBuildParams:
        return cls(beams=d["beams"], rings=None if d["rings"] is None else tuple(d["rings"]),
                   offsets=tuple(d["offsets"]), graph_offsets=tuple(d["graph_offsets"]),
                   # A cache of before the band existed computed SIFT on the whole image.
                   features=FeatureParams(**{"band_deg": None, **d["features"]}), match=MatchParams(**d["match"]),
                   pnp=PnPParams(**d["pnp"]), rejection=RejectionParams(**d["rejection"]), smooth=d["smooth"],
                   smoothing=SmoothingParams(**d["smoothing"]), oxts_priors=d["oxts_priors"])


# --- one pair ----------------------------------------------------------------------------------------

def frame_features(image: np.ndarray, K: np.ndarray, params: PoseBuildParams) -> Features:
    return detect_sift(image, K, params.features)


def frame_target_points(features: Features, sparse_depth: np.ndarray, K: np.ndarray,
                        params: PoseBuildParams) -> TargetPoints:
    return target_points(features, sparse_depth, K, params.match)


def pair_pose(target: TargetPoints, source: Features, K: np.ndarray, params: PoseBuildParams,
              t: int = -1, s: int = -1) -> RelativePose:
    """The raw PnP pose of one pair from the target's points and the source's features."""
    obj, img = correspondences(target, source, params.match)
    return solve_pnp(obj, img, K, params.pnp, t, s)


def estimate_pose(image_t: np.ndarray, image_s: np.ndarray, sparse_depth_t: np.ndarray, K: np.ndarray,
                  params: PoseBuildParams) -> RelativePose:
    """Pose of one pair from its two images and the target's sparse depth (as the build computes it)."""
    ft = frame_features(image_t, K, params)
    return pair_pose(frame_target_points(ft, sparse_depth_t, K, params), frame_features(image_s, K, params), K,
                     params)


# --- planning --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DrivePlan:
    drive: Drive
    requested: list[tuple[int, int]]
    pairs: list[tuple[int, int]]          # requested + graph-only pairs
    frames: list[int]                     # every frame of a pair


def plan_drive(drive: Drive, params: PoseBuildParams, targets: Sequence[int] | None = None) -> DrivePlan:
    """Pairs (target, target + offset) of a drive: every target whose sources all exist on disk."""
    on_disk = set(drive.frames)
    cands = sorted(on_disk if targets is None else {int(t) for t in targets} & on_disk)
    requested = [(t, t + o) for t in cands if all(t + o in on_disk for o in params.offsets)
                 for o in params.offsets]
    chosen = sorted({t for t, _ in requested})
    extra = [(t, t + o) for t in chosen for o in params.graph_offsets
             if o not in params.offsets and t + o in on_disk]
    pairs = sorted(set(requested) | set(extra))
    frames = sorted({f for p in pairs for f in p})
    return DrivePlan(drive, requested, pairs, frames)


# --- chunks (run in workers) ---------------------------------------------------------------------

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


def _chunk_task(args) -> list[RelativePose]:
    if multiprocessing.parent_process() is not None or _in_ray_worker():
        # The workers already use every core: oversubscribed threads make SIFT and the matching
        # slower, not faster.
        with one_library_thread():
            return compute_chunk(*args)
    return compute_chunk(*args, threads=os.cpu_count() or 1)


def _in_ray_worker() -> bool:
    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized() and ray.get_runtime_context().worker.mode == ray.WORKER_MODE


# Targets per chunk at most (a chunk is also the unit a killed build loses).
MAX_CHUNK = 64


def local_processes(targets: int, workers: int) -> int:
    """Worker processes for a local build of ``targets`` targets: 1 (this process, the features on
    threads) unless every worker gets more than one full chunk. A spawned worker pays its start-up
    (an interpreter importing OpenCV and GTSAM) and the frames at chunk borders are computed twice:
    on the real drive's 98 pairs, the whole command took 6.8 s with 2 processes, 5.2 s with one."""
    return workers if targets > workers * MAX_CHUNK else 1


def chunk_pairs(pairs: list[tuple[int, int]], workers: int, size: int | None = None) -> list[list[tuple[int, int]]]:
    """Split pairs into chunks of consecutive targets."""
    targets = sorted({t for t, _ in pairs})
    if not targets:
        return []
    if size is None:
        # Frames at chunk borders are computed twice, so chunks are large: one per worker, at most 64
        # targets (a chunk is also the unit a killed build loses).
        size = min(MAX_CHUNK, max(8, math.ceil(len(targets) / max(1, workers))))
    chunks = []
    for i in range(0, len(targets), size):
        block = set(targets[i:i + size])
        chunks.append([p for p in pairs if p[0] in block])
    return chunks


# --- finalisation -------------------------------------------------------------------------------------

def finalize_drive(cache: PoseCache, plan: DrivePlan, params: PoseBuildParams) -> None:
    """Filtered and smoothed poses of a drive whose PnP poses are all in the cache."""
    drive = plan.drive
    pnp = [p for _, p in cache.poses(drive.name, "pnp", requested_only=False)]
    wanted = set(plan.pairs)
    pnp = [p for p in pnp if (p.target, p.source) in wanted]
    priors = drive.oxts_camera_poses() if params.oxts_priors else None
    filtered = reject_outliers(pnp, params.rejection, priors)
    smoothed: list[RelativePose] = []
    trajectory = None
    if params.smooth == "gtsam":
        result = smooth(plan.frames, filtered, plan.pairs, priors, params.smoothing)
        trajectory = result.poses
        by_pair = {(p.target, p.source): p for p in filtered}
        for t, s in plan.pairs:
            if (t, s) in result.pairs:
                T, cov = result.pairs[(t, s)]
                smoothed.append(replace(by_pair[(t, s)], T=T, covariance=cov, method="smoothed",
                                        **smoothed_status(by_pair[(t, s)], result.dropped.get((t, s)), params)))
    cache.replace_stage(drive.name, filtered, smoothed, trajectory, set(plan.requested))


def smoothed_status(filtered: RelativePose, dropped_sigma: float | None, params: PoseBuildParams) -> dict:
    """The status and reason of a pair's smoothed pose: its filtered one's where the graph used it,
    ``dropped_by_smoothing`` where the robust pass dropped it, ``smoothed`` where it had none."""
    if dropped_sigma is not None:
        return {"status": PoseStatus.DROPPED_BY_SMOOTHING,
                "reason": f"{dropped_sigma:.1f} standard deviations from the graph (limit "
                          f"{params.smoothing.robust_sigma:g}): dropped, the pose is the graph's"}
    if filtered.usable:
        return {"status": filtered.status, "reason": filtered.reason}
    return {"status": PoseStatus.SMOOTHED, "reason": f"filled by the pose graph ({filtered.status})"}


# --- the build --------------------------------------------------------------------------------------

@dataclass
class DriveReport:
    drive: str
    pairs: int = 0
    ok: int = 0
    failed: int = 0
    rejected: int = 0
    dropped: int = 0
    filled: int = 0
    median_t: float = float("nan")
    seconds: float = 0.0
    computed: int = 0
    failures: list[str] = field(default_factory=list)


def _report(cache: PoseCache, plan: DrivePlan, seconds: float, computed: int) -> DriveReport:
    name = plan.drive.name
    pnp = [p for _, p in cache.poses(name, "pnp")]
    filt = {(p.target, p.source): p for _, p in cache.poses(name, "filtered")}
    sm = [p for _, p in cache.poses(name, "smoothed")]
    ok = [p for p in pnp if p.status == PoseStatus.OK]
    return DriveReport(
        drive=name, pairs=len(plan.requested), ok=len(ok), failed=len(pnp) - len(ok),
        rejected=sum(PoseStatus(p.status).rejected for p in filt.values()),
        dropped=sum(p.status == PoseStatus.DROPPED_BY_SMOOTHING for p in sm),
        filled=sum(p.status == PoseStatus.SMOOTHED for p in sm),
        median_t=float(np.median([p.translation_norm for p in ok])) if ok else float("nan"),
        seconds=seconds, computed=computed,
        failures=[f"{p.target}->{p.source}: {p.status} ({p.reason})" for p in pnp if p.status != PoseStatus.OK])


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
        reports.append(_report(cache, plan, time.perf_counter() - t0, len(todo)))
    return reports


def _run_chunks(tasks: list[tuple], write: Callable[[list[RelativePose]], None], workers: int, executor: str,
                ray_address: str | None) -> None:
    if not tasks:
        return
    if executor == "ray":
        _run_ray(tasks, write, workers, ray_address)
    else:
        for result in run_tasks(_chunk_task, tasks, workers, ordered=False):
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
        remote = ray.remote(_chunk_task)
        pending = [remote.remote(t) for t in tasks]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            write(ray.get(ready[0]))
    finally:
        if started:
            ray.shutdown()
