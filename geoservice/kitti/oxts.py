"""KITTI OXTS (GPS/IMU) records: parsing, metric poses in a local frame, velocities, writing.

Poses follow the KITTI devkit: Mercator projection with the scale of the first record's latitude,
rotation Rz(yaw) Ry(pitch) Rx(roll), and every pose expressed relative to the first one, so frame 0
is the identity. Poses are of the IMU/GPS unit: T_world_imu, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.geometry.se3 import invert, make_T, rpy_to_R

EARTH_RADIUS_M = 6378137.0

OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az",
    "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy",
    "navstat", "numsats", "posmode", "velmode", "orimode",
)
_F = {name: i for i, name in enumerate(OXTS_FIELDS)}


def parse_oxts_line(text: str, source: str) -> np.ndarray:
    """(30,) float64 record from the text of one OXTS file."""
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise DataError(source, "OXTS record holds a value that is not a number") from None
    if values.size != len(OXTS_FIELDS):
        raise DataError(source, f"OXTS record has {values.size} values, expected {len(OXTS_FIELDS)}")
    if not np.all(np.isfinite(values[:6])):
        raise DataError(source, "OXTS position or orientation is not finite")
    return values


def read_oxts_file(path: str | Path) -> np.ndarray:
    path = Path(path)
    try:
        return parse_oxts_line(path.read_text(), str(path))
    except FileNotFoundError:
        raise DataError(path, "OXTS file not found") from None
    except UnicodeDecodeError:
        raise DataError(path, "OXTS file is not text") from None


def mercator_scale(lat_deg: float) -> float:
    return float(np.cos(np.radians(lat_deg)))


def latlon_to_mercator(lat_deg: np.ndarray, lon_deg: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Metric Mercator coordinates (east, north) in metres, as the KITTI devkit computes them."""
    mx = scale * EARTH_RADIUS_M * np.radians(lon_deg)
    my = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + np.asarray(lat_deg)) / 2.0))
    return mx, my


def mercator_to_latlon(mx: np.ndarray, my: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`latlon_to_mercator`."""
    lon = np.degrees(np.asarray(mx) / (scale * EARTH_RADIUS_M))
    lat = 2.0 * np.degrees(np.arctan(np.exp(np.asarray(my) / (scale * EARTH_RADIUS_M)))) - 90.0
    return lat, lon


def absolute_imu_poses(records: np.ndarray, scale: float) -> np.ndarray:
    """(N, 4, 4) T_mercator_imu of (N, 30) records, before making them relative to the first."""
    lat, lon, alt = records[:, _F["lat"]], records[:, _F["lon"]], records[:, _F["alt"]]
    mx, my = latlon_to_mercator(lat, lon, scale)
    out = np.empty((len(records), 4, 4))
    for i, r in enumerate(records):
        out[i] = make_T(rpy_to_R(r[_F["roll"]], r[_F["pitch"]], r[_F["yaw"]]), [mx[i], my[i], alt[i]])
    return out


@dataclass(frozen=True)
class OxtsSequence:
    """The OXTS records of a drive, keyed by frame index.

    frames:  (N,) int64 frame indices, increasing.
    records: (N, 30) float64, fields in :data:`OXTS_FIELDS` order.
    """

    frames: np.ndarray
    records: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_row", {int(f): i for i, f in enumerate(self.frames)})

    def __len__(self) -> int:
        return len(self.frames)

    def __contains__(self, frame: int) -> bool:
        return int(frame) in self._row

    def record(self, frame: int) -> np.ndarray:
        return self.records[self._row[int(frame)]]

    def field(self, name: str) -> np.ndarray:
        """(N,) values of one field for every record."""
        return self.records[:, _F[name]]

    def imu_poses(self) -> dict[int, np.ndarray]:
        """T_world_imu per frame, world = the IMU frame of the first record (devkit convention)."""
        scale = mercator_scale(self.records[0, _F["lat"]])
        T = absolute_imu_poses(self.records, scale)
        T0_inv = invert(T[0])
        return {int(f): T0_inv @ T[i] for i, f in enumerate(self.frames)}

    def camera_poses(self, T_cam_imu: np.ndarray) -> dict[int, np.ndarray]:
        """T_world_cam per frame: the reference camera trajectory implied by the OXTS poses."""
        T_imu_cam = invert(T_cam_imu)
        return {f: T @ T_imu_cam for f, T in self.imu_poses().items()}

    def velocity(self, frame: int) -> np.ndarray:
        """(3,) forward, leftward, upward velocity of the vehicle, m/s."""
        r = self.record(frame)
        return r[[_F["vf"], _F["vl"], _F["vu"]]].copy()

    def relative_motion(self, frame_a: int, frame_b: int, T_x_imu: np.ndarray | None = None) -> np.ndarray:
        """T_b_a: maps points of the sensor frame at ``frame_a`` into the one at ``frame_b``.

        The sensor is the IMU, or the frame x given by ``T_x_imu`` (e.g. a camera's T_cam_imu).
        """
        poses = self.imu_poses()
        T = invert(poses[int(frame_b)]) @ poses[int(frame_a)]
        if T_x_imu is not None:
            T = T_x_imu @ T @ invert(T_x_imu)
        return T


def read_oxts_folder(folder: str | Path, frames: list[int] | None = None, digits: int = 10) -> OxtsSequence:
    """Read ``folder/NNNNNNNNNN.txt`` for the given frames (all present when None)."""
    folder = Path(folder)
    if frames is None:
        frames = sorted(int(p.stem) for p in folder.glob("*.txt") if p.stem.isdigit())
    if not frames:
        raise DataError(folder, "no OXTS records")
    records = np.stack([read_oxts_file(folder / f"{f:0{digits}d}.txt") for f in frames])
    return OxtsSequence(np.asarray(frames, dtype=np.int64), records)


def format_oxts_record(values: np.ndarray) -> str:
    """One OXTS file's text; integer status fields written as integers, the rest with full precision."""
    parts = []
    for name, v in zip(OXTS_FIELDS, values, strict=True):
        if name in ("navstat", "numsats", "posmode", "velmode", "orimode"):
            parts.append(str(int(v)))
        else:
            parts.append(repr(float(v)))
    return " ".join(parts) + "\n"
