"""What a dataset reads of its drives, kept per process: the relative poses of a target from the pose
source (a cache file reopened in each DataLoader worker, or a PoseSource used as it is), the OXTS
translations, the IMU poses of motion compensation, the frames at the training size (in memory or in
the frame cache), the N-beam returns (alone, or with the window's other frames' accumulated), the
ground truth."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geoservice.depth.accumulated_depth import AccumulateParams, accumulated_returns
from geoservice.depth.sparsify import frame_sparse_depth
from geoservice.errors import DataError
from geoservice.geometry.se3 import relative
from geoservice.kitti.drive import Drive
from geoservice.poses.cache import PoseCache
from geoservice.poses.drive_poses import cache_trajectory
from learn.data.frame_cache import ACCUMULATED, FrameCache, accumulated_key
from learn.data.ground_truth import ground_truth_depth
from learn.data.pose_source import PoseSource
from learn.data.resize import resize_image


def open_pose_source(pose_cache: str | Path | PoseSource | None) -> tuple[Path | None, PoseSource | None]:
    """(the cache file to open in each process, the pose source to use as it is) of what a dataset was
    given: a cache file or an open cache (reopened by path: a SQLite connection cannot cross
    processes), another PoseSource (a server's), or None."""
    if pose_cache is None:
        return None, None
    if isinstance(pose_cache, PoseCache):
        return pose_cache.path, None
    if isinstance(pose_cache, (str, Path)):
        return Path(pose_cache), None
    return None, pose_cache


class DriveReads:
    """The reads of ``drives`` for samples of ``config`` (a :class:`learn.data.dataset.DatasetConfig`);
    ``pose_cache`` as :func:`open_pose_source` takes it."""

    def __init__(self, drives: list[Drive], config, pose_cache: str | Path | PoseSource | None) -> None:
        self.drives, self.config = drives, config
        self.pose_cache_path, self.pose_source = open_pose_source(pose_cache)
        self._reset_caches()

    @property
    def has_poses(self) -> bool:
        return self.pose_cache_path is not None or self.pose_source is not None

    def _reset_caches(self) -> None:
        self._cache: PoseCache | None = None
        self._cache_pid: int | None = None
        self._camera_poses: dict[int, dict[int, np.ndarray] | None] = {}
        self._imu_poses: dict[int, dict[int, np.ndarray] | None] = {}
        self._images: dict[tuple[int, int], tuple[np.ndarray, tuple[int, int]]] = {}
        self._trajectories: dict[int, dict[int, np.ndarray]] = {}
        self._accumulated_keys: dict[tuple[int, AccumulateParams], str] = {}
        cfg = self.config
        self._frames = None if cfg.cache_dir is None else FrameCache(cfg.cache_dir, (cfg.width, cfg.height),
                                                                       cfg.sparsify)

    def __getstate__(self) -> dict:
        # The SQLite connection cannot cross processes; workers reopen the cache.
        state = self.__dict__.copy()
        for k in ("_cache", "_cache_pid", "_camera_poses", "_imu_poses", "_images", "_trajectories",
                  "_accumulated_keys"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset_caches()

    # --- per-drive data ----------------------------------------------------------------------------
    def _pose_cache(self) -> PoseSource | None:
        if self.pose_source is not None:
            return self.pose_source
        if self.pose_cache_path is None:
            return None
        if self._cache is None or self._cache_pid != os.getpid():
            self._cache = PoseCache(self.pose_cache_path)
            self._cache_pid = os.getpid()
        return self._cache

    def _oxts_camera_poses(self, di: int) -> dict[int, np.ndarray] | None:
        if di not in self._camera_poses:
            self._camera_poses[di] = self.drives[di].oxts_camera_poses()
        return self._camera_poses[di]

    def _motion_poses(self, di: int) -> dict[int, np.ndarray] | None:
        if not self.config.sparsify.motion_compensation:
            return None
        if di not in self._imu_poses:
            ox = self.drives[di].oxts()
            self._imu_poses[di] = None if ox is None else ox.imu_poses()
        return self._imu_poses[di]

    def poses(self, di: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        """(S, 4, 4) float64 target -> source poses (identity where missing) and (S,) bool usable."""
        offsets = self.config.source_offsets
        T = np.tile(np.eye(4), (len(offsets), 1, 1))
        ok = np.zeros(len(offsets), dtype=bool)
        cache = self._pose_cache()
        if cache is not None:
            name = self.drives[di].name
            for k, o in enumerate(offsets):
                p = cache.get(name, target, target + o, self.config.pose_method)
                if p is not None and p.usable and np.all(np.isfinite(p.T)):
                    T[k], ok[k] = p.T, True
        return T, ok

    def imu_translations(self, di: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        """(S,) float64 OXTS camera translation magnitude target -> source, metres, and (S,) bool valid."""
        offsets = self.config.source_offsets
        out = np.zeros(len(offsets))
        ok = np.zeros(len(offsets), dtype=bool)
        cams = self._oxts_camera_poses(di)
        if cams is not None and target in cams:
            for k, o in enumerate(offsets):
                if target + o in cams:
                    out[k] = np.linalg.norm(relative(cams[target], cams[target + o])[:3, 3])
                    ok[k] = True
        return out, ok

    def resized_image(self, di: int, frame: int) -> tuple[np.ndarray, tuple[int, int]]:
        """A frame at the training resolution and its original (height, width); kept in memory with
        ``config.cache_images`` (decoding a KITTI PNG costs more than a small training step), on disk
        with ``config.cache_dir``."""
        key = (di, frame)
        if key in self._images:
            return self._images[key]
        drive = self.drives[di]
        if self._frames is not None:
            w0, h0 = drive.calibration.image_size
            out = (self._frames.image(drive, frame), (h0, w0))
        else:
            raw = drive.image(frame)
            out = (resize_image(raw, (self.config.width, self.config.height)), raw.shape[:2])
        if self.config.cache_images:
            self._images[key] = out
        return out

    def returns(self, di: int, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 2) sub-pixel coordinates in the full-size image, (M,) metres and (M,) ring ids of the
        frame's N-beam LiDAR."""
        if self._frames is not None:
            return self._frames.lidar(self.drives[di], frame, self._motion_poses(di))
        sd, _ = frame_sparse_depth(self.drives[di], frame, self.config.sparsify, self._motion_poses(di))
        return sd.uv, sd.z, sd.rings

    def trajectory(self, di: int) -> dict[int, np.ndarray]:
        """T_world_cam per frame of drive ``di`` from the pose cache file (DataError without one)."""
        if di not in self._trajectories:
            if self.pose_cache_path is None:
                raise DataError(self.drives[di].path, "accumulated LiDAR targets move other frames' beams with "
                                                      "the poses of a pose cache file: give one")
            with PoseCache(self.pose_cache_path) as cache:
                self._trajectories[di] = cache_trajectory(cache, self.drives[di])
        return self._trajectories[di]

    def accumulated(self, di: int, frame: int, params: AccumulateParams | None = None,
                    wanted: tuple[str, ...] = ACCUMULATED) -> tuple[np.ndarray, ...]:
        """The arrays ``wanted`` of :data:`learn.data.frame_cache.ACCUMULATED` of the frame's returns with
        the filtered returns of its window (``params``, default the targets' ``config.accumulate``), made
        once per frame and window with a frame cache."""
        params, drive = params or self.config.accumulate, self.drives[di]

        def make() -> tuple[np.ndarray, ...]:
            r = accumulated_returns(drive, frame, self.trajectory(di), params, self.config.sparsify,
                                    self._motion_poses(di)).returns
            return r.uv, r.z.astype(np.float32), r.rings, r.source

        if self._frames is None:
            return tuple(dict(zip(ACCUMULATED, make(), strict=True))[n] for n in wanted)
        if (di, params) not in self._accumulated_keys:   # once per drive, window and process: it hashes the poses
            self._accumulated_keys[di, params] = accumulated_key(self.config.sparsify, params, self.trajectory(di))
        return self._frames.accumulated(drive, frame, self._accumulated_keys[di, params], make, wanted)

    def ground_truth(self, drive: Drive, frame: int, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) float32 metres; zeros where the requested source has nothing for this frame, so
        the metrics count the frame as without ground truth instead of failing the run."""
        try:
            gt, _ = ground_truth_depth(drive, frame, self.config.gt_source)
        except DataError:
            return np.zeros(shape, dtype=np.float32)
        return np.ascontiguousarray(gt, dtype=np.float32)
