"""The dominant plane of a point set (RANSAC, then a least-squares refit on its inliers): the road
under a car, from the returns of its own LiDAR scan."""

from __future__ import annotations

import numpy as np


def fit_plane(X: np.ndarray, tolerance: float, iterations: int = 200, seed: int = 0
              ) -> tuple[np.ndarray, float] | None:
    """(unit normal (3,), offset) of the plane n . x = offset that most of the (N, 3) points (metres)
    lie within ``tolerance`` metres of, or None for fewer than 3 points. Deterministic for a seed."""
    X = np.asarray(X, dtype=np.float64)
    if len(X) < 3:
        return None
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = X[rng.choice(len(X), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        count = int((np.abs(X @ n - n @ a) <= tolerance).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        return None
    inliers = X[np.abs(X @ best[0] - best[1]) <= tolerance]
    centre = inliers.mean(axis=0)
    # The refit: the normal is the direction of least spread of the inliers.
    n = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
    return n, float(n @ centre)
