"""Descriptor matching and 3D-2D correspondences from the target's sparse LiDAR depth."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoservice.geometry.projection import backproject
from geoservice.poses.features import Features


@dataclass(frozen=True)
class MatchParams:
    """ratio: Lowe's ratio; mutual: keep a match only if it is also the best the other way;
    window: radius in px of the square searched around a keypoint for the nearest LiDAR return
    (3: a 7x7 square; the official code dilates the returns by 4x4, about a radius of 2);
    max_depth_spread: refuse a keypoint whose window holds returns
    differing by more than this fraction of their depth (a depth edge), 0 = keep all."""

    ratio: float = 0.8
    mutual: bool = True
    window: int = 3
    max_depth_spread: float = 0.05


def lidar_depth_at(uv: np.ndarray, depth: np.ndarray, window: int = MatchParams.window,
                   max_spread: float = 0.0) -> np.ndarray:
    """(N,) depth (metres) of the LiDAR return nearest to each (N, 2) sub-pixel position within a
    (2 window + 1)^2 pixel square; 0 where there is none (or the square spans a depth edge)."""
    h, w = depth.shape
    out = np.zeros(len(uv), np.float32)
    if len(uv) == 0:
        return out
    col_all = np.clip(np.floor(uv[:, 0] + 0.5).astype(np.int64), 0, w - 1)
    row_all = np.clip(np.floor(uv[:, 1] + 0.5).astype(np.int64), 0, h - 1)
    # Only keypoints with a return somewhere in their window go through the window search.
    near = cv2.dilate((depth > 0).astype(np.uint8), np.ones((2 * window + 1, 2 * window + 1), np.uint8))
    cand = np.nonzero(near[row_all, col_all])[0]
    if len(cand) == 0:
        return out
    uv = uv[cand]
    col, row = col_all[cand], row_all[cand]
    offs = np.arange(-window, window + 1)
    dy, dx = np.meshgrid(offs, offs, indexing="ij")
    dy, dx = dy.ravel(), dx.ravel()
    rr = row[:, None] + dy[None, :]
    cc = col[:, None] + dx[None, :]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    vals = np.where(inside, depth[np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)], 0.0)
    dist2 = (cc - uv[:, 0:1]) ** 2 + (rr - uv[:, 1:2]) ** 2
    dist2 = np.where(vals > 0, dist2, np.inf)
    best = np.argmin(dist2, axis=1)
    z = vals[np.arange(len(uv)), best].astype(np.float32)
    z[~np.isfinite(dist2[np.arange(len(uv)), best])] = 0.0
    if max_spread > 0:
        hi = np.where(vals > 0, vals, -np.inf).max(axis=1)
        lo = np.where(vals > 0, vals, np.inf).min(axis=1)
        with np.errstate(invalid="ignore"):
            edge = (hi - lo) > max_spread * lo
        z[edge] = 0.0
    out[cand] = z
    return out


def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8,
                      mutual: bool = False) -> np.ndarray:
    """(K, 2) int64 index pairs (i in a, j in b): brute-force L2 nearest neighbours that pass Lowe's
    ratio test (and, with ``mutual``, are also the nearest of a for their b).

    One BLAS product gives every squared distance, so the two nearest neighbours and the reverse
    check come from the same matrix.
    """
    if len(desc_a) == 0 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    a = np.asarray(desc_a, dtype=np.float32)
    b = np.asarray(desc_b, dtype=np.float32)
    # In place: fresh (len(a), len(b)) temporaries cost more than the product (page faults).
    d2 = a @ (-2.0 * b).T
    d2 += np.einsum("ij,ij->i", a, a)[:, None]
    d2 += np.einsum("ij,ij->i", b, b)[None, :]
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(a))
    best = np.argmin(d2, axis=1)
    d1 = d2[rows, best].copy()
    if mutual:
        reverse_ok = np.argmin(d2[:, best], axis=0) == rows
    d2[rows, best] = np.inf
    d2nd = d2.min(axis=1)
    keep = np.sqrt(d1) < ratio * np.sqrt(d2nd)
    if mutual:
        keep &= reverse_ok
    return np.stack([rows[keep], best[keep]], axis=1).astype(np.int64)


@dataclass(frozen=True)
class TargetPoints:
    """Target keypoints that have a LiDAR return: the only ones that can become 3D-2D pairs.

    features: the keypoint subset; points: (M, 3) float64 target-camera coordinates, metres.
    """

    features: Features
    points: np.ndarray


def target_points(features: Features, depth: np.ndarray, K: np.ndarray, params: MatchParams) -> TargetPoints:
    """Keep the keypoints with a LiDAR return in their window and back-project them with K."""
    z = lidar_depth_at(features.uv, depth, params.window, params.max_depth_spread)
    keep = np.nonzero(z > 0)[0]
    sub = features.subset(keep)
    return TargetPoints(sub, backproject(K, sub.uv.astype(np.float64), z[keep]))


def correspondences(target: TargetPoints, source: Features, params: MatchParams) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) target-camera points and (K, 2) source pixels of the matched keypoints."""
    pairs = match_descriptors(target.features.desc, source.desc, params.ratio, params.mutual)
    return target.points[pairs[:, 0]], source.uv[pairs[:, 1]].astype(np.float64)
