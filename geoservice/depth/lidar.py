"""A sweep's beams and motion: the rings an N-beam LiDAR keeps, motion compensation of a sweep.

The sweep and its ring ids come from :mod:`geoservice.kitti.scan`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from geoservice.errors import DataError
from geoservice.geometry.se3 import invert
from geoservice.kitti.scan import MAX_RINGS, azimuth_deg
from geoservice.types import Scan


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
