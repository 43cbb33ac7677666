"""Resizing to the network resolution: images and sparse depth, consistently with the intrinsics.

The pixel-centre convention and the intrinsics of a resized image are those of
:mod:`geoservice.geometry.projection` (:func:`~geoservice.geometry.projection.resize_pixels`,
:func:`~geoservice.geometry.projection.scale_intrinsics`).
"""

from __future__ import annotations

import cv2
import numpy as np

from geoservice.depth.completion import METHODS, complete_points
from geoservice.depth.scattered import complete_scattered, complete_standing
from geoservice.geometry.projection import resize_pixels, zbuffer
from geoservice.types import SparseDepth


def resize_image(image: np.ndarray, new_size: tuple[int, int]) -> np.ndarray:
    """(H', W', C) image at ``new_size`` = (width, height): area averaging when shrinking (no
    aliasing), bilinear otherwise."""
    h, w = image.shape[:2]
    if (w, h) == tuple(new_size):
        return image.copy()
    shrink = new_size[0] <= w and new_size[1] <= h
    return cv2.resize(image, tuple(new_size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_sparse_depth(sd: SparseDepth, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """(H', W') float32 metres: the returns of ``sd`` (projected into an image of ``size``) placed at
    their coordinates in the image resized to ``new_size`` (both (width, height)).

    Never interpolates: each return lands in the pixel of its scaled sub-pixel coordinate and keeps
    its depth; where several land in one pixel the nearest wins.
    """
    return resize_returns(sd.uv, sd.z, size, new_size)


def resize_returns(uv: np.ndarray, z: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """As :func:`resize_sparse_depth`, from the returns alone: (M, 2) float64 sub-pixel coordinates in
    an image of ``size`` and (M,) metres."""
    return zbuffer(resize_pixels(uv, size, new_size), z, new_size).depth


# The priors a network can be given: the classical completions, and "standing": ``ground`` with the
# surfaces that stand on frame t's road (geoservice.depth.standing) in every frame, which the classical
# completion cannot choose alone (docs/geometry.md#standing) and a network may learn to correct.
PRIOR_METHODS: tuple[str, ...] = (*METHODS, "standing")


def prior_map(uv: np.ndarray, z: np.ndarray, rings: np.ndarray | None, size: tuple[int, int], new_size: tuple[int, int],
              method: str, source: np.ndarray | None = None, own: np.ndarray | None = None,
              K: np.ndarray | None = None) -> np.ndarray:
    """(H', W') float32 metres: the classical completion ``method`` (:mod:`geoservice.depth.completion`) of the
    returns of an image of ``size`` moved to ``new_size``, holding each return's own depth at the pixel
    the returns give the network (so the prior is exact where the LiDAR is, and the LiDAR loss there
    asks no correction of it). ``source`` and ``own``: (M,) the frame each return was measured at and
    whether it is frame t's own, for returns accumulated from other frames too, completed as scattered
    rings (:func:`geoservice.depth.scattered.complete_scattered`; ``rings`` then names a ring within its
    source frame). ``K``: (3, 3) intrinsics at ``new_size``, which the ``standing`` prior needs."""
    uv = resize_pixels(uv, size, new_size)
    if method == "standing":
        if K is None:
            raise ValueError("the standing prior stands surfaces on the road: it needs the camera intrinsics")
        dense = complete_standing(uv, z, rings, new_size, K, source, own)
    elif own is None or method == "nearest":
        dense = complete_points(uv, z, rings, new_size, method)
    else:
        dense = complete_scattered(uv, z, rings, source, own, new_size, ground=method == "ground")
    returns = zbuffer(uv, z, new_size).depth
    return np.where(returns > 0, returns, dense).astype(np.float32)


def sparse_map_to_points(depth: np.ndarray) -> SparseDepth:
    """The returns of an (H, W) sparse depth map (metres, 0 = none) as a SparseDepth at pixel centres,
    for maps that come as images (a KITTI depth PNG) rather than from a scan."""
    rows, cols = np.nonzero(depth > 0)
    uv = np.column_stack([cols, rows]).astype(np.float64)
    z = depth[rows, cols].astype(np.float32)
    return SparseDepth(depth=np.asarray(depth, np.float32), uv=uv, z=z, index=np.arange(len(z)), in_image=len(z))
