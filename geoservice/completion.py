"""Classical completion of sparse LiDAR depth: dense depth from the projected beams alone, with no
learning; the free baseline every learned model is judged beside (issue 24).

- ``nearest``: every pixel takes the depth of the nearest LiDAR pixel (OpenCV's 5x5 distance mask: the
  chosen pixel is at most a few per cent farther than the Euclidean nearest).
- ``rings``: per image column, inverse depth linear in the row between consecutive rings (exact for a
  flat road, where 1/z is affine in the pixel), each ring first filled along its own row between its
  points, constant above the top ring and below the lowest.
- ``ground``: ``rings``, but below the lowest ring the line of inverse depth through the two lowest
  rings goes on (the ground plane, exact for a flat road) where it grows downwards; held elsewhere.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from geoservice.projection import zbuffer
from geoservice.types import SparseDepth

Method = Literal["ground", "rings", "nearest"]
METHODS: tuple[Method, ...] = ("ground", "rings", "nearest")   # best measured first


def nearest_fill(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres, 0 = none -> (H, W) float32: each empty pixel the depth of its nearest
    non-empty pixel. All zeros stay all zeros."""
    depth = np.asarray(depth, dtype=np.float32)
    seeds = depth > 0
    if not seeds.any():
        return np.zeros_like(depth)
    # distanceTransform measures to the nearest zero pixel: the seeds are the zeros of its input.
    _, labels = cv2.distanceTransformWithLabels((~seeds).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(labels.max()) + 1, dtype=np.float32)
    lut[labels[seeds]] = depth[seeds]
    return lut[labels]


def ring_interpolation(uv: np.ndarray, z: np.ndarray, rings: np.ndarray, size: tuple[int, int],
                       ground: bool = False) -> np.ndarray:
    """Dense depth from the points of a few rings.

    uv: (M, 2) float64 sub-pixel image coordinates (pixel centres at integers); z: (M,) metres, camera
    depth; rings: (M,) ring id of each point; size: (W, H); ground: below the lowest ring, extrapolate
    the inverse depth of the two lowest rings where it grows downwards (else hold the lowest). Returns
    (H, W) float32 metres, dense when there is any point (each ring held at its ends), all zeros when
    there is none.
    """
    w, h = size
    uv, z, rings = np.asarray(uv, dtype=np.float64), np.asarray(z, dtype=np.float64), np.asarray(rings)
    ok = np.isfinite(z) & (z > 0)
    uv, z, rings = uv[ok], z[ok], rings[ok]
    out = np.zeros((h, w), dtype=np.float32)
    if not len(z):
        return out
    cols = np.arange(w, dtype=np.float64)
    rows_of, inv_of = [], []
    for ring in np.unique(rings):
        sel = rings == ring
        order = np.argsort(uv[sel, 0], kind="stable")
        u, v, inv = uv[sel, 0][order], uv[sel, 1][order], 1.0 / z[sel][order]
        # Along its row, a ring's row and inverse depth interpolated between its points, held at its ends.
        rows_of.append(np.interp(cols, u, v))
        inv_of.append(np.interp(cols, u, inv))
    rows, invs = np.stack(rows_of), np.stack(inv_of)          # (R, W)
    order = np.argsort(rows, axis=0, kind="stable")           # top ring first in every column
    rows, invs = np.take_along_axis(rows, order, 0), np.take_along_axis(invs, order, 0)
    y = np.arange(h, dtype=np.float64)
    for c in range(w):
        inv = np.interp(y, rows[:, c], invs[:, c])
        if ground and len(rows) > 1:
            dv = rows[-1, c] - rows[-2, c]
            slope = (invs[-1, c] - invs[-2, c]) / dv if dv > 1e-6 else 0.0
            if slope > 0:
                below = y > rows[-1, c]
                inv[below] = invs[-1, c] + slope * (y[below] - rows[-1, c])
        out[:, c] = 1.0 / inv
    return out


def complete(sd: SparseDepth, method: Method) -> np.ndarray:
    """The completion ``method`` of the sparse depth ``sd``: (H, W) float32 metres. ``rings`` and
    ``ground`` need the ring id of each point (``sd.rings``, set by
    :func:`geoservice.sparsify.scan_sparse_depth`)."""
    if method == "nearest":
        return nearest_fill(sd.depth)
    h, w = sd.depth.shape
    return complete_points(sd.uv, sd.z, sd.rings, (w, h), method)


def complete_points(uv: np.ndarray, z: np.ndarray, rings: np.ndarray | None, size: tuple[int, int],
                    method: Method) -> np.ndarray:
    """The completion ``method`` of returns given as points: (M, 2) float64 sub-pixel coordinates in an
    image of ``size`` = (W, H), (M,) metres, (M,) ring ids (None: ``nearest`` only). Returns (H, W)
    float32 metres. What a training sample uses at the network's resolution, where the returns are
    points moved to the resized image."""
    if method not in METHODS:
        raise ValueError(f"unknown completion {method!r}: one of {', '.join(METHODS)}")
    if method == "nearest":
        return nearest_fill(zbuffer(np.asarray(uv, np.float64), np.asarray(z, np.float32), size).depth)
    if rings is None:
        raise ValueError("ring interpolation needs the ring of each point: sparse depth from a scan")
    return ring_interpolation(uv, z, rings, size, ground=method == "ground")
