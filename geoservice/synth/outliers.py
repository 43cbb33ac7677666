"""Injected pose outliers: the failure the length rule cannot see, for tests and benchmarks.

A wrong PnP pose on a real drive (a repeated texture, a moving car, a handful of inliers) often has
about the right translation length and the wrong direction. :func:`direction_outliers` replaces some
poses of a list by such poses: the same rotation, the translation turned by a random angle about a
random axis perpendicular to it, and a low inlier count with the covariance that many inliers give.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from geoservice.geometry.se3 import so3_exp
from geoservice.types import PoseStatus, RelativePose


def turned(t: np.ndarray, angle_rad: float, rng: np.random.Generator) -> np.ndarray:
    """(3,) ``t`` turned by ``angle_rad`` about a random axis perpendicular to it (same length)."""
    t = np.asarray(t, dtype=np.float64)
    u = t / np.linalg.norm(t)
    axis = np.cross(u, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    return so3_exp(axis * angle_rad) @ t


def direction_outliers(poses: list[RelativePose], fraction: float, seed: int,
                       angles_deg: tuple[float, float] = (30.0, 180.0), inliers: tuple[int, int] = (12, 25)
                       ) -> tuple[list[RelativePose], set[tuple[int, int]]]:
    """``poses`` with ``round(fraction * n)`` of the n successful ones (at random, for ``seed``)
    replaced by a pose of the same length and rotation whose translation is turned by an angle drawn
    in ``angles_deg``, with an inlier count drawn in ``inliers`` (the covariance scaled by the loss of
    inliers). Returns the new list and the (target, source) pairs replaced."""
    rng = np.random.default_rng(seed)
    ok = [i for i, p in enumerate(poses) if p.status == PoseStatus.OK and p.T is not None]
    chosen = rng.choice(ok, size=round(fraction * len(ok)), replace=False) if ok else []
    out = list(poses)
    for i in sorted(int(c) for c in chosen):
        p = out[i]
        T = p.T.copy()
        T[:3, 3] = turned(T[:3, 3], np.radians(rng.uniform(*angles_deg)), rng)
        k = int(rng.integers(inliers[0], inliers[1] + 1))
        cov = None if p.covariance is None else p.covariance * max(1.0, p.inliers / k)
        out[i] = replace(p, T=T, inliers=k, inlier_ratio=k / max(p.correspondences, k), covariance=cov)
    return out, {(out[i].target, out[i].source) for i in (int(c) for c in chosen)}
