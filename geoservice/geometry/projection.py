"""Pinhole projection with a z-buffer, back-projection, and the geometry of resizing an image.

Pixel convention (OpenCV): the centre of pixel (col, row) is at image coordinates (col, row); a point
at (u, v) falls in pixel (floor(u + 0.5), floor(v + 0.5)). Resizing an image from width w to w'
(``cv2.resize``) maps a coordinate u to (u + 0.5) w' / w - 0.5, and likewise for v.
"""

from __future__ import annotations

import numpy as np

from geoservice.geometry.se3 import transform_points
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


def resize_pixels(uv: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """(N, 2) float64 coordinates in the image resized from ``size`` to ``new_size`` (both (width,
    height)) of (N, 2) coordinates in the original."""
    s = np.array([new_size[0] / size[0], new_size[1] / size[1]])
    return (np.asarray(uv, dtype=np.float64) + 0.5) * s - 0.5


def scale_intrinsics(K: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) intrinsics of the image resized from ``size`` to ``new_size`` (both (width, height)):
    fx' = sx fx, s' = sx s, cx' = (cx + 0.5) sx - 0.5, and likewise for y."""
    sx = new_size[0] / size[0]
    sy = new_size[1] / size[1]
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def zbuffer(uv: np.ndarray, z: np.ndarray, size: tuple[int, int]) -> SparseDepth:
    """Depth map of points at (N, 2) image coordinates with (N,) depths (metres) in an image of ``size``
    = (width, height): points with z <= 0 or outside the image are dropped; where several fall in one
    pixel the nearest is kept. ``index`` refers to the input points."""
    w, h = size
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


def sparse_depth_from_camera_points(X_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> SparseDepth:
    """Z-buffered depth map (:func:`zbuffer`) of (N, 3) camera-frame points projected with K into an
    image of ``size`` = (width, height)."""
    return zbuffer(*project(K, X_cam), size)


def sparse_depth(points_velo: np.ndarray, T_cam_velo: np.ndarray, K: np.ndarray,
                 size: tuple[int, int]) -> SparseDepth:
    """Project (N, 3) velodyne points (metres) into the rectified image: see
    :func:`sparse_depth_from_camera_points`. ``index`` refers to ``points_velo``."""
    # float64: float32 arithmetic moves points by ~1e-4 px, enough to flip pixel assignments.
    X = np.asarray(points_velo, dtype=np.float64)
    return sparse_depth_from_camera_points(transform_points(T_cam_velo, X), K, size)
