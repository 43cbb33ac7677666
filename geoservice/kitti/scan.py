"""KITTI LiDAR sweeps on disk: a ``.bin`` read with validation, its rings recovered.

A KITTI ``.bin`` holds float32 (x, y, z, reflectance) in the velodyne frame (x forward, y left,
z up, metres), stored beam after beam; each beam is one counter-clockwise sweep in file order, so a
new beam starts where the azimuth wraps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import read_file_bytes
from geoservice.types import Scan

POINT_BYTES = 16
MAX_RINGS = 256  # far above any real sensor: more wraps than this means the file is not a sweep


def azimuth_deg(points: np.ndarray) -> np.ndarray:
    """(N,) azimuth in [0, 360) degrees of (N, >=2) velodyne points, counter-clockwise from x."""
    phi = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    return np.where(phi < 0, phi + 360.0, phi)


def ring_starts(points: np.ndarray) -> np.ndarray:
    """(R - 1,) int64 indices of the points that start a ring after the first: where the azimuth
    decreases by more than 180 degrees from one point to the next."""
    return np.flatnonzero(np.diff(azimuth_deg(points)) < -180.0) + 1


def ring_ids_from_starts(starts: np.ndarray, n: int) -> np.ndarray:
    """(n,) int16 ring id of each point in file order, from :func:`ring_starts`."""
    bounds = np.concatenate(([0], starts, [n]))
    return np.repeat(np.arange(len(bounds) - 1, dtype=np.int16), np.diff(bounds))


def ring_ids(points: np.ndarray) -> np.ndarray:
    """(N,) int16 ring id of each point in file order: a new ring starts where the azimuth
    decreases by more than 180 degrees from one point to the next."""
    return ring_ids_from_starts(ring_starts(points), len(points))


def parse_scan(data: bytes, source: str) -> Scan:
    """A :class:`Scan` from the bytes of a KITTI ``.bin``; DataError naming ``source`` on bad input."""
    n = len(data)
    if n == 0:
        raise DataError(source, "empty scan (0 bytes)")
    if n % POINT_BYTES:
        raise DataError(source, f"size {n} bytes is not a multiple of {POINT_BYTES} "
                                "(float32 x, y, z, reflectance per point): truncated or not a KITTI scan")
    pts = np.frombuffer(data, dtype=np.float32).reshape(-1, 4)
    dropped = 0
    finite_xyzr = np.isfinite(pts)
    if not finite_xyzr.all():
        # 4 contiguous bools per point read as one uint32: all finite <=> 0x01010101 (fast row test)
        finite = finite_xyzr.view(np.uint32).ravel() == 0x01010101
        dropped = int(len(pts) - finite.sum())
        pts = pts[finite]
    if len(pts) == 0:
        raise DataError(source, f"empty scan: all {dropped} points are non-finite")
    starts = ring_starts(pts)
    num_rings = len(starts) + 1
    if num_rings > MAX_RINGS:
        raise DataError(source, f"not a LiDAR sweep: the azimuth wraps {num_rings - 1} times")
    return Scan(points=np.ascontiguousarray(pts), rings=ring_ids_from_starts(starts, len(pts)), num_rings=num_rings,
                dropped_nonfinite=dropped, path=source)


def load_scan(path: str | Path) -> Scan:
    """Read and validate a KITTI ``.bin`` sweep."""
    return parse_scan(read_file_bytes(path, "scan"), str(path))
