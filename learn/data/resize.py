"""Resizing to the training resolution: images, intrinsics and sparse depth, consistently.

Pixel-centre convention (OpenCV, cv2.resize): pixel centres at integers, so a coordinate u in an
image of width w maps to u' = (u + 0.5) * w' / w - 0.5.
"""

from __future__ import annotations

import cv2
import numpy as np

from geoservice.projection import backproject, sparse_depth_from_camera_points
from geoservice.types import SparseDepth


def scale_intrinsics(K: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) intrinsics for the image resized from ``size`` to ``new_size`` (both (width, height))."""
    sx = new_size[0] / size[0]
    sy = new_size[1] / size[1]
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def resize_image(image: np.ndarray, new_size: tuple[int, int]) -> np.ndarray:
    """(H', W', C) image at ``new_size`` = (width, height): area averaging when shrinking (no
    aliasing), bilinear otherwise."""
    h, w = image.shape[:2]
    if (w, h) == tuple(new_size):
        return image.copy()
    shrink = new_size[0] <= w and new_size[1] <= h
    return cv2.resize(image, tuple(new_size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_sparse_depth(sd: SparseDepth, K: np.ndarray, new_K: np.ndarray, new_size: tuple[int, int]) -> np.ndarray:
    """(H', W') float32 metres: the returns of ``sd`` placed at their coordinates in the resized image.

    Never interpolates: each return lands in the pixel of its scaled sub-pixel coordinate and keeps
    its depth; where several land in one pixel the nearest wins. ``K`` is the intrinsics ``sd`` was
    projected with, ``new_K`` those of the resized image (from :func:`scale_intrinsics`).
    """
    # Back-project and project again with the scaled K: the same map as u' = (u + 0.5) s - 0.5,
    # and it reuses the one z-buffer implementation.
    X = backproject(K, sd.uv, sd.z)
    return sparse_depth_from_camera_points(X, new_K, new_size).depth


def sparse_map_to_points(depth: np.ndarray) -> SparseDepth:
    """The returns of an (H, W) sparse depth map (metres, 0 = none) as a SparseDepth at pixel centres,
    for maps that come as images (a KITTI depth PNG) rather than from a scan."""
    rows, cols = np.nonzero(depth > 0)
    uv = np.column_stack([cols, rows]).astype(np.float64)
    z = depth[rows, cols].astype(np.float32)
    return SparseDepth(depth=np.asarray(depth, np.float32), uv=uv, z=z, index=np.arange(len(z)), in_image=len(z))
