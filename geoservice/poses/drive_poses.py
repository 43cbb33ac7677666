"""The camera trajectory of a drive (T_world_cam of the colour camera per frame, metres) for moving
other frames' returns into a frame (:mod:`geoservice.depth.accumulated_depth`): the project's own
poses from a pose cache, a cache built on the fly as ``lidartouch poses build`` would, or the
drive's reference poses (KITTI odometry ground truth, else OXTS)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.kitti.drive import Drive
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.plan import plan_drive
from geoservice.poses.trajectory import chain_trajectory

POSE_SOURCES = ("cache", "reference")


def cache_trajectory(cache: PoseCache, drive: Drive) -> dict[int, np.ndarray]:
    """The smoothed trajectory of ``drive`` in ``cache``; where the build did not smooth, its filtered
    poses chained (consecutive frames, a gap bridged by the previous step). DataError when the cache
    holds no poses of the drive."""
    trajectory = cache.trajectory(drive.name)
    if trajectory:
        return trajectory
    for method in ("smoothed", "filtered"):
        poses = [p for _, p in cache.poses(drive.name, method)]
        if poses:
            return chain_trajectory(poses, drive.paired_frames)[0]
    raise DataError(cache.path, f"holds no poses of {drive.name}: build them first (lidartouch poses build "
                                f"--drive {drive.path} --cache {cache.path})")


def reference_trajectory(drive: Drive) -> dict[int, np.ndarray]:
    """The drive's reference trajectory: its KITTI ground-truth poses, else its OXTS poses. DataError
    when it has neither."""
    poses = drive.ground_truth_poses() or drive.oxts_camera_poses()
    if not poses:
        raise DataError(drive.path, "has no reference poses (no ground-truth poses file, no OXTS)")
    return poses


def drive_trajectory(drive: Drive, source: str = "cache", cache_path: str | Path | None = None,
                     build_into: str | Path | None = None, workers: int = 1,
                     progress: Callable[[int], None] | None = None) -> dict[int, np.ndarray]:
    """T_world_cam per frame of ``drive`` from ``source``: "reference", or "cache": the cache at
    ``cache_path`` when given, else one built (and kept) at ``build_into`` with the defaults of
    ``lidartouch poses build``."""
    if source not in POSE_SOURCES:
        raise ValueError(f"unknown pose source {source!r}: one of {', '.join(POSE_SOURCES)}")
    if source == "reference":
        return reference_trajectory(drive)
    if cache_path is not None:
        with PoseCache(cache_path) as cache:
            return cache_trajectory(cache, drive)
    if build_into is None:
        raise ValueError("a pose cache to read or a path to build one at is needed")
    params = PoseBuildParams()
    with PoseCache(build_into, params.to_dict()) as cache:
        build_poses([plan_drive(drive, params)], cache, params, workers=workers, progress=progress)
        return cache_trajectory(cache, drive)
