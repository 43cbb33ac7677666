"""Uploaded bytes -> geometry inputs (images, scans, calibration, sparse depth), with 422 reasons.

Every function raises :class:`~geoservice.errors.DataError` naming the form field when the bytes
cannot be used; the service answers it with 422 and the message. Images are decoded exactly as a
pose build reads them from disk (:func:`geoservice.fileio.decode_image`), so a pose computed from
uploaded files equals the one the build computes from the same files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.depth.sparsify import scan_sparse_depth
from geoservice.errors import DataError
from geoservice.fileio import PNG_SIGNATURE, decode_image, image_header_size
from geoservice.kitti.calibration import parse_kv, parse_odometry_calibration, parse_raw_calibration
from geoservice.kitti.depth_png import decode_depth_png
from geoservice.kitti.scan import parse_scan
from geoservice.types import Calibration, Scan, SparseDepth


def check_pixels(size: tuple[int, int], field: str, max_pixels: int) -> None:
    """DataError for an empty image size or one over the server's pixel limit."""
    w, h = size
    if w < 1 or h < 1:
        raise DataError(field, f"empty image size {w}x{h}")
    if w * h > max_pixels:
        raise DataError(field, f"image size {w}x{h} = {w * h} pixels is more than this server's limit of "
                               f"{max_pixels} (LIDARTOUCH_MAX_IMAGE_PIXELS)")


def _check_pixels(data: bytes, field: str, max_pixels: int) -> tuple[int, int]:
    size = image_header_size(data, field)
    check_pixels(size, field, max_pixels)
    return size


def image(data: bytes, field: str, max_pixels: int, grey: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB, or (H, W) grey, from PNG/JPEG bytes."""
    _check_pixels(data, field, max_pixels)
    return decode_image(data, field, grey=grey)


def depth_png(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """(H, W) float32 metres from a KITTI depth PNG (uint16, metres x 256)."""
    if not data.startswith(PNG_SIGNATURE):
        raise DataError(field, "not a PNG (a KITTI depth map is a 16-bit PNG)")
    _check_pixels(data, field, max_pixels)
    return decode_depth_png(data, field)


def scan(data: bytes, field: str = "scan") -> Scan:
    return parse_scan(data, field)


def _text(data: bytes, field: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(field, "not a text file (a KITTI calibration file is UTF-8 text)") from None


def calibration(calib: bytes, calib_velo: bytes | None) -> Calibration:
    """A KITTI raw pair (``calib`` = calib_cam_to_cam.txt, ``calib_velo`` = calib_velo_to_cam.txt) or
    a KITTI odometry ``calib.txt`` (``calib`` alone)."""
    text = _text(calib, "calib")
    if calib_velo is not None:
        return parse_raw_calibration(text, _text(calib_velo, "calib_velo"), None, ("calib", "calib_velo", "-"))
    if "P_rect_02" in parse_kv(text, "calib"):
        raise DataError("calib", "is a KITTI raw calib_cam_to_cam.txt: send calib_velo_to_cam.txt too, "
                                 "as the field calib_velo")
    return parse_odometry_calibration(text, "calib")


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


@dataclass(frozen=True)
class LidarDepth:
    """The N-beam sparse depth of an uploaded scan and its counts (as ``lidartouch sparsify`` reports)."""

    depth: SparseDepth
    counts: dict


def lidar_depth(s: Scan, calib: Calibration, beams: int | None, size: tuple[int, int]) -> LidarDepth:
    """Keep ``beams`` beams of the scan (None: all) and project them into an image of ``size`` = (W, H),
    as a frame of a drive is (:func:`geoservice.depth.sparsify.scan_sparse_depth`)."""
    return LidarDepth(*scan_sparse_depth(s, calib, size, beams))


@dataclass(frozen=True)
class GeometryUploads:
    """The LiDAR and calibration fields of a request, as bytes (None = not sent)."""

    scan: bytes | None = None
    calib: bytes | None = None
    calib_velo: bytes | None = None
    sparse_depth: bytes | None = None
    intrinsics: tuple[float, float, float, float] | None = None

    @property
    def has_lidar(self) -> bool:
        return self.scan is not None or self.sparse_depth is not None


@dataclass(frozen=True)
class LidarInput:
    """What a request's LiDAR fields give for an image: its sparse depth (a projected scan keeps its
    returns' sub-pixel positions; an uploaded KITTI depth PNG is a map), K, and the scan's counts."""

    sparse: SparseDepth | np.ndarray | None
    K: np.ndarray | None
    counts: dict | None

    @property
    def depth_map(self) -> np.ndarray | None:
        """(H, W) float32 metres at the image's size, 0 = no return."""
        return self.sparse.depth if isinstance(self.sparse, SparseDepth) else self.sparse


def field_problem(scan: bool, calib: bool, calib_velo: bool, sparse: bool, intrinsics: int) -> str | None:
    """Why a combination of sent fields cannot work (None: it can); ``intrinsics`` = how many of
    fx, fy, cx, cy were sent."""
    if scan and sparse:
        return "send scan or sparse_depth, not both"
    if scan and not calib:
        return "scan needs calib (and calib_velo for a KITTI raw calibration) to project it into the image"
    if calib_velo and not calib:
        return "calib_velo goes with calib (calib_cam_to_cam.txt)"
    if intrinsics not in (0, 4):
        return "send all four of fx, fy, cx, cy, or none"
    if intrinsics and calib:
        return "send calib or fx/fy/cx/cy, not both"
    if intrinsics and scan:
        return "a scan needs calib (the LiDAR-to-camera transform), not fx/fy/cx/cy"
    return None


def lidar_input(u: GeometryUploads, size: tuple[int, int], beams: int | None, max_pixels: int) -> LidarInput:
    """Sparse depth (metres, 0 = none) at ``size`` = (W, H) and K from the request's fields."""
    calib = None if u.calib is None else calibration(u.calib, u.calib_velo)
    if calib is not None:
        calib.check_image_size(size, "image")
    K = calib.K if calib is not None else (None if u.intrinsics is None else intrinsics(*u.intrinsics))
    if u.scan is not None:
        ld = lidar_depth(scan(u.scan), calib, beams, size)
        return LidarInput(ld.depth, K, ld.counts)
    if u.sparse_depth is not None:
        sd = depth_png(u.sparse_depth, "sparse_depth", max_pixels)
        if sd.shape != (size[1], size[0]):
            raise DataError("sparse_depth", f"is {sd.shape[1]}x{sd.shape[0]} but the image is {size[0]}x{size[1]}")
        return LidarInput(sd, K, None)
    return LidarInput(None, K, None)
