"""N-beam sparse depth of a LiDAR sweep in the rectified image: a scan's kept rings projected with a
z-buffer (motion-compensated where the drive's OXTS allows), for one frame of a drive or an uploaded
scan. The job that writes it for every frame of a drive: :mod:`geoservice.depth.sparsify_job`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from geoservice.depth.completion import METHODS
from geoservice.depth.lidar import motion_compensate, select_rings, sweep_motion
from geoservice.errors import DataError
from geoservice.geometry.projection import sparse_depth
from geoservice.kitti.drive import Drive
from geoservice.types import Calibration, Scan, SparseDepth


@dataclass(frozen=True)
class SparsifyParams:
    """Which beams to keep (``beams`` by the official choice, or explicit ``rings``), whether to
    undo the ego motion within the sweep (needs OXTS), and whether to write the sparse points
    (``completion`` None) or their classical completion (:data:`geoservice.depth.completion.METHODS`)."""

    beams: int | None = 4
    rings: tuple[int, ...] | None = None
    motion_compensation: bool = False
    completion: str | None = None

    def __post_init__(self) -> None:
        if self.completion is not None and self.completion not in METHODS:
            raise ValueError(f"unknown completion {self.completion!r}: one of {', '.join(METHODS)}")

    def describe(self) -> dict:
        d = asdict(self)
        d["rings"] = None if self.rings is None else list(self.rings)
        if self.completion is None:
            del d["completion"]   # the folders of sparse depth read as they always have
        return d


def scan_sparse_depth(scan: Scan, calib: Calibration, size: tuple[int, int], beams: int | None = None,
                      rings: Sequence[int] | None = None, motion: np.ndarray | None = None
                      ) -> tuple[SparseDepth, dict]:
    """The kept beams of one scan projected into an image of ``size`` = (W, H), and their counts.

    beams / rings: as :func:`geoservice.depth.lidar.select_rings` (neither: every point); motion: (4, 4)
    T_0_1 of :func:`geoservice.depth.lidar.motion_compensate` to undo the ego motion within the sweep
    (None: points as measured). Counts: rings, points, points_kept, points_in_image, pixels,
    beams_in_image, dropped_nonfinite.
    """
    keep = select_rings(scan, beams, rings)
    pts = scan.points[keep]
    xyz = pts[:, :3] if motion is None else motion_compensate(pts, motion)
    sd = sparse_depth(xyz, calib.T_cam_velo, calib.K, size)
    sd = replace(sd, rings=scan.rings[keep][sd.index])
    counts = {
        "rings": int(scan.num_rings),
        "points": len(scan.points),
        "points_kept": int(keep.sum()),
        "points_in_image": int(sd.in_image),
        "pixels": len(sd.index),
        "beams_in_image": len(np.unique(sd.rings)),
        "dropped_nonfinite": int(scan.dropped_nonfinite),
    }
    return sd, counts


def frame_sparse_depth(drive: Drive, frame: int, params: SparsifyParams,
                       imu_poses: dict[int, np.ndarray] | None = None) -> tuple[SparseDepth, dict]:
    """Sparse depth of one frame and its summary entry (frame and the counts of
    :func:`scan_sparse_depth`). DataError on a broken scan or calibration."""
    calib = drive.calibration
    if calib.image_size is None:
        raise DataError(drive.path, "image size unknown: no S_rect_02 in the calibration and no image")
    scan = drive.scan(frame)
    motion = None
    if params.motion_compensation:
        if imu_poses is None or calib.T_velo_imu is None:
            raise DataError(drive.path, "motion compensation needs OXTS records and calib_imu_to_velo.txt")
        try:
            motion = sweep_motion(imu_poses, frame, calib.T_velo_imu)
        except KeyError:
            raise DataError(drive.path, f"no OXTS record for frame {frame} or its neighbours") from None
    sd, counts = scan_sparse_depth(scan, calib, calib.image_size, params.beams, params.rings, motion)
    return sd, {"frame": int(frame), **counts}
