"""SIFT features, computed once per frame and reused by every pair the frame is in."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FeatureParams:
    """SIFT settings: the ``n_features`` strongest keypoints (0 = all OpenCV finds) above the contrast
    threshold (lower than OpenCV's 0.04: more keypoints near the few LiDAR rows)."""

    n_features: int = 3000
    contrast_threshold: float = 0.01
    edge_threshold: float = 10.0
    sigma: float = 1.6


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


def detect_sift(image: np.ndarray, params: FeatureParams = FeatureParams()) -> Features:
    """SIFT (DoG) on the grey version of an (H, W, 3) uint8 RGB (or (H, W) grey) image."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=params.n_features, contrastThreshold=params.contrast_threshold,
                           edgeThreshold=params.edge_threshold, sigma=params.sigma)
    kps, desc = sift.detectAndCompute(grey, None)
    if not kps:
        empty = np.zeros((0,), np.float32)
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), empty, empty)
    uv = np.array([k.pt for k in kps], dtype=np.float32)
    size = np.array([k.size for k in kps], dtype=np.float32)
    angle = np.array([k.angle for k in kps], dtype=np.float32)
    return Features(uv, desc.astype(np.float32), size, angle)
