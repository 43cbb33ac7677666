"""KITTI calibration files: parsing with validation, and writing (for synthetic drives).

KITTI raw (one folder per date): ``calib_cam_to_cam.txt`` (P_rect_02, S_rect_02, R_rect_00),
``calib_velo_to_cam.txt`` (R, T: velodyne -> unrectified cam0), ``calib_imu_to_velo.txt`` (R, T).
KITTI odometry: ``calib.txt`` with P0..P3 (rectified) and Tr (velodyne -> rectified cam0).

The colour camera is camera 2. Its intrinsics are those of the RECTIFIED image, K = P_rect_02[:, :3];
the projection of a velodyne point is x ~ P_rect_02 R_rect_00 T_velo->cam0 X.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.geometry.se3 import is_rotation, make_T
from geoservice.types import Calibration

RAW_CAM_TO_CAM = "calib_cam_to_cam.txt"
RAW_VELO_TO_CAM = "calib_velo_to_cam.txt"
RAW_IMU_TO_VELO = "calib_imu_to_velo.txt"
ODOMETRY_CALIB = "calib.txt"

_NON_NUMERIC_KEYS = {"calib_time"}


def parse_kv(text: str, source: str) -> dict[str, np.ndarray]:
    """Parse ``key: v1 v2 ...`` lines into float64 arrays; DataError on a malformed line."""
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or not key:
            raise DataError(source, f"line {lineno} is not 'key: values'")
        if key in _NON_NUMERIC_KEYS:
            continue
        try:
            out[key] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataError(source, f"line {lineno} ({key}) holds a value that is not a number") from None
    return out


def _read_text(path: Path, what: str) -> str:
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError(path, f"{what} calibration file not found") from None
    except OSError as exc:
        raise DataError(path, f"cannot read {what} calibration: {exc.strerror}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(path, f"{what} calibration is not a text file") from None


def _get(kv: dict[str, np.ndarray], key: str, n: int, source: str) -> np.ndarray:
    if key not in kv:
        raise DataError(source, f"missing {key}")
    v = kv[key]
    if v.size != n:
        raise DataError(source, f"{key} has {v.size} values, expected {n}")
    if not np.all(np.isfinite(v)):
        raise DataError(source, f"{key} holds non-finite values")
    return v


def _rotation(kv: dict[str, np.ndarray], key: str, source: str) -> np.ndarray:
    R = _get(kv, key, 9, source).reshape(3, 3)
    if not is_rotation(R):
        raise DataError(source, f"{key} is not a rotation matrix (not orthonormal or determinant != 1)")
    return R


def _rig_offset(t: np.ndarray, key: str, source: str, limit_m: float = 20.0) -> np.ndarray:
    if np.linalg.norm(t) > limit_m:
        raise DataError(source, f"{key} is {np.linalg.norm(t):.1f} m long: not a sensor rig offset")
    return t


def _translation(kv: dict[str, np.ndarray], key: str, source: str) -> np.ndarray:
    return _rig_offset(_get(kv, key, 3, source), key, source)


def _projection(kv: dict[str, np.ndarray], key: str, source: str) -> np.ndarray:
    P = _get(kv, key, 12, source).reshape(3, 4)
    K = P[:, :3]
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DataError(source, f"{key} has non-positive focal lengths")
    if abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 1e-6 or abs(K[2, 2] - 1.0) > 1e-6:
        raise DataError(source, f"{key} is not a rectified projection matrix (last row must be 0 0 1)")
    return P


def _baseline(P: np.ndarray) -> np.ndarray:
    """T_cam_cam0 of a rectified camera: P = K [I | t] gives t = K^-1 P[:, 3]."""
    return make_T(np.eye(3), np.linalg.solve(P[:, :3], P[:, 3]))


def parse_raw_calibration(cam_to_cam: str, velo_to_cam: str, imu_to_velo: str | None = None,
                          sources: tuple[str, str, str] = (RAW_CAM_TO_CAM, RAW_VELO_TO_CAM, RAW_IMU_TO_VELO),
                          camera: int = 2) -> Calibration:
    """Calibration of KITTI raw camera ``camera`` from the texts of the calibration files."""
    s_cam, s_velo, s_imu = sources
    cam = parse_kv(cam_to_cam, s_cam)
    P = _projection(cam, f"P_rect_{camera:02d}", s_cam)
    R_rect = _rotation(cam, "R_rect_00", s_cam)
    size = None
    if f"S_rect_{camera:02d}" in cam:
        w, h = _get(cam, f"S_rect_{camera:02d}", 2, s_cam)
        if w < 1 or h < 1 or w != int(w) or h != int(h):
            raise DataError(s_cam, f"S_rect_{camera:02d} is not a positive image size")
        size = (int(w), int(h))
    velo = parse_kv(velo_to_cam, s_velo)
    T_cam0_velo = make_T(_rotation(velo, "R", s_velo), _translation(velo, "T", s_velo))
    T_cam_cam0 = _baseline(P)
    T_cam_velo = T_cam_cam0 @ make_T(R_rect, np.zeros(3)) @ T_cam0_velo
    T_velo_imu = None
    if imu_to_velo is not None:
        imu = parse_kv(imu_to_velo, s_imu)
        T_velo_imu = make_T(_rotation(imu, "R", s_imu), _translation(imu, "T", s_imu))
    return Calibration(K=P[:, :3].copy(), P=P, T_cam_velo=T_cam_velo, T_cam_cam0=T_cam_cam0,
                       T_velo_imu=T_velo_imu, image_size=size, source=s_cam)


def parse_odometry_calibration(text: str, source: str = ODOMETRY_CALIB, camera: int = 2,
                               image_size: tuple[int, int] | None = None) -> Calibration:
    """Calibration of KITTI odometry camera ``camera`` from the text of ``calib.txt``."""
    kv = parse_kv(text, source)
    P = _projection(kv, f"P{camera}", source)
    Tr = _get(kv, "Tr", 12, source).reshape(3, 4)
    if not is_rotation(Tr[:, :3]):
        raise DataError(source, "Tr is not a rigid transform (its rotation part is not a rotation)")
    T_cam0_velo = make_T(Tr[:, :3], _rig_offset(Tr[:, 3], "Tr", source))
    T_cam_cam0 = _baseline(P)
    return Calibration(K=P[:, :3].copy(), P=P, T_cam_velo=T_cam_cam0 @ T_cam0_velo, T_cam_cam0=T_cam_cam0,
                       T_velo_imu=None, image_size=image_size, source=source)


def load_raw_calibration(date_dir: str | Path, camera: int = 2) -> Calibration:
    """Calibration from a KITTI raw date folder (``calib_imu_to_velo.txt`` is optional)."""
    d = Path(date_dir)
    cam_p, velo_p, imu_p = d / RAW_CAM_TO_CAM, d / RAW_VELO_TO_CAM, d / RAW_IMU_TO_VELO
    imu_text = _read_text(imu_p, "IMU-to-velodyne") if imu_p.exists() else None
    return parse_raw_calibration(_read_text(cam_p, "camera"), _read_text(velo_p, "velodyne-to-camera"),
                                 imu_text, (str(cam_p), str(velo_p), str(imu_p)), camera)


def load_odometry_calibration(path: str | Path, camera: int = 2,
                              image_size: tuple[int, int] | None = None) -> Calibration:
    path = Path(path)
    return parse_odometry_calibration(_read_text(path, "odometry"), str(path), camera, image_size)


def load_calibration(path: str | Path, camera: int = 2) -> Calibration:
    """Calibration from any KITTI form: a raw date folder, a ``calib_cam_to_cam.txt`` (the velodyne file
    beside it), an odometry sequence folder or its ``calib.txt``."""
    p = Path(path)
    if p.is_dir():
        if (p / RAW_CAM_TO_CAM).exists():
            return load_raw_calibration(p, camera)
        if (p / ODOMETRY_CALIB).exists():
            return load_odometry_calibration(p / ODOMETRY_CALIB, camera)
        raise DataError(p, f"no {RAW_CAM_TO_CAM} or {ODOMETRY_CALIB} in this folder")
    if p.name == RAW_CAM_TO_CAM:
        return load_raw_calibration(p.parent, camera)
    if not p.exists():
        raise DataError(p, "calibration file not found")
    text = _read_text(p, "calibration")
    kv = parse_kv(text, str(p))
    if "P_rect_02" in kv or "P_rect_00" in kv:
        return load_raw_calibration(p.parent, camera)
    return parse_odometry_calibration(text, str(p), camera)


# --- writing (synthetic drives) -------------------------------------------------------------------

def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).ravel())


def format_raw_calibration(P_rect: dict[int, np.ndarray], R_rect_00: np.ndarray, image_size: tuple[int, int],
                           T_cam0_velo: np.ndarray, T_velo_imu: np.ndarray) -> tuple[str, str, str]:
    """Texts of calib_cam_to_cam.txt, calib_velo_to_cam.txt and calib_imu_to_velo.txt."""
    w, h = image_size
    cam = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for c in sorted(P_rect):
        K = P_rect[c][:, :3]
        cam += [f"S_{c:02d}: {_fmt([w, h])}", f"K_{c:02d}: {_fmt(K)}", f"D_{c:02d}: {_fmt(np.zeros(5))}",
                f"R_{c:02d}: {_fmt(np.eye(3))}", f"T_{c:02d}: {_fmt(np.zeros(3))}",
                f"S_rect_{c:02d}: {_fmt([w, h])}",
                f"R_rect_{c:02d}: {_fmt(R_rect_00 if c == 0 else np.eye(3))}",
                f"P_rect_{c:02d}: {_fmt(P_rect[c])}"]
    velo = ["calib_time: 01-Jan-2000 00:00:00", f"R: {_fmt(T_cam0_velo[:3, :3])}", f"T: {_fmt(T_cam0_velo[:3, 3])}",
            "delta_f: 0.000000e+00 0.000000e+00", "delta_c: 0.000000e+00 0.000000e+00"]
    imu = ["calib_time: 01-Jan-2000 00:00:00", f"R: {_fmt(T_velo_imu[:3, :3])}", f"T: {_fmt(T_velo_imu[:3, 3])}"]
    return "\n".join(cam) + "\n", "\n".join(velo) + "\n", "\n".join(imu) + "\n"


def format_odometry_calibration(P_rect: dict[int, np.ndarray], T_rect0_velo: np.ndarray) -> str:
    """Text of an odometry ``calib.txt``: P0..P3 and Tr (velodyne -> rectified cam0)."""
    lines = [f"P{c}: {_fmt(P_rect[c])}" for c in sorted(P_rect)]
    lines.append(f"Tr: {_fmt(T_rect0_velo[:3, :])}")
    return "\n".join(lines) + "\n"
