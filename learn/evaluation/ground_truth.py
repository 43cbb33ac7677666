"""Ground-truth depth for evaluation: the KITTI (improved) depth PNG of a frame, or the full 64-beam
scan projected into the image (the original Eigen protocol).

Both are (H, W) float32 metres at the drive's image size, 0 where there is no ground truth. The scan
version uses camera z and keeps the nearest return per pixel (not velodyne x, a known pitfall).
"""

from __future__ import annotations

import numpy as np

from geoservice.drive import Drive
from geoservice.errors import DataError
from geoservice.projection import sparse_depth

GT_SOURCES = ("auto", "png", "scan")


def scan_ground_truth(drive: Drive, frame: int) -> np.ndarray:
    """(H, W) float32 metres: every point of the frame's scan projected into the rectified image."""
    calib = drive.calibration
    if calib.image_size is None:
        raise DataError(drive.path, "image size unknown: cannot project the scan for ground truth")
    return sparse_depth(drive.scan(frame).xyz, calib.T_cam_velo, calib.K, calib.image_size).depth


def ground_truth_depth(drive: Drive, frame: int, source: str = "auto") -> tuple[np.ndarray, str]:
    """(H, W) float32 metres of ground truth and where it came from ("png" or "scan").

    ``auto`` takes the depth PNG when the drive has one for the frame, else the projected scan.
    DataError when the requested source is missing.
    """
    if source not in GT_SOURCES:
        raise ValueError(f"source must be one of {GT_SOURCES}, not {source!r}")
    if source in ("auto", "png"):
        gt = drive.depth_gt(frame)
        if gt is not None:
            return gt, "png"
        if source == "png":
            raise DataError(drive.depth_gt_path(frame), "no ground-truth depth PNG for this frame")
    return scan_ground_truth(drive, frame), "scan"
