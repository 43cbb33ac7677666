"""Classical completion of sparse LiDAR depth: dense depth from the projected beams alone, with no
learning; the free baseline every learned model is judged beside (docs/training.md).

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

from geoservice.geometry.projection import zbuffer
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


def ring_profiles(uv: np.ndarray, z: np.ndarray, rings: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Each ring along the image: (R, W) float64 image row and inverse depth (1/m) of every ring in
    every column, interpolated between its points and held at its ends, top ring first in every
    column. uv: (M, 2) sub-pixel image coordinates; z: (M,) metres (> 0, finite); rings: (M,) ring ids."""
    cols = np.arange(width, dtype=np.float64)
    rows_of, inv_of = [], []
    for ring in np.unique(rings):
        sel = rings == ring
        order = np.argsort(uv[sel, 0], kind="stable")
        u, v, inv = uv[sel, 0][order], uv[sel, 1][order], 1.0 / z[sel][order]
        rows_of.append(np.interp(cols, u, v))
        inv_of.append(np.interp(cols, u, inv))
    rows, invs = np.stack(rows_of), np.stack(inv_of)
    order = np.argsort(rows, axis=0, kind="stable")
    return np.take_along_axis(rows, order, 0), np.take_along_axis(invs, order, 0)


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
    rows, invs = ring_profiles(uv, z, rings, w)               # (R, W), top ring first in every column
    y = np.arange(h, dtype=np.float64)
    inv = column_interp(y, rows, invs)
    if ground and len(rows) > 1:
        dv = rows[-1] - rows[-2]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = np.where(dv > 1e-6, (invs[-1] - invs[-2]) / dv, 0.0)            # (W,)
        below = (slope > 0) & (y[:, None] > rows[-1])
        inv = np.where(below, invs[-1] + slope * (y[:, None] - rows[-1]), inv)
    out[:] = 1.0 / inv
    return out


def column_interp(y: np.ndarray, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``np.interp(y, rows[:, c], values[:, c])`` for every column c at once, to the bit (the same
    segment, the same arithmetic): (H,) increasing positions, (R, W) increasing knots per column and
    their values -> (H, W) float64. Each segment between two knots is computed on the band of
    positions it spans in some column only (a few rings span a band of the image)."""
    out = np.empty((len(y), rows.shape[1]), dtype=np.float64)
    out[:] = values[0]                                                    # above the first knot
    with np.errstate(divide="ignore", invalid="ignore"):  # a segment of zero length is never selected
        for r in range(len(rows) - 1):
            x0, x1, v0, v1 = rows[r], rows[r + 1], values[r], values[r + 1]
            band = slice(*np.searchsorted(y, [x0.min(), x1.max()], side="left"))
            Y = y[band, None]
            slope = (v1 - v0) / (x1 - x0)
            # np.interp's arithmetic: the knot's value on the knot, slope * (y - x0) + v0 after it.
            inside = np.where(x0 == Y, v0, slope * (Y - x0) + v0)
            out[band] = np.where((x0 <= Y) & (x1 > Y), inside, out[band])
    last = slice(np.searchsorted(y, rows[-1].min(), side="left"), len(y))
    out[last] = np.where(y[last, None] >= rows[-1], values[-1], out[last])
    return out


def complete(sd: SparseDepth, method: Method) -> np.ndarray:
    """The completion ``method`` of the sparse depth ``sd``: (H, W) float32 metres. ``rings`` and
    ``ground`` need the ring id of each point (``sd.rings``, set by
    :func:`geoservice.depth.sparsify.scan_sparse_depth`)."""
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
