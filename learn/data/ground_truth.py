"""Ground-truth depth for evaluation: KITTI's improved (annotated) depth PNG of a frame, or the full
64-beam scan projected into the image (the original Eigen protocol).

Both are (H, W) float32 metres at the drive's image size, 0 where there is no ground truth. The scan
version uses camera z and keeps the nearest return per pixel (not velodyne x, a known pitfall).
"""

from __future__ import annotations

import numpy as np

from geoservice.errors import DataError
from geoservice.geometry.projection import sparse_depth
from geoservice.kitti.drive import Drive

# auto: the improved ground truth where the frame has it, else the projected scan.
GT_SOURCES = ("auto", "improved", "velodyne")


def scan_ground_truth(drive: Drive, frame: int) -> np.ndarray:
    """(H, W) float32 metres: every point of the frame's scan projected into the rectified image."""
    calib = drive.calibration
    if calib.image_size is None:
        raise DataError(drive.path, "image size unknown: cannot project the scan for ground truth")
    return sparse_depth(drive.scan(frame).xyz, calib.T_cam_velo, calib.K, calib.image_size).depth


def ground_truth_depth(drive: Drive, frame: int, source: str = "auto") -> tuple[np.ndarray, str]:
    """(H, W) float32 metres of ground truth and where it came from ("improved" or "velodyne").

    ``auto`` takes the improved depth PNG when the frame has one (under the drive, or under the
    drive's ``depth_root``), else the projected scan. DataError when the requested source is missing.
    """
    gt, kind = find_ground_truth(drive, frame, source)
    if gt is None:
        raise DataError(drive.depth_gt_path(frame), "no improved ground-truth depth PNG for this frame")
    return gt, kind


def find_ground_truth(drive: Drive, frame: int, source: str = "auto") -> tuple[np.ndarray | None, str]:
    """As :func:`ground_truth_depth`, with None for an ``improved`` PNG that is not on disk (an
    evaluation counts and lists such frames instead of failing on them)."""
    if source not in GT_SOURCES:
        raise ValueError(f"source must be one of {GT_SOURCES}, not {source!r}")
    if source in ("auto", "improved"):
        gt = drive.depth_gt(frame)
        if gt is not None or source == "improved":
            return gt, "improved"
    return scan_ground_truth(drive, frame), "velodyne"
