"""Compare projected LiDAR points with a dense ground-truth depth map at their sub-pixel positions.

The ground truth holds the depth at pixel centres. On a planar surface inverse depth is an affine
function of the image coordinates, so bilinear interpolation of inverse depth between the four
pixel centres around a point gives the exact depth at the point's sub-pixel position. Points whose
4x4 neighbourhood is not affine in inverse depth sit on a depth edge, where no interpolation is
right; points farther than the ground truth on an affine neighbourhood are hidden from the camera by
a nearer surface (the LiDAR sits 0.27 m behind and above it and sees around edges).
"""

from __future__ import annotations

import numpy as np

from geoservice.types import SparseDepth


def compare_with_dense(sd: SparseDepth, gt: np.ndarray, tol_m: float = 0.01) -> dict:
    """Counts of the kept points of ``sd`` against (H, W) metres ``gt`` (0 = none).

    Returns: points (compared), within_tol, edge (depth discontinuity or missing ground truth
    around the point), occluded (farther than the ground truth on a smooth neighbourhood: seen by
    the LiDAR, hidden from the camera), nearer (closer than the ground truth by more than tol on a
    smooth neighbourhood: impossible for a right projection), errors (M,) metres and smooth (M,) bool.
    """
    h, w = gt.shape
    u, v = sd.uv[:, 0], sd.uv[:, 1]
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ok = (u0 >= 1) & (v0 >= 1) & (u0 + 2 < w) & (v0 + 2 < h)
    u0, v0 = u0[ok], v0[ok]
    fu, fv = (u - np.floor(u))[ok], (v - np.floor(v))[ok]
    z = sd.z[ok].astype(np.float64)
    with np.errstate(divide="ignore"):
        inv = np.where(gt > 0, 1.0 / gt.astype(np.float64), np.nan)
    patch = np.stack([inv[v0 + dy, u0 + dx] for dy in (-1, 0, 1, 2) for dx in (-1, 0, 1, 2)], axis=1)
    patch = patch.reshape(-1, 4, 4)
    p11, p12, p21, p22 = patch[:, 1, 1], patch[:, 1, 2], patch[:, 2, 1], patch[:, 2, 2]
    inv_at = (1 - fv) * ((1 - fu) * p11 + fu * p12) + fv * ((1 - fu) * p21 + fu * p22)
    # Second differences of an affine function vanish; allow tol_m of depth-equivalent residual.
    d2u = np.abs(patch[:, :, 2:] - 2 * patch[:, :, 1:-1] + patch[:, :, :-2]).max(axis=(1, 2))
    d2v = np.abs(patch[:, 2:, :] - 2 * patch[:, 1:-1, :] + patch[:, :-2, :]).max(axis=(1, 2))
    dxy = np.abs(patch[:, 1:, 1:] - patch[:, 1:, :-1] - patch[:, :-1, 1:] + patch[:, :-1, :-1]).max(axis=(1, 2))
    finite = np.isfinite(patch).all(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        smooth = finite & (np.maximum(np.maximum(d2u, d2v), dxy) < tol_m * inv_at ** 2)
        err = z - 1.0 / inv_at
    within = np.abs(err) <= tol_m
    return {
        "points": len(z),
        "within_tol": int(np.sum(within)),
        "edge": int(np.sum(~smooth & ~within)),
        "occluded": int(np.sum(smooth & ~within & (err > 0))),
        "nearer": int(np.sum(smooth & ~within & (err < 0))),
        "errors": err,
        "smooth": smooth,
    }
