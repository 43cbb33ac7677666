"""Rigid transforms as 4x4 homogeneous matrices: the one implementation of pose algebra.

Convention: ``T_a_b`` maps points expressed in frame b into frame a (``X_a = T_a_b @ X_b``), so
``T_a_c = T_a_b @ T_b_c``. Translations are metres, angles radians unless a name says degrees.
"""

from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) float64 from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack (..., 4, 4)), exact for rotations."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """T_b_a: maps points of frame a into frame b, from the two world poses."""
    return invert(T_w_b) @ T_w_a


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points; returns (N, 3) in the dtype of X."""
    T = np.asarray(T)
    R = T[:3, :3].astype(X.dtype, copy=False)
    t = T[:3, 3].astype(X.dtype, copy=False)
    return X @ R.T + t


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rpy_to_R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll), the KITTI OXTS convention."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def R_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_to_R` (pitch in (-pi/2, pi/2))."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) in radians of (3, 3) or (..., 3, 3) rotation matrices."""
    R = np.asarray(R)
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (3,) (Rodrigues' formula)."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    """True when R is a proper rotation within ``tol`` (orthonormal, determinant +1)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1.0) < tol)


def translation_error(T_est: np.ndarray, T_ref: np.ndarray) -> float:
    """|t_est - t_ref| in metres."""
    return float(np.linalg.norm(T_est[:3, 3] - T_ref[:3, 3]))


def rotation_error_deg(T_est: np.ndarray, T_ref: np.ndarray) -> float:
    """Angle of R_ref^T R_est in degrees."""
    return float(np.degrees(rotation_angle(T_ref[:3, :3].T @ T_est[:3, :3])))


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (x, y, z, w) of a rotation matrix, w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q
