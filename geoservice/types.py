"""Plain data types that cross the layers: calibration, scans, sparse depth maps, relative poses.

They hold NumPy arrays only, so the learning module and the HTTP service use them without
knowing where they came from (KITTI raw, KITTI odometry, a synthetic drive, an upload).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from geoservice.errors import DataError


@dataclass(frozen=True)
class Calibration:
    """Calibration of the colour camera (image_02 / image_2) and the LiDAR of a drive.

    K:           (3, 3) float64, intrinsics of the RECTIFIED colour camera (P_rect_02[:, :3] / P2[:, :3]), px.
    P:           (3, 4) float64, its projection matrix from rectified cam0 coordinates.
    T_cam_velo:  (4, 4) float64, velodyne -> rectified colour camera (R_rect_00 and baseline included), m.
    T_cam_cam0:  (4, 4) float64, rectified cam0 -> rectified colour camera (the stereo baseline), m.
    T_velo_imu:  (4, 4) float64, IMU/GPS -> velodyne (KITTI raw only), m; None when unknown.
    image_size:  (width, height) of the rectified image in px; None when the files do not say.
    source:      the files it was read from, for messages.
    """

    K: np.ndarray
    P: np.ndarray
    T_cam_velo: np.ndarray
    T_cam_cam0: np.ndarray
    T_velo_imu: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    source: str = ""

    @property
    def T_cam_imu(self) -> np.ndarray | None:
        """(4, 4) IMU -> rectified colour camera, or None without IMU calibration."""
        return None if self.T_velo_imu is None else self.T_cam_velo @ self.T_velo_imu

    def check_image_size(self, size: tuple[int, int], where: str | Path | None) -> None:
        """DataError naming ``where`` when the calibration is for another image size than ``size``
        ((width, height) px); nothing to check where the calibration does not say its size."""
        if self.image_size is not None and tuple(self.image_size) != tuple(size):
            cw, ch = self.image_size
            raise DataError(where, f"image is {size[0]}x{size[1]} but the calibration is for {cw}x{ch}")

    def with_image_size(self, size: tuple[int, int]) -> Calibration:
        return Calibration(self.K, self.P, self.T_cam_velo, self.T_cam_cam0, self.T_velo_imu,
                           (int(size[0]), int(size[1])), self.source)

    def summary(self) -> dict:
        """JSON-ready summary: intrinsics, image size, baseline, LiDAR position in the camera frame."""
        T_velo_cam = np.linalg.inv(self.T_cam_velo)
        return {
            "fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]),
            "cx": float(self.K[0, 2]), "cy": float(self.K[1, 2]),
            "image_size": None if self.image_size is None else list(self.image_size),
            "baseline_from_cam0_m": [float(v) for v in self.T_cam_cam0[:3, 3]],
            "camera_in_velodyne_frame_m": [float(v) for v in T_velo_cam[:3, 3]],
            "has_imu": self.T_velo_imu is not None,
            "source": self.source,
        }


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep as stored in a KITTI ``.bin`` file.

    points:            (N, 4) float32, x y z (metres, velodyne frame) and reflectance, in file order.
    rings:             (N,) int16 ring id of every point (0 = first beam in the file), from the azimuth wrap.
    num_rings:         number of rings found in the sweep (64 for an HDL-64).
    dropped_nonfinite: points removed because a coordinate was NaN or infinite.
    path:              where it came from, for messages.
    """

    points: np.ndarray
    rings: np.ndarray
    num_rings: int
    dropped_nonfinite: int = 0
    path: str = ""

    @property
    def xyz(self) -> np.ndarray:
        return self.points[:, :3]


@dataclass(frozen=True)
class SparseDepth:
    """LiDAR points projected into the image with a z-buffer.

    depth:   (H, W) float32 metres, camera z, 0 where no point.
    uv:      (M, 2) float64 sub-pixel image coordinates of the kept points (pixel centres at integers).
    z:       (M,) float32 camera depth of the kept points, metres.
    index:   (M,) int64 index of each kept point in the input point array.
    in_image: number of input points that projected inside the image in front of the camera
             (before the z-buffer kept the nearest per pixel).
    rings:   (M,) ring id of each kept point where the scan's rings are known
             (:func:`geoservice.depth.sparsify.scan_sparse_depth`), else None.
    """

    depth: np.ndarray
    uv: np.ndarray
    z: np.ndarray
    index: np.ndarray
    in_image: int = 0
    extra: dict = field(default_factory=dict)
    rings: np.ndarray | None = None


class PoseStatus(StrEnum):
    """Status of a relative pose (stored and answered as its value). ``ok``, ``few_inliers``,
    ``smoothed`` and ``dropped_by_smoothing`` carry a usable transform.

    few_inliers: kept, but with too few inliers for its covariance to mean anything. rejected_by_*:
    the rules of :mod:`geoservice.poses.rejection` (the transform is kept for inspection, not used).
    smoothed: no usable measurement, the pose is the graph's. dropped_by_smoothing: the robust pass
    of the graph dropped its measurement as beyond its covariance; the pose is the graph's without it.
    """

    OK = "ok"
    FEW_INLIERS = "few_inliers"
    TOO_FEW_POINTS = "too_few_points"
    RANSAC_FAILED = "ransac_failed"
    REJECTED_BY_MEDIAN = "rejected_by_median"
    REJECTED_BY_DIRECTION = "rejected_by_direction"
    REJECTED_BY_CONSISTENCY = "rejected_by_consistency"
    REJECTED_BY_OXTS = "rejected_by_oxts"
    SMOOTHED = "smoothed"
    DROPPED_BY_SMOOTHING = "dropped_by_smoothing"
    INPUT_ERROR = "input_error"

    @property
    def usable(self) -> bool:
        return self in (PoseStatus.OK, PoseStatus.FEW_INLIERS, PoseStatus.SMOOTHED, PoseStatus.DROPPED_BY_SMOOTHING)

    @property
    def rejected(self) -> bool:
        return self.value.startswith("rejected_by_")


# Which pose of a pair: raw RANSAC PnP, after the rejection rules (geoservice.poses.rejection), or from the
# GTSAM pose graph.
PoseMethod = Literal["pnp", "filtered", "smoothed"]
POSE_METHODS: tuple[PoseMethod, ...] = get_args(PoseMethod)


@dataclass(frozen=True)
class RelativePose:
    """The motion between a target and a source frame, with its provenance and quality.

    T:            (4, 4) float64, maps points of the TARGET camera frame into the SOURCE camera frame
                  (metres); None when no pose could be computed.
    method:       :data:`PoseMethod`: "pnp" (raw RANSAC PnP), "filtered" (after the rejection rules:
                  length, direction, forward-backward, OXTS; :mod:`geoservice.poses.rejection`) or
                  "smoothed" (GTSAM pose graph).
    status:       :class:`PoseStatus`.
    inliers, inlier_ratio, rmse_px, correspondences: RANSAC quality (PnP); carried along by filtering.
    covariance:   (6, 6) marginal covariance in the GTSAM Pose3 tangent (rotation rad, translation m),
                  right perturbation; None when not computed.
    reason:       why a pose failed, in words.
    """

    target: int
    source: int
    T: np.ndarray | None
    status: PoseStatus
    method: PoseMethod = "pnp"
    inliers: int = 0
    inlier_ratio: float = 0.0
    rmse_px: float = float("nan")
    correspondences: int = 0
    covariance: np.ndarray | None = None
    reason: str = ""

    @property
    def usable(self) -> bool:
        return self.T is not None and PoseStatus(self.status).usable

    @property
    def translation_norm(self) -> float:
        return float("nan") if self.T is None else float(np.linalg.norm(self.T[:3, 3]))
