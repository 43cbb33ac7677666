"""Colour renderings of depth maps for people to look at (previews, TensorBoard images)."""

from __future__ import annotations

import cv2
import numpy as np


def _inverse(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.zeros(depth.shape, dtype=np.float32)
    inv[valid] = 1.0 / depth[valid]
    return inv, valid


def _colour(inv: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
    norm = np.clip((inv - lo) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    bgr[~valid] = 0
    return bgr[..., ::-1].copy()


def colourise_depth(depth: np.ndarray, max_depth: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB rendering of an (H, W) depth map (metres): near = warm, far = dark;
    0, negative or non-finite (no depth) stays black. Inverse depth is coloured so that near
    structure gets the contrast: from 1 / ``max_depth`` (0 without it) to ``hi`` (1/m; default the
    map's 95th percentile)."""
    inv, valid = _inverse(depth)
    if hi is None:
        hi = float(np.percentile(inv[valid], 95)) if valid.any() else 1.0
    return _colour(inv, valid, 1.0 / max_depth if max_depth else 0.0, hi)


def depth_preview(image: np.ndarray, depth: np.ndarray, sparse: np.ndarray | None = None,
                  max_depth: float | None = None) -> np.ndarray:
    """The image, its LiDAR input and the predicted depth stacked top to bottom: (2H or 3H, W, 3) uint8 RGB.

    image: (H, W, 3) uint8 RGB; depth: (H, W) metres; sparse: (H, W) metres, 0 = no return (None for
    a camera-only model: no LiDAR row). The LiDAR and the prediction share one colour scale (that of
    the LiDAR, the measurement, when there is one), so a person sees at a glance what the network
    added to its LiDAR and where it disagrees; each return is drawn 3x3 pixels large to be visible.
    """
    lidar_inv = None if sparse is None else _inverse(sparse)[0]
    inv = _inverse(depth)[0] if lidar_inv is None or not (lidar_inv > 0).any() else lidar_inv
    hi = float(np.percentile(inv[inv > 0], 95)) if (inv > 0).any() else 1.0
    rows = [image]
    if lidar_inv is not None:
        # Nearest return wins where the enlarged points overlap: grow the inverse depth with a max filter.
        grown = cv2.dilate(lidar_inv, np.ones((3, 3), np.uint8))
        rows.append(_colour(grown, grown > 0, 1.0 / max_depth if max_depth else 0.0, hi))
    rows.append(colourise_depth(depth, max_depth, hi))
    return np.concatenate(rows, axis=0)
