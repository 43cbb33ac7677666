"""``/v1/poses``: a pose from the pose cache, or computed on a miss from the drive on disk.

Drives are named as in the cache (``2011_09_26/2011_09_26_drive_0009_sync``, ``sequences/00``). A
drive the cache does not know is looked up under the data root: ``<root>/<drive>`` or
``<root>/<any folder>/<drive>``, or a path relative to the root. A pose computed on a miss is
the raw PnP pose of the pair (method ``pnp``) exactly as a build computes it, with the cache's
build parameters; it is kept in memory (the cache file is written by pose jobs only).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from api.service.traffic.security import PathError, confine
from geoservice.errors import DataError
from geoservice.kitti.drive import Drive, open_drive
from geoservice.poses.cache import DriveRecord, PoseCache
from geoservice.poses.compute import compute_chunk
from geoservice.poses.drive_poses import cache_trajectory
from geoservice.poses.estimate import PoseBuildParams
from geoservice.types import PoseMethod, PoseStatus, RelativePose


class NotFound(LookupError):
    """A drive or frame that is not there (404); str() says what."""


def resolve_under_root(root: Path, name: str) -> tuple[Drive, str]:
    """The drive called (or at) ``name`` under ``root`` and its path relative to the root.
    PathError for a path that is not allowed, NotFound when there is no such drive."""
    candidates = [confine(root, name)]
    for sub in sorted(p.name for p in root.iterdir() if p.is_dir()):
        try:
            candidates.append(confine(root, f"{sub}/{name}"))
        except PathError:
            continue
    for path in candidates:
        try:
            if not path.is_dir() or path == root.resolve():
                continue
            drive = open_drive(path)
        except (DataError, OSError):  # OSError: unreadable, or a name the file system refuses
            continue
        return drive, drive.path.relative_to(root.resolve()).as_posix()
    raise NotFound(f"drive {name!r} not found under the data root")


def identity_pose(frame: int, method: PoseMethod) -> RelativePose:
    """The pose of a frame relative to itself."""
    return RelativePose(frame, frame, np.eye(4), PoseStatus.OK, method=method, reason="the same frame")


class PoseLookup:
    """Reads the pose cache (opened read-only when it exists) and computes missing pairs."""

    def __init__(self, cache_path: Path | None, data_root: Path | None, memory: int = 1024) -> None:
        self.cache_path, self.data_root, self.memory = cache_path, data_root, memory
        self._cache: PoseCache | None = None
        self._lock = threading.Lock()
        self._computed: OrderedDict[tuple[str, int, int], RelativePose] = OrderedDict()

    def close(self) -> None:
        with self._lock:
            if self._cache is not None:
                self._cache.close()
                self._cache = None

    def _open(self) -> PoseCache | None:
        """The cache, once a build has created it (call with the lock held)."""
        if self._cache is None and self.cache_path is not None and self.cache_path.exists():
            try:
                self._cache = PoseCache(self.cache_path)
            except DataError:
                return None  # created but not initialised yet by its first build
        return self._cache

    def status(self) -> str:
        """"readable", "not built yet" or "not configured" (DataError when it cannot be read)."""
        if self.cache_path is None:
            return "not configured"
        with self._lock:
            cache = self._open()
            if cache is None:
                return "not built yet"
            cache.count()
        return "readable"

    def params(self) -> dict | None:
        """The build parameters recorded in the cache (None before the first build)."""
        with self._lock:
            cache = self._open()
            return None if cache is None else dict(cache.params)

    def drive_record(self, name: str) -> DriveRecord | None:
        with self._lock:
            cache = self._open()
            return None if cache is None else cache.drive(name)

    def cached(self, drive: str, target: int, source: int, method: PoseMethod) -> RelativePose | None:
        with self._lock:
            cache = self._open()
            return None if cache is None else cache.get(drive, target, source, method)

    def resolve(self, name: str) -> Drive:
        """A drive known to the cache, else found under the data root."""
        record = self.drive_record(name)
        if record is not None:
            return open_drive(record.path)
        if self.data_root is None:
            raise NotFound(f"drive {name!r} is not in the pose cache (and this server has no data root to "
                           "compute poses from)")
        return resolve_under_root(self.data_root, name)[0]

    def trajectory(self, name: str) -> tuple[Drive, dict[int, np.ndarray]]:
        """The drive called ``name`` and its smoothed trajectory (T_world_cam per frame) from the cache.
        NotFound when the cache holds no poses of it."""
        drive = self.resolve(name)
        with self._lock:
            cache = self._open()
            if cache is None or cache.drive(drive.name) is None:
                raise NotFound(f"{drive.name} is not in the pose cache: build its poses first (POST /v1/pose-jobs)")
            try:
                return drive, cache_trajectory(cache, drive)
            except DataError as exc:
                raise NotFound(exc.problem) from None

    def lookup(self, name: str, target: int, source: int, method: PoseMethod, compute: bool = True
               ) -> tuple[str, RelativePose, bool]:
        """(drive name, pose, from the cache?) of a pair. NotFound when it is neither cached nor computable.
        A frame against itself is the identity (of a drive and frame that exist)."""
        if target == source:
            drive = self.resolve(name)
            if target not in set(drive.image_frames):
                raise NotFound(f"{drive.name} has no image {target}")
            return drive.name, identity_pose(target, method), False
        pose = self.cached(name, target, source, method)
        if pose is not None:
            return name, pose, True
        drive = self.resolve(name)
        if drive.name != name:
            pose = self.cached(drive.name, target, source, method)
            if pose is not None:
                return drive.name, pose, True
        if not compute:
            raise NotFound(f"no {method} pose of {drive.name} {target}->{source} in the pose cache")
        return drive.name, self.compute(drive, target, source), False

    def lookup_many(self, name: str, pairs: list[tuple[int, int]], method: PoseMethod
                    ) -> tuple[str, list[RelativePose | None]]:
        """(drive name, cached pose or None per pair), from the cache only. NotFound for a drive that
        is neither in the cache nor under the data root."""
        if self.drive_record(name) is None:
            name = self.resolve(name).name
        with self._lock:
            cache = self._open()
            return name, [identity_pose(t, method) if t == s else (None if cache is None else
                                                                   cache.get(name, t, s, method)) for t, s in pairs]

    def compute(self, drive: Drive, target: int, source: int) -> RelativePose:
        """The raw PnP pose of one pair, as a build with the cache's parameters computes it."""
        missing = [f"image {f}" for f in (target, source) if f not in set(drive.image_frames)]
        if target not in set(drive.scan_frames):
            missing.append(f"scan {target}")
        if missing:
            raise NotFound(f"{drive.name} has no " + ", ".join(missing))
        key = (drive.name, int(target), int(source))
        with self._lock:
            if key in self._computed:
                self._computed.move_to_end(key)
                return self._computed[key]
        recorded = self.params()
        params = PoseBuildParams() if recorded is None else PoseBuildParams.from_dict(recorded)
        pose = compute_chunk(str(drive.path), [(int(target), int(source))], params)[0]
        if self.memory:
            with self._lock:
                self._computed[key] = pose
                while len(self._computed) > self.memory:
                    self._computed.popitem(last=False)
        return pose
