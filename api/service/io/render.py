"""Depth maps -> answer bodies: KITTI depth PNG, .npy, statistics, colourised preview."""

from __future__ import annotations

import io

import cv2
import numpy as np

from geoservice.depth.preview import colourise_depth
from geoservice.kitti.depth_png import encode_depth_png

NPY_MEDIA_TYPE = "application/x-npy"


def depth_png(depth: np.ndarray) -> bytes:
    """KITTI depth PNG: uint16, metres x 256 (0 = none, at most 255.996 m), uncompressed: a server
    answers on a fast link, where encoding time counts more than bytes (docs/benchmarks.md)."""
    return encode_depth_png(depth, fast=True)


def npy(depth: np.ndarray) -> bytes:
    """The float32 metres as a NumPy ``.npy`` file (``np.load(io.BytesIO(body))``)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(depth, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


def preview_png(depth: np.ndarray, max_depth: float | None = None) -> bytes:
    """A colour PNG of the depth map, as ``lidartouch predict --preview`` writes it
    (:func:`geoservice.depth.preview.colourise_depth`); black = no depth."""
    ok, buf = cv2.imencode(".png", colourise_depth(depth, max_depth)[..., ::-1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _f(v) -> float | None:
    return None if v is None or not np.isfinite(v) else round(float(v), 6)


def depth_stats(depth: np.ndarray, lidar: np.ndarray | None) -> dict:
    """Statistics of a depth map in metres, and its agreement with the LiDAR pixels when given."""
    valid = np.isfinite(depth) & (depth > 0)
    vals = depth[valid]
    out = {"width": int(depth.shape[1]), "height": int(depth.shape[0]), "valid_pixels": int(valid.sum())}
    if vals.size:
        p5, med, p95 = np.percentile(vals, [5, 50, 95])
        out |= {"min_m": _f(vals.min()), "max_m": _f(vals.max()), "mean_m": _f(vals.mean()), "median_m": _f(med),
                "p5_m": _f(p5), "p95_m": _f(p95)}
    else:
        out |= dict.fromkeys(("min_m", "max_m", "mean_m", "median_m", "p5_m", "p95_m"))
    at = (lidar > 0) & valid if lidar is not None else np.zeros(depth.shape, bool)
    out["lidar_pixels"] = int((lidar > 0).sum()) if lidar is not None else 0
    if at.any():
        rel = np.abs(depth[at] - lidar[at]) / lidar[at]
        out |= {"lidar_abs_rel": _f(rel.mean()), "lidar_within_10pct": _f((rel <= 0.1).mean())}
    else:
        out |= {"lidar_abs_rel": None, "lidar_within_10pct": None}
    return out
