"""The photometric check of a moved return: does frame t's image show, where the point falls, what its
own frame's image showed where it was measured?

A static point that frame t sees looks alike in both images (a patch around it, up to the change of
viewpoint); a point on an object that has moved since, or one hidden in frame t behind nearer
geometry, falls on something else in frame t's image. The score is the zero-mean normalised
cross-correlation (ZNCC) of two square grey patches, which ignores the exposure differences
between frames; where both patches are flat (road, sky-lit walls) ZNCC says nothing, so the mean
absolute difference of the patches' grey levels decides there.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotoParams:
    """radius: half-size of the square patches, px (a (2r + 1)^2 patch); min_zncc: a textured pair
    with a lower ZNCC is a mismatch; flat_std: a patch whose grey levels vary less than this (of 255)
    is flat; max_flat_diff: a pair with a flat patch mismatches when their mean grey levels differ
    by more than this (of 255)."""

    radius: int = 3
    min_zncc: float = 0.5
    flat_std: float = 4.0
    max_flat_diff: float = 18.0


def grey_float(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey levels in [0, 255] of an (H, W, 3) RGB or (H, W) grey uint8 image."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image.astype(np.float32)


def patches(grey: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """(N, (2r + 1)^2) float32 bilinear samples of ``grey`` on the square of half-size ``radius`` px
    around each (N, 2) sub-pixel coordinate (replicated border)."""
    k = np.arange(-radius, radius + 1, dtype=np.float32)
    dx, dy = np.meshgrid(k, k)
    mx = (uv[:, 0:1].astype(np.float32) + dx.ravel()[None, :])
    my = (uv[:, 1:2].astype(np.float32) + dy.ravel()[None, :])
    if not len(uv):
        return np.zeros((0, k.size ** 2), dtype=np.float32)
    return cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def photo_scores(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ZNCC (N,) of the rows of two (N, P) patch arrays (0 where either is constant), the smaller of
    their two grey-level standard deviations (N,) and the difference of their means (N,)."""
    am, bm = a.mean(axis=1), b.mean(axis=1)
    a0, b0 = a - am[:, None], b - bm[:, None]
    sa, sb = np.sqrt((a0 ** 2).mean(axis=1)), np.sqrt((b0 ** 2).mean(axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        zncc = np.where((sa > 0) & (sb > 0), (a0 * b0).mean(axis=1) / (sa * sb), 0.0)
    return zncc, np.minimum(sa, sb), np.abs(am - bm)


def photo_consistent(grey_t: np.ndarray, uv_t: np.ndarray, grey_s: np.ndarray, uv_s: np.ndarray,
                     params: PhotoParams) -> np.ndarray:
    """(N,) bool: whether each point looks alike at ``uv_t`` in frame t's grey image and at ``uv_s`` in
    its own frame's (both (N, 2) px); a point outside its own image (non-finite ``uv_s``) cannot be
    checked and passes."""
    h, w = grey_s.shape
    ok = np.all(np.isfinite(uv_s), axis=1)
    ok &= (uv_s[:, 0] >= 0) & (uv_s[:, 0] <= w - 1) & (uv_s[:, 1] >= 0) & (uv_s[:, 1] <= h - 1)
    out = np.ones(len(uv_t), dtype=bool)
    if not ok.any():
        return out
    zncc, spread, diff = photo_scores(patches(grey_t, uv_t[ok], params.radius),
                                      patches(grey_s, uv_s[ok], params.radius))
    flat = spread < params.flat_std
    out[ok] = np.where(flat, diff <= params.max_flat_diff, zncc >= params.min_zncc)
    return out
