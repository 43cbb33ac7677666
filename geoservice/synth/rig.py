"""A KITTI-like sensor rig and ego trajectory, with exact poses and OXTS records.

Frames: world = ENU (x east along the street, y north/left, z up); the IMU frame is the vehicle
frame (x forward, y left, z up). The rig copies the KITTI layout: velodyne 1.73 m above the road,
IMU 0.80 m below and 0.81 m behind it, colour camera (cam2) 1.65 m high, 0.27 m ahead of the
velodyne, with a small R_rect_00 and the cam0 -> cam2 baseline in P_rect_02, so every matrix of the
calibration chain matters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.geometry.se3 import R_to_rpy, make_T, rot_x, rot_y, rot_z, rpy_to_R
from geoservice.kitti.calibration import format_odometry_calibration, format_raw_calibration
from geoservice.kitti.oxts import OXTS_FIELDS, latlon_to_mercator, mercator_scale, mercator_to_latlon
from geoservice.types import Calibration

KITTI_SIZE = (1242, 375)
KITTI_F = 721.5377
KITTI_CX, KITTI_CY = 609.5593, 172.854

# HDL-64E elevation angles, degrees, top beam first (the order of a KITTI .bin):
# upper block +2.0 .. -8.33 (32 lasers), lower block -8.83 .. -24.33 (32 lasers).
HDL64_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)])
LIDAR_AZIMUTH_STEPS = 2000
LIDAR_MAX_RANGE_M = 120.0
LIDAR_MIN_RANGE_M = 2.0

VELO_HEIGHT_M = 1.73
FRAME_PERIOD_S = 0.1
ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_ALT_M = 49.011, 8.416, 115.0


@dataclass(frozen=True)
class Rig:
    """The calibration of a synthetic drive (all (4, 4) float64, metres)."""

    K: np.ndarray
    image_size: tuple[int, int]
    P_rect: dict[int, np.ndarray]      # camera -> (3, 4) rectified projection matrix
    R_rect_00: np.ndarray
    T_cam0_velo: np.ndarray            # velodyne -> unrectified cam0
    T_velo_imu: np.ndarray

    @property
    def T_rect0_velo(self) -> np.ndarray:
        return make_T(self.R_rect_00, np.zeros(3)) @ self.T_cam0_velo

    @property
    def T_cam2_rect0(self) -> np.ndarray:
        P = self.P_rect[2]
        return make_T(np.eye(3), np.linalg.solve(P[:, :3], P[:, 3]))

    @property
    def T_cam2_velo(self) -> np.ndarray:
        return self.T_cam2_rect0 @ self.T_rect0_velo

    @property
    def T_cam2_imu(self) -> np.ndarray:
        return self.T_cam2_velo @ self.T_velo_imu

    def calibration(self) -> Calibration:
        return Calibration(K=self.K, P=self.P_rect[2], T_cam_velo=self.T_cam2_velo, T_cam_cam0=self.T_cam2_rect0,
                           T_velo_imu=self.T_velo_imu, image_size=self.image_size, source="synthetic rig")

    def raw_calibration_texts(self) -> tuple[str, str, str]:
        return format_raw_calibration(self.P_rect, self.R_rect_00, self.image_size, self.T_cam0_velo,
                                      self.T_velo_imu)

    def odometry_calibration_text(self) -> str:
        return format_odometry_calibration(self.P_rect, self.T_rect0_velo)


def kitti_like_rig(width: int = KITTI_SIZE[0], height: int = KITTI_SIZE[1]) -> Rig:
    """KITTI intrinsics scaled to (width, height), KITTI-like extrinsics with small misalignments."""
    sx, sy = width / KITTI_SIZE[0], height / KITTI_SIZE[1]
    f = KITTI_F * sx
    K = np.array([[f, 0.0, KITTI_CX * sx], [0.0, f, KITTI_CY * sy], [0.0, 0.0, 1.0]])
    # cam0 -> camera c of the rectified rig: X_c = X_0 + (b_c, 0, 0); cam2 is 6 cm left of cam0.
    baselines = {0: 0.0, 1: -0.537, 2: 0.06, 3: -0.477}
    P_rect = {c: K @ np.hstack([np.eye(3), [[b], [0.0], [0.0]]]) for c, b in baselines.items()}
    R_rect_00 = rot_x(np.radians(0.25)) @ rot_y(np.radians(-0.42)) @ rot_z(np.radians(0.57))
    # velodyne axes (x fwd, y left, z up) -> camera axes (x right, y down, z fwd), slightly misaligned.
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R_cv = rot_x(np.radians(-0.6)) @ rot_y(np.radians(0.35)) @ axes
    cam_in_velo = np.array([0.27, 0.0, -0.08])
    T_cam0_velo = make_T(R_cv, -R_cv @ cam_in_velo)
    T_velo_imu = make_T(rot_z(np.radians(0.05)), [-0.81, 0.32, -0.80])
    return Rig(K=K, image_size=(int(width), int(height)), P_rect=P_rect, R_rect_00=R_rect_00,
               T_cam0_velo=T_cam0_velo, T_velo_imu=T_velo_imu)


@dataclass(frozen=True)
class Trajectory:
    """The ego path: arc position s = speed * t along a gently weaving line in the driving lane,
    small roll and pitch oscillations; the IMU stays at a constant height."""

    speed: float = 10.0          # m/s
    lane_y: float = -1.75        # m, centre of the right-hand lane
    weave_amp: float = 0.35      # m
    weave_len: float = 70.0      # m
    roll_amp: float = np.radians(0.3)
    pitch_amp: float = np.radians(0.4)
    imu_height: float = 0.0      # set from the rig: velodyne 1.73 m high
    x0: float = 0.0
    phase: float = 0.0

    def path(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) of the lane path at arc parameter s (x = x0 + s)."""
        s = np.asarray(s, dtype=np.float64)
        k = 2 * np.pi / self.weave_len
        y = self.lane_y + self.weave_amp * np.sin(k * s + self.phase)
        dy = self.weave_amp * k * np.cos(k * s + self.phase)
        return self.x0 + s, y, np.arctan(dy)

    def imu_pose(self, t: float) -> np.ndarray:
        """T_world_imu at time t (s)."""
        x, y, yaw = self.path(self.speed * t)
        roll = self.roll_amp * np.sin(2 * np.pi * t / 3.1)
        pitch = self.pitch_amp * np.sin(2 * np.pi * t / 2.3 + 0.7)
        return make_T(rpy_to_R(roll, pitch, float(yaw)), [float(x), float(y), self.imu_height])


def trajectory_for(rig: Rig, **kwargs) -> Trajectory:
    """A trajectory whose velodyne sits VELO_HEIGHT_M above the road when level."""
    # T_velo_imu[:3, 3] is the IMU origin in the velodyne frame.
    return Trajectory(imu_height=VELO_HEIGHT_M + float(rig.T_velo_imu[2, 3]), **kwargs)


def oxts_record(traj: Trajectory, t: float, origin_mercator: tuple[float, float], scale: float) -> np.ndarray:
    """(30,) OXTS record at time t consistent with the trajectory (derivatives by central differences)."""
    h = 1e-4
    T = traj.imu_pose(t)
    Tm, Tp = traj.imu_pose(t - h), traj.imu_pose(t + h)
    p, pm, pp = T[:3, 3], Tm[:3, 3], Tp[:3, 3]
    v_w = (pp - pm) / (2 * h)
    a_w = (pp - 2 * p + pm) / (h * h) + np.array([0.0, 0.0, 9.81])  # accelerometers feel gravity
    R = T[:3, :3]
    W = (R.T @ (Tp[:3, :3] - Tm[:3, :3])) / (2 * h)  # body angular rate (skew)
    w_b = np.array([W[2, 1], W[0, 2], W[1, 0]])
    roll, pitch, yaw = R_to_rpy(R)
    Rz = rot_z(yaw)  # "parallel to earth surface" frame: heading only
    v_fl = Rz.T @ v_w
    a_fl = Rz.T @ a_w
    lat, lon = mercator_to_latlon(origin_mercator[0] + p[0], origin_mercator[1] + p[1], scale)
    a_b = R.T @ a_w
    w_fl = Rz.T @ (R @ w_b)
    values = {
        "lat": float(lat), "lon": float(lon), "alt": ORIGIN_ALT_M + p[2], "roll": roll, "pitch": pitch,
        "yaw": yaw, "vn": v_w[1], "ve": v_w[0], "vf": v_fl[0], "vl": v_fl[1], "vu": v_fl[2],
        "ax": a_b[0], "ay": a_b[1], "az": a_b[2], "af": a_fl[0], "al": a_fl[1], "au": a_fl[2],
        "wx": w_b[0], "wy": w_b[1], "wz": w_b[2], "wf": w_fl[0], "wl": w_fl[1], "wu": w_fl[2],
        "pos_accuracy": 0.01, "vel_accuracy": 0.01, "navstat": 4, "numsats": 10, "posmode": 5,
        "velmode": 5, "orimode": 6,
    }
    return np.array([values[k] for k in OXTS_FIELDS], dtype=np.float64)


def oxts_origin(traj: Trajectory) -> tuple[tuple[float, float], float]:
    """Mercator origin and scale such that the first record's latitude defines the scale (devkit)."""
    # The devkit scale uses the latitude of the FIRST record; place the world origin so that the
    # first IMU position maps to (ORIGIN_LAT_DEG, ORIGIN_LON_DEG).
    scale = mercator_scale(ORIGIN_LAT_DEG)
    mx0, my0 = latlon_to_mercator(ORIGIN_LAT_DEG, ORIGIN_LON_DEG, scale)
    p0 = traj.imu_pose(0.0)[:3, 3]
    return (float(mx0 - p0[0]), float(my0 - p0[1])), scale
