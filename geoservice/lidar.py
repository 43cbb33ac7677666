"""KITTI LiDAR sweeps: loading with validation, ring recovery, beam selection, motion compensation.

A KITTI ``.bin`` holds float32 (x, y, z, reflectance) in the velodyne frame (x forward, y left,
z up, metres), stored beam after beam; each beam is one counter-clockwise sweep in file order, so a
new beam starts where the azimuth wraps.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import read_file_bytes
from geoservice.se3 import invert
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


def official_rings(num_rings: int, beams: int) -> list[int]:
    """Ring ids kept to simulate a ``beams``-beam LiDAR from a ``num_rings``-ring sweep.

    Keeps one ring in ``num_rings // beams``, as the official LiDARTouch code does for 4 of 64
    (``range(n - 8, -1, -16)`` = 56, 40, 24, 8), generalised to any divisor.
    """
    if beams <= 0 or num_rings % beams:
        raise ValueError(f"cannot keep {beams} beams of a {num_rings}-ring sweep evenly "
                         f"({num_rings} is not a multiple of {beams}); give explicit ring ids")
    step = num_rings // beams
    if step == 1:
        return list(range(num_rings))
    return list(range(num_rings - step // 2, -1, -step))


def select_rings(scan: Scan, beams: int | None = None, rings: Sequence[int] | None = None) -> np.ndarray:
    """(N,) bool mask of the points on the kept rings: ``rings`` explicitly, or ``beams`` by the
    official choice. Neither: every point."""
    if rings is None and beams is None:
        return np.ones(len(scan.points), dtype=bool)
    if rings is None:
        try:
            rings = official_rings(scan.num_rings, int(beams))
        except ValueError as exc:
            raise DataError(scan.path, str(exc)) from None
    # A lookup table over ring ids: one gather instead of a set-membership test per point.
    table = np.zeros(MAX_RINGS + 1, dtype=bool)
    wanted = np.asarray(list(rings), dtype=np.int64)
    table[wanted[(wanted >= 0) & (wanted <= MAX_RINGS)]] = True
    return table[scan.rings]


def yaw_translation(T: np.ndarray) -> tuple[float, np.ndarray]:
    """The yaw (rad, about z) and translation (3,) of a (4, 4) motion, roll and pitch ignored."""
    return float(np.arctan2(T[1, 0], T[0, 0])), T[:3, 3].copy()


def motion_compensate(points: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Undo the ego motion during a sweep, vectorised over points.

    points: (N, >=3) velodyne points of one sweep (metres), any subset of it in file order.
    motion: (4, 4) T_0_1, the velodyne frame one frame period later expressed in the frame of this
            sweep (the OXTS motion between frame i and i+1).
    A point at azimuth phi (degrees, [0, 360)) was measured a fraction s = phi / 360 of the period
    into its beam's sweep; it is moved by the fraction s of the motion, yaw and translation only
    (linear in scan time, as the official recipe does). Returns (N, 3) float32.
    """
    yaw, t = yaw_translation(motion)
    s = azimuth_deg(points.astype(np.float64)) / 360.0
    a = s * yaw
    c, sn = np.cos(a), np.sin(a)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty((len(points), 3), dtype=np.float32)
    out[:, 0] = c * x - sn * y + s * t[0]
    out[:, 1] = sn * x + c * y + s * t[1]
    out[:, 2] = z + s * t[2]
    return out


def sweep_motion(imu_poses: dict[int, np.ndarray], frame: int, T_velo_imu: np.ndarray) -> np.ndarray:
    """T_0_1 for :func:`motion_compensate` of ``frame`` from the OXTS IMU poses (T_world_imu per frame).

    Uses the motion to the next frame; for the last frame of a drive (where the official recipe
    fails and saves zeros) the motion from the previous frame, i.e. constant body-frame velocity.
    """
    if frame + 1 in imu_poses:
        T_imu = invert(imu_poses[frame]) @ imu_poses[frame + 1]
    elif frame - 1 in imu_poses and frame in imu_poses:
        T_imu = invert(imu_poses[frame - 1]) @ imu_poses[frame]
    else:
        raise KeyError(f"no OXTS pose for frame {frame} and a neighbour")
    return T_velo_imu @ T_imu @ invert(T_velo_imu)
