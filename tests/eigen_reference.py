"""The Eigen protocol written out plainly, apart from learn.evaluation, for tests to compare with:
the 64-beam ground truth of a raw frame and the metrics of one frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

GARG = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


def _read_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        try:
            out[key] = np.array([float(v) for v in values.split()])
        except ValueError:
            continue
    return out


def velodyne_depth(date: Path, scan: Path, size: tuple[int, int]) -> np.ndarray:
    """The original Eigen ground truth: x = P_rect_02 R_rect_00 T_velo_cam X, the camera z of the
    nearest return per pixel (pixel = round of the projection); (H, W) metres, 0 = none."""
    cam = _read_calib(date / "calib_cam_to_cam.txt")
    velo = _read_calib(date / "calib_velo_to_cam.txt")
    P = cam["P_rect_02"].reshape(3, 4)
    R = np.eye(4)
    R[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
    pts = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    x = (P @ R @ T @ np.c_[pts, np.ones(len(pts))].T).T
    z = x[:, 2]
    w, h = size
    front = z > 0
    u = np.floor(x[front, 0] / z[front] + 0.5).astype(int)
    v = np.floor(x[front, 1] / z[front] + 0.5).astype(int)
    z = z[front]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.full((h, w), np.inf)
    np.minimum.at(depth, (v[inside], u[inside]), z[inside])
    depth[np.isinf(depth)] = 0
    return depth


def frame_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """AbsRel, SqRel, RMSE, RMSE log and delta < 1.25 of one (H, W) prediction against its ground
    truth, metres: Garg crop, 1e-3 < gt < 80, prediction clamped to [1e-3, 80], no rescaling."""
    h, w = pred.shape
    crop = np.zeros((h, w), bool)
    crop[int(GARG[0] * h):int(GARG[1] * h), int(GARG[2] * w):int(GARG[3] * w)] = True
    m = crop & (gt > 1e-3) & (gt < 80)
    g, p = gt[m].astype(np.float64), np.clip(pred[m].astype(np.float64), 1e-3, 80)
    return {"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
            "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            "a1": np.mean(np.maximum(g / p, p / g) < 1.25)}


def mean_metrics(per_frame: list[dict[str, float]]) -> dict[str, float]:
    """The metrics averaged over frames (each frame weighs the same, as the Eigen protocol has it)."""
    return {k: float(np.mean([m[k] for m in per_frame])) for k in per_frame[0]}
