"""Pinhole projection with a z-buffer, back-projection and depth-map dilation.

Pixel convention (OpenCV): the centre of pixel (col, row) is at image coordinates (col, row); a point
at (u, v) falls in pixel (floor(u + 0.5), floor(v + 0.5)).
"""

from __future__ import annotations

import cv2
import numpy as np

from geoservice.se3 import transform_points
from geoservice.types import SparseDepth


def project(K: np.ndarray, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points (metres) with (3, 3) K.

    Returns uv (N, 2) float64 image coordinates in px and z (N,) depth in metres (camera z, same
    dtype as X_cam). Points with z <= 0 get non-finite or meaningless uv: filter on z first.
    """
    X = np.asarray(X_cam)
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = X[:, 0].astype(np.float64) / z
        y = X[:, 1].astype(np.float64) / z
    uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
    return uv, z


def backproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 3) float64 camera-frame points from (N, 2) pixel coordinates and (N,) depths (metres)."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * z, y * z, z], axis=1)


def pixel_indices(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(col, row) int64 pixel of each (N, 2) image coordinate."""
    return np.floor(uv[:, 0] + 0.5).astype(np.int64), np.floor(uv[:, 1] + 0.5).astype(np.int64)


def sparse_depth_from_camera_points(X_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> SparseDepth:
    """Z-buffered depth map of (N, 3) camera-frame points in an image of ``size`` = (width, height).

    Points behind the camera (z <= 0) or outside the image are dropped; where several points fall in
    one pixel the nearest is kept.
    """
    w, h = size
    uv, z = project(K, X_cam)
    front = z > 0
    cols, rows = pixel_indices(np.where(front[:, None], uv, -1.0))
    inside = front & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    idx = np.nonzero(inside)[0]
    lin = rows[idx] * w + cols[idx]
    # Sort by pixel, then depth: the first point of each pixel run is the nearest.
    order = np.lexsort((z[idx], lin))
    lin_sorted = lin[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = lin_sorted[1:] != lin_sorted[:-1]
    keep = idx[order[first]]
    depth = np.zeros((h, w), dtype=np.float32)
    depth.flat[lin_sorted[first]] = z[keep]
    return SparseDepth(depth=depth, uv=uv[keep], z=z[keep].astype(np.float32), index=keep,
                       in_image=len(idx))


def sparse_depth(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                 size: tuple[int, int]) -> SparseDepth:
    """Project (N, 3) velodyne points (metres) into the rectified image: see
    :func:`sparse_depth_from_camera_points`. ``index`` refers to ``points_velo``."""
    # float64: float32 arithmetic moves points by ~1e-4 px, enough to flip pixel assignments.
    X = np.asarray(points_velo, dtype=np.float64)
    return sparse_depth_from_camera_points(transform_points(T_cam_velo, X), K, size)


def dilate_depth(depth: np.ndarray, kernel: int = 10, iterations: int = 2) -> np.ndarray:
    """Spread each valid depth (> 0) over a ``kernel`` x ``kernel`` square, ``iterations`` times.

    Where spread values meet, the NEAREST depth wins (dilation of inverse depth), so foreground
    objects are not eaten by the background behind them. (H, W) float32 metres, 0 = none.
    """
    if kernel <= 1 or iterations <= 0:
        return depth.copy()
    inv = np.zeros_like(depth, dtype=np.float32)
    valid = depth > 0
    inv[valid] = 1.0 / depth[valid]
    inv = cv2.dilate(inv, np.ones((kernel, kernel), np.uint8), iterations=iterations)
    out = np.zeros_like(inv)
    nz = inv > 0
    out[nz] = 1.0 / inv[nz]
    return out
