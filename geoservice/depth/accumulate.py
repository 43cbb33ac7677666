"""The N-beam returns of the neighbouring frames t-P..t+F moved into frame t with the drive's poses.

Each kept return keeps its source frame and ring, where it fell in its own image (for the
photometric check of :mod:`geoservice.depth.photo_check`) and where it falls in frame t's. The
returns are selected and motion-compensated as frame t's own scan is
(:class:`geoservice.depth.sparsify.SparsifyParams`), so that an accumulated frame holds the same
kind of points as a single one, only more of them. The filters that drop the points another view
saw but frame t cannot (hidden behind nearer geometry, or on an object that moved):
:mod:`geoservice.depth.visibility` and :mod:`geoservice.depth.photo_check`; together in
:func:`geoservice.depth.accumulated_depth.accumulated_returns`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from geoservice.depth.lidar import motion_compensate, select_rings, sweep_motion
from geoservice.depth.sparsify import SparsifyParams
from geoservice.errors import DataError
from geoservice.geometry.projection import project
from geoservice.geometry.se3 import invert, transform_points
from geoservice.kitti.drive import Drive


@dataclass(frozen=True)
class Window:
    """Frames t - before .. t + after around a target frame t (0 : 0 is the frame alone)."""

    before: int = 5
    after: int = 5

    def __post_init__(self) -> None:
        if self.before < 0 or self.after < 0:
            raise ValueError(f"a window counts frames before and after t: {self.before}:{self.after} has a "
                             "negative side")

    @classmethod
    def parse(cls, text: str) -> Window:
        """``"P:F"`` (P frames before, F after) or ``"P"`` (P before, none after: causal)."""
        parts = str(text).split(":")
        try:
            values = [int(p) for p in parts]
        except ValueError:
            raise ValueError(f"a window is P:F or P, whole numbers of frames, not {text!r}") from None
        if len(values) not in (1, 2):
            raise ValueError(f"a window is P:F or P, not {text!r}")
        return cls(values[0], values[1] if len(values) == 2 else 0)

    @property
    def causal(self) -> bool:
        return self.after == 0

    def frames(self, t: int, available: set[int]) -> list[int]:
        """The frames of the window around ``t`` that are in ``available``, t first."""
        around = [t + o for o in range(-self.before, self.after + 1) if o != 0]
        return [t] + [f for f in around if f in available]

    def __str__(self) -> str:
        return f"{self.before}:{self.after}"


@dataclass(frozen=True)
class MovedReturns:
    """The returns of the window's scans in frame t's image (M points).

    uv:      (M, 2) float64 sub-pixel coordinates in frame t's image
    z:       (M,) float64 camera depth in frame t, metres
    rings:   (M,) int16 ring id in its own scan
    source:  (M,) int64 frame the point was measured at (t for frame t's own returns)
    uv_src:  (M, 2) float64 coordinates in its own frame's image (non-finite where behind that camera)
    z_src:   (M,) float64 camera depth in its own frame, metres
    target:  t
    """

    uv: np.ndarray
    z: np.ndarray
    rings: np.ndarray
    source: np.ndarray
    uv_src: np.ndarray
    z_src: np.ndarray
    target: int

    @property
    def own(self) -> np.ndarray:
        """(M,) bool: frame t's own returns."""
        return self.source == self.target

    def subset(self, keep: np.ndarray) -> MovedReturns:
        return MovedReturns(self.uv[keep], self.z[keep], self.rings[keep], self.source[keep],
                            self.uv_src[keep], self.z_src[keep], self.target)


def relative_to(poses: Mapping[int, np.ndarray], t: int, frames: list[int]) -> dict[int, np.ndarray]:
    """T_t_s (camera s -> camera t, metres) of every frame s in ``frames`` from T_world_cam per frame.
    KeyError names the first frame (t or one of ``frames``) without a pose."""
    missing = [f for f in [t, *frames] if f not in poses]
    if missing:
        raise KeyError(missing[0])
    T_t_world = invert(poses[t])
    return {s: T_t_world @ poses[s] for s in frames}


def camera_points(drive: Drive, frame: int, params: SparsifyParams,
                  imu_poses: dict[int, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 camera-frame points and (N,) ring ids of the kept beams of ``frame``'s scan,
    motion-compensated as :func:`geoservice.depth.sparsify.frame_sparse_depth` does."""
    scan = drive.scan(frame)
    keep = select_rings(scan, params.beams, params.rings)
    pts = scan.points[keep]
    if params.motion_compensation:
        if imu_poses is None or drive.calibration.T_velo_imu is None:
            raise DataError(drive.path, "motion compensation needs OXTS records and calib_imu_to_velo.txt")
        xyz = motion_compensate(pts, sweep_motion(imu_poses, frame, drive.calibration.T_velo_imu))
    else:
        xyz = pts[:, :3]
    X = transform_points(drive.calibration.T_cam_velo, np.asarray(xyz, dtype=np.float64))
    return X, scan.rings[keep]


def move_returns(drive: Drive, t: int, T_t_s: dict[int, np.ndarray], params: SparsifyParams,
                 imu_poses: dict[int, np.ndarray] | None = None) -> MovedReturns:
    """The returns of every frame s of ``T_t_s`` (frame t first, then the others) that fall in frame
    t's image in front of its camera. DataError on a broken scan."""
    calib = drive.calibration
    if calib.image_size is None:
        raise DataError(drive.path, "image size unknown: no S_rect_02 in the calibration and no image")
    w, h = calib.image_size
    parts = []
    for s in [t] + [f for f in T_t_s if f != t]:
        X_s, rings = camera_points(drive, s, params, imu_poses)
        X_t = X_s if s == t else transform_points(T_t_s[s], X_s)
        uv, z = project(calib.K, X_t)
        inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        uv_s, z_s = project(calib.K, X_s[inside])
        uv_s = np.where((z_s > 0)[:, None], uv_s, np.nan)
        parts.append((uv[inside], z[inside], rings[inside], np.full(int(inside.sum()), s, np.int64), uv_s, z_s))
    return MovedReturns(*(np.concatenate(a) for a in zip(*parts, strict=True)), target=int(t))
