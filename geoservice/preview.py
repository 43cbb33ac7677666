"""Colour renderings of depth maps for people to look at (previews, TensorBoard images)."""

from __future__ import annotations

import cv2
import numpy as np


def colourise_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB rendering of an (H, W) depth map (metres): near = warm, far = dark;
    0, negative or non-finite (no depth) stays black. Inverse depth is coloured so that near
    structure gets the contrast: from 1 / ``max_depth`` (0 without it) to its 95th percentile."""
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.zeros(depth.shape, dtype=np.float32)
    inv[valid] = 1.0 / depth[valid]
    hi = float(np.percentile(inv[valid], 95)) if valid.any() else 1.0
    lo = 1.0 / max_depth if max_depth else 0.0
    norm = np.clip((inv - lo) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    bgr[~valid] = 0
    return bgr[..., ::-1].copy()
