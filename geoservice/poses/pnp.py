"""RANSAC Perspective-n-Point: the metric relative pose from 3D-2D correspondences."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoservice.geometry.projection import project
from geoservice.geometry.se3 import make_T, transform_points
from geoservice.types import PoseStatus, RelativePose

SOLVERS = {"epnp": cv2.SOLVEPNP_EPNP, "p3p": cv2.SOLVEPNP_P3P, "ap3p": cv2.SOLVEPNP_AP3P,
           "sqpnp": cv2.SOLVEPNP_SQPNP, "iterative": cv2.SOLVEPNP_ITERATIVE}


@dataclass(frozen=True)
class PnPParams:
    """iterations / reprojection_error (px): RANSAC, 100 and 2 px as in the paper; solver: the minimal
    solver inside RANSAC; min_points: fewer correspondences fail as too_few_points; min_inliers:
    fewer inliers fail as ransac_failed; refine: Levenberg-Marquardt on the inliers."""

    iterations: int = 100
    reprojection_error: float = 2.0
    confidence: float = 0.99
    solver: str = "epnp"
    min_points: int = 6
    min_inliers: int = 6
    refine: bool = True


def reprojection_residuals(T: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) pixel distances between (N, 2) ``img`` and the (N, 3) points ``obj`` (metres) mapped by T and
    projected with K (skew included); inf for points that land behind the camera."""
    uv, z = project(K, transform_points(T, obj))
    with np.errstate(invalid="ignore"):
        r = np.hypot(uv[:, 0] - img[:, 0], uv[:, 1] - img[:, 1])
    return np.where(z > 0, r, np.inf)


def pnp_covariance(T: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """(6, 6) covariance of a PnP pose from its inlier reprojection residuals, sigma^2 (J^T J)^-1.

    Expressed in the GTSAM Pose3 tangent (rotation, translation; right perturbation T exp(xi)), so
    it can weight a pose-graph factor. OpenCV perturbs (rvec, tvec) on the left; for the small
    rotations between video frames exp(rvec + d) ~ exp(d) exp(rvec), and the right-perturbation
    tangent is (R^T d_rot, R^T d_t). None when the points do not constrain all six directions.
    """
    n = len(obj)
    if n < 4:
        return None
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    proj, jac = cv2.projectPoints(obj, rvec, T[:3, 3].reshape(3, 1), K, None)
    r = proj.reshape(-1, 2) - img
    dof = max(2 * n - 6, 1)
    sigma2 = float((r ** 2).sum() / dof)
    J = jac[:, :6]
    try:
        cov_cv = np.linalg.inv(J.T @ J) * max(sigma2, 1e-6)
    except np.linalg.LinAlgError:
        return None
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = T[:3, :3].T
    cov = A @ cov_cv @ A.T
    return 0.5 * (cov + cov.T) if np.all(np.isfinite(cov)) else None


def solve_pnp(obj: np.ndarray, img: np.ndarray, K: np.ndarray, params: PnPParams = PnPParams(),
              target: int = -1, source: int = -1) -> RelativePose:
    """Pose of the target camera in the source camera from (N, 3) target-camera points (metres) and
    their (N, 2) source pixels: T maps target-camera points into the source camera frame."""
    n = len(obj)
    if n < max(params.min_points, 4):
        return RelativePose(target, source, None, PoseStatus.TOO_FEW_POINTS, correspondences=n,
                            reason=f"{n} correspondences (need {max(params.min_points, 4)})")
    obj32 = np.ascontiguousarray(obj, dtype=np.float64)
    img32 = np.ascontiguousarray(img, dtype=np.float64)
    flags = SOLVERS[params.solver]
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj32, img32, K, None, iterationsCount=params.iterations,
                                                 reprojectionError=params.reprojection_error,
                                                 confidence=params.confidence, flags=flags)
    except cv2.error as exc:
        return RelativePose(target, source, None, PoseStatus.RANSAC_FAILED, correspondences=n,
                            reason=f"OpenCV: {exc.err}")
    if not ok or inl is None or len(inl) < params.min_inliers or not np.all(np.isfinite(tvec)):
        k = 0 if inl is None else len(inl)
        return RelativePose(target, source, None, PoseStatus.RANSAC_FAILED, correspondences=n,
                            inliers=k, reason=f"RANSAC found {k} inliers (need {params.min_inliers})")
    inl = inl.ravel()
    if params.refine:
        rvec, tvec = cv2.solvePnPRefineLM(obj32[inl], img32[inl], K, None, rvec, tvec)
        # inliers of the refined pose, and one more refinement on them
        T = make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())
        inl2 = np.nonzero(reprojection_residuals(T, obj32, img32, K) < params.reprojection_error)[0]
        if len(inl2) >= params.min_inliers:
            inl = inl2
            rvec, tvec = cv2.solvePnPRefineLM(obj32[inl], img32[inl], K, None, rvec, tvec)
    T = make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())
    res = reprojection_residuals(T, obj32[inl], img32[inl], K)
    rmse = float(np.sqrt(np.mean(res ** 2)))
    if not np.isfinite(rmse):
        return RelativePose(target, source, None, PoseStatus.RANSAC_FAILED, correspondences=n,
                            reason="refined pose puts inliers behind the camera")
    return RelativePose(target, source, T, PoseStatus.OK, method="pnp", inliers=len(inl),
                        inlier_ratio=float(len(inl) / n), rmse_px=rmse, correspondences=n,
                        covariance=pnp_covariance(T, obj32[inl], img32[inl], K))
