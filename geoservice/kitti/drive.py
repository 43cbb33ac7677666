"""One ``Drive`` abstraction over KITTI raw drives and KITTI odometry sequences.

KITTI raw:  ``<root>/<date>/<date>_drive_NNNN_sync/`` with ``image_02/data/*.png``,
            ``velodyne_points/data/*.bin``, ``oxts/data/*.txt`` and ``timestamps.txt`` files; the
            calibration files are in ``<root>/<date>/``.
KITTI odometry: ``<root>/sequences/NN/`` with ``calib.txt``, ``times.txt``, ``image_2/*.png``,
            ``velodyne/*.bin``; ground-truth poses in ``<root>/poses/NN.txt`` when present.

Everything is read lazily: a command that needs only scans and calibration works on a drive without
images, timestamps or OXTS. Frames are those present on disk, which may be fewer than the
timestamps list (an excerpt). Ground truth written by ``lidartouch synth`` (dense depth, instance
masks, poses) is found in the same places for both layouts:
``proj_depth/groundtruth/<image folder>/``, ``instances/<image folder>/`` and the poses file.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

from geoservice.errors import DataError
from geoservice.fileio import image_header_size, read_image
from geoservice.geometry.se3 import invert
from geoservice.kitti.calibration import (
    ODOMETRY_CALIB,
    RAW_CAM_TO_CAM,
    load_odometry_calibration,
    load_raw_calibration,
)
from geoservice.kitti.depth_png import read_depth_png
from geoservice.kitti.formats import parse_kitti_timestamp, read_poses_file, read_timestamp_lines
from geoservice.kitti.oxts import OxtsSequence, read_oxts_folder
from geoservice.kitti.scan import load_scan
from geoservice.types import Calibration, Scan


def _frames_in(folder: Path, suffix: str) -> list[int]:
    if not folder.is_dir():
        return []
    return sorted(int(p.stem) for p in folder.iterdir() if p.suffix == suffix and p.stem.isdigit())


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image file from its header (decoded only when the header says nothing)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64 * 1024)  # a JPEG frame header comes after its other segments
    except OSError:
        return None
    try:
        return image_header_size(head, str(path))
    except DataError:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        return None if img is None else (img.shape[1], img.shape[0])


# The parts of KITTI's data_depth_annotated tree, each holding <date>_drive_NNNN_sync folders.
ANNOTATED_PARTS = ("train", "val")


class Drive:
    """A sequence of camera frames and LiDAR sweeps on disk, with calibration and optional OXTS."""

    layout: str = ""
    digits: int = 10
    image_folder: str = ""

    def __init__(self, path: Path, depth_root: Path | None = None) -> None:
        self.path = Path(path)
        # KITTI ships its improved ground truth in a separate tree (data_depth_annotated); None: the
        # drive's own proj_depth/ folder.
        self.depth_root = None if depth_root is None else Path(depth_root)

    # --- identity -------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        """A stable identifier, e.g. ``2011_09_26/2011_09_26_drive_0009_sync`` or ``sequences/00``."""
        return f"{self.path.parent.name}/{self.path.name}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"

    # --- files ----------------------------------------------------------------------------------
    def image_path(self, frame: int) -> Path:
        raise NotImplementedError

    def scan_path(self, frame: int) -> Path:
        raise NotImplementedError

    @functools.cached_property
    def image_frames(self) -> list[int]:
        return _frames_in(self.image_path(0).parent, ".png")

    @functools.cached_property
    def scan_frames(self) -> list[int]:
        return _frames_in(self.scan_path(0).parent, ".bin")

    @property
    def frames(self) -> list[int]:
        """Frames with an image or a scan on disk, increasing."""
        return sorted(set(self.image_frames) | set(self.scan_frames))

    @property
    def paired_frames(self) -> list[int]:
        """Frames with both an image and a scan on disk, increasing (what depth from the LiDAR and its
        evaluation against the scan need)."""
        return sorted(set(self.image_frames) & set(self.scan_frames))

    def image(self, frame: int, grey: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 RGB rectified colour image, or its (H, W) grey version."""
        return read_image(self.image_path(frame), grey)

    def scan(self, frame: int) -> Scan:
        return load_scan(self.scan_path(frame))

    # --- calibration, time, poses ----------------------------------------------------------------
    @functools.cached_property
    def calibration(self) -> Calibration:
        calib = self._load_calibration()
        if calib.image_size is None and self.image_frames:
            size = _image_size(self.image_path(self.image_frames[0]))
            if size is not None:
                calib = calib.with_image_size(size)
        return calib

    def _load_calibration(self) -> Calibration:
        raise NotImplementedError

    def timestamps(self) -> dict[int, float] | None:
        """Seconds per frame (from the timestamps files), or None when absent."""
        return None

    def oxts(self) -> OxtsSequence | None:
        return None

    def _poses_path(self) -> Path:
        raise NotImplementedError

    def ground_truth_poses(self) -> dict[int, np.ndarray] | None:
        """T_world_cam of the colour camera per frame from a KITTI poses file (cam0 poses), or None."""
        p = self._poses_path()
        return self.colour_camera_poses(read_poses_file(p)) if p.exists() else None

    def colour_camera_poses(self, T_world_cam0: np.ndarray) -> dict[int, np.ndarray]:
        """T_world_cam of the colour camera per frame from (N, 4, 4) poses of rectified cam0 (KITTI
        poses files hold cam0 poses), frame i = line i."""
        T_cam0_cam = invert(self.calibration.T_cam_cam0)
        return {i: T @ T_cam0_cam for i, T in enumerate(T_world_cam0)}

    def oxts_camera_poses(self) -> dict[int, np.ndarray] | None:
        """T_world_cam of the colour camera per frame from OXTS (world = the OXTS local frame), or None
        without OXTS records or IMU calibration."""
        ox = self.oxts()
        T_cam_imu = self.calibration.T_cam_imu
        return None if ox is None or T_cam_imu is None else ox.camera_poses(T_cam_imu)

    # --- ground truth images ---------------------------------------------------------------------
    def depth_gt_path(self, frame: int) -> Path:
        """The frame's dense ground-truth PNG: under the drive, or with a ``depth_root`` under the
        annotated tree's ``{train,val}/<drive>/`` (the one that exists; train's when neither does)."""
        rel = Path("proj_depth") / "groundtruth" / self.image_folder / f"{frame:0{self.digits}d}.png"
        if self.depth_root is None:
            return self.path / rel
        found = [p for p in (self.depth_root / part / self.path.name / rel for part in ANNOTATED_PARTS) if p.exists()]
        return found[0] if found else self.depth_root / ANNOTATED_PARTS[0] / self.path.name / rel

    def instance_path(self, frame: int) -> Path:
        return self.path / "instances" / self.image_folder / f"{frame:0{self.digits}d}.png"

    def depth_gt(self, frame: int) -> np.ndarray | None:
        """(H, W) float32 metres of the dense ground truth, or None when the drive has none."""
        p = self.depth_gt_path(frame)
        return read_depth_png(p) if p.exists() else None

    def instances(self, frame: int) -> np.ndarray | None:
        """(H, W) int32 instance ids (0 = background), or None."""
        p = self.instance_path(frame)
        if not p.exists():
            return None
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise DataError(p, "not a single-channel instance mask PNG")
        return img.astype(np.int32)


class RawDrive(Drive):
    layout = "raw"
    digits = 10
    image_folder = "image_02"

    @property
    def date(self) -> str:
        return self.path.parent.name

    def image_path(self, frame: int) -> Path:
        return self.path / "image_02" / "data" / f"{frame:010d}.png"

    def scan_path(self, frame: int) -> Path:
        return self.path / "velodyne_points" / "data" / f"{frame:010d}.bin"

    def _load_calibration(self) -> Calibration:
        return load_raw_calibration(self.path.parent)

    def timestamps(self) -> dict[int, float] | None:
        for sub in ("image_02", "velodyne_points", "oxts"):
            p = self.path / sub / "timestamps.txt"
            if p.exists():
                return read_timestamp_lines(p, parse_kitti_timestamp)
        return None

    @functools.cache  # noqa: B019 - a drive lives as long as the process and holds few records
    def oxts(self) -> OxtsSequence | None:
        folder = self.path / "oxts" / "data"
        frames = _frames_in(folder, ".txt")
        return read_oxts_folder(folder, frames) if frames else None

    def _poses_path(self) -> Path:
        return self.path / "poses.txt"


class OdometryDrive(Drive):
    layout = "odometry"
    digits = 6
    image_folder = "image_2"

    def image_path(self, frame: int) -> Path:
        return self.path / "image_2" / f"{frame:06d}.png"

    def scan_path(self, frame: int) -> Path:
        return self.path / "velodyne" / f"{frame:06d}.bin"

    def _load_calibration(self) -> Calibration:
        return load_odometry_calibration(self.path / ODOMETRY_CALIB)

    def timestamps(self) -> dict[int, float] | None:
        p = self.path / "times.txt"
        return read_timestamp_lines(p, float) if p.exists() else None

    def _poses_path(self) -> Path:
        return self.path.parent.parent / "poses" / f"{self.path.name}.txt"


def _is_raw(p: Path) -> bool:
    return (p / "image_02").is_dir() or (p / "velodyne_points").is_dir()


def _is_odometry(p: Path) -> bool:
    return (p / ODOMETRY_CALIB).is_file() and ((p / "velodyne").is_dir() or (p / "image_2").is_dir())


def find_drives(root: str | Path) -> list[Drive]:
    """Every raw drive (``root/<date>/<drive>``) and odometry sequence (``root/sequences/NN``) under root."""
    root = Path(root)
    out: list[Drive] = []
    for date_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        if (date_dir / RAW_CAM_TO_CAM).exists():
            out += [RawDrive(d) for d in sorted(date_dir.iterdir()) if d.is_dir() and _is_raw(d)]
    seq_root = root / "sequences"
    if seq_root.is_dir():
        out += [OdometryDrive(d) for d in sorted(seq_root.iterdir()) if d.is_dir() and _is_odometry(d)]
    return out


def open_drive(path: str | Path, depth_root: str | Path | None = None) -> Drive:
    """Open a KITTI raw drive folder, an odometry sequence folder, or a root holding exactly one of them.

    ``depth_root``: KITTI's annotated depth tree (``data_depth_annotated``, holding ``train/`` and
    ``val/``), where the drive's improved ground truth lies; None: the drive's own ``proj_depth/``.
    """
    p = Path(path)
    if not p.exists():
        raise DataError(p, "drive folder not found")
    if not p.is_dir():
        raise DataError(p, "not a folder (expected a KITTI raw drive or odometry sequence)")
    if _is_raw(p):
        return RawDrive(p, depth_root)
    if _is_odometry(p):
        return OdometryDrive(p, depth_root)
    found = find_drives(p)
    if len(found) == 1:
        found[0].depth_root = None if depth_root is None else Path(depth_root)
        return found[0]
    if len(found) > 1:
        raise DataError(p, f"holds {len(found)} drives; name one of them: "
                           + ", ".join(str(d.path) for d in found[:5]))
    raise DataError(p, "not a KITTI raw drive (image_02/, velodyne_points/) or odometry sequence "
                       "(calib.txt, image_2/, velodyne/)")
