"""SIFT features, computed once per frame and reused by every pair the frame is in."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FeatureParams:
    """SIFT settings: the ``n_features`` strongest keypoints (0 = all OpenCV finds) above the contrast
    threshold (lower than OpenCV's 0.04: more keypoints near the few LiDAR rows).

    band_deg: SIFT looks only at the rows below ``cy - fy tan(band_deg)``, the part of the image that
    the returns of a forward-looking LiDAR can reach (on the real KITTI drive every 64-beam return lies
    within 6.6 degrees above the optical axis, every 4-beam one within 3.5), the margin being for the
    motion between frames; no 3D-2D pair can come from the sky above it. None = the whole image.
    ``n_features`` is for the whole image: in the band, its share by rows (the same density).
    """

    n_features: int = 3000
    contrast_threshold: float = 0.01
    edge_threshold: float = 10.0
    sigma: float = 1.6
    band_deg: float | None = 7.0


@dataclass(frozen=True)
class Features:
    """Keypoints of one image.

    uv:   (N, 2) float32 sub-pixel image coordinates (pixel centres at integers), never rounded.
    desc: (N, 128) float32 SIFT descriptors.
    size, angle: (N,) float32 keypoint diameter (px) and orientation (degrees).
    """

    uv: np.ndarray
    desc: np.ndarray
    size: np.ndarray
    angle: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    def subset(self, idx: np.ndarray) -> Features:
        return Features(self.uv[idx], self.desc[idx], self.size[idx], self.angle[idx])


def band_top_row(K: np.ndarray, height: int, band_deg: float | None) -> int:
    """First image row (0-based) of the band SIFT looks at: ``floor(cy - fy tan(band_deg))`` clipped to
    the image, 0 for ``band_deg`` None. K: (3, 3) intrinsics, pixels."""
    if band_deg is None:
        return 0
    top = math.floor(float(K[1, 2]) - float(K[1, 1]) * math.tan(math.radians(band_deg)))
    return min(max(top, 0), max(height - 1, 0))


def detect_sift(image: np.ndarray, K: np.ndarray, params: FeatureParams = FeatureParams()) -> Features:
    """SIFT (DoG) on the grey version of an (H, W, 3) uint8 RGB (or (H, W) grey) image, in the rows of
    ``params.band_deg`` (K: (3, 3) intrinsics of the image, pixels); keypoints in full-image pixels."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h = grey.shape[0]
    top = band_top_row(K, h, params.band_deg)
    n = params.n_features if top == 0 or params.n_features == 0 else max(1, round(params.n_features * (h - top) / h))
    sift = cv2.SIFT_create(nfeatures=n, contrastThreshold=params.contrast_threshold,
                           edgeThreshold=params.edge_threshold, sigma=params.sigma)
    kps, desc = sift.detectAndCompute(grey[top:], None)
    if not kps:
        empty = np.zeros((0,), np.float32)
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), empty, empty)
    uv = cv2.KeyPoint_convert(kps).astype(np.float32).reshape(-1, 2)
    uv[:, 1] += top
    size = np.array([k.size for k in kps], dtype=np.float32)
    angle = np.array([k.angle for k in kps], dtype=np.float32)
    return Features(uv, desc.astype(np.float32), size, angle)
