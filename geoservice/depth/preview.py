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


# The log-depth ratio at which the difference row saturates: +-0.3 is x/ 1.35.
DIFFERENCE_RANGE = 0.3


def difference_colour(depth: np.ndarray, reference: np.ndarray, limit: float = DIFFERENCE_RANGE) -> np.ndarray:
    """(H, W, 3) uint8 RGB of log(depth / reference) for two (H, W) metre maps: red where ``depth`` is
    farther, blue where nearer, white where they agree, saturated at +-``limit``; black where either
    has no depth."""
    valid = np.isfinite(depth) & np.isfinite(reference) & (depth > 0) & (reference > 0)
    ratio = np.zeros(depth.shape, dtype=np.float32)
    ratio[valid] = np.log(depth[valid] / reference[valid])
    t = np.clip(ratio / limit, -1.0, 1.0)[..., None]
    white, red, blue = np.float32([255, 255, 255]), np.float32([200, 30, 30]), np.float32([30, 60, 200])
    rgb = np.where(t > 0, white + t * (red - white), white - t * (blue - white))
    rgb[~valid] = 0
    return rgb.astype(np.uint8)


def depth_preview(image: np.ndarray, depth: np.ndarray, sparse: np.ndarray | None = None,
                  max_depth: float | None = None, classical: np.ndarray | None = None) -> np.ndarray:
    """The image, its LiDAR input, the classical completion of that input, the predicted depth and its
    difference to the classical completion, stacked top to bottom: (k H, W, 3) uint8 RGB, k = 2 to 5.

    image: (H, W, 3) uint8 RGB; depth: (H, W) metres; sparse: (H, W) metres, 0 = no return (None for
    a camera-only model: no LiDAR row); classical: (H, W) metres, the completion of ``sparse``
    (:mod:`geoservice.depth.completion`; None: neither it nor the difference row). Every depth row shares one
    colour scale (that of the LiDAR, the measurement, when there is one), so a person sees at a glance
    what the network added to its LiDAR and where it disagrees; each return is drawn 3x3 pixels large to
    be visible. The difference row is :func:`difference_colour` of the prediction to the completion.
    """
    lidar_inv = None if sparse is None else _inverse(sparse)[0]
    inv = _inverse(depth)[0] if lidar_inv is None or not (lidar_inv > 0).any() else lidar_inv
    hi = float(np.percentile(inv[inv > 0], 95)) if (inv > 0).any() else 1.0
    rows = [image]
    if lidar_inv is not None:
        # Nearest return wins where the enlarged points overlap: grow the inverse depth with a max filter.
        grown = cv2.dilate(lidar_inv, np.ones((3, 3), np.uint8))
        rows.append(_colour(grown, grown > 0, 1.0 / max_depth if max_depth else 0.0, hi))
    if classical is not None:
        rows.append(colourise_depth(classical, max_depth, hi))
    rows.append(colourise_depth(depth, max_depth, hi))
    if classical is not None:
        rows.append(difference_colour(depth, classical))
    return np.concatenate(rows, axis=0)
