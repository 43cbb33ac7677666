"""SSIM on 3x3 windows (average pooling, reflection padding): the one SSIM of the project."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

# The official LiDARTouch constants; Monodepth2 uses 0.01**2 and 0.03**2.
C1 = 1e-4
C2 = 9e-4


def _local_mean(x: Tensor) -> Tensor:
    """The mean of the 3x3 window around each pixel, (B, C, H, W), with reflection (not zero) padding
    so border windows see real image values.

    As three shifted sums along a row, then three along a column: element-wise adds that vectorise,
    2x faster forward and backward than ``avg_pool2d`` (bench: 8.8 against 17.3 ms on 8 x 3 x 96 x 320,
    one thread), the same means to float rounding (1.8e-7)."""
    p = F.pad(x, (1, 1, 1, 1), mode="reflect")
    rows = p[..., :, :-2] + p[..., :, 1:-1] + p[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9.0


def ssim(x: Tensor, y: Tensor, c1: float = C1, c2: float = C2) -> Tensor:
    """Per-pixel, per-channel SSIM (B, C, H, W) of two images (B, C, H, W), each value in [-1, 1].

    SSIM = (2 mu_x mu_y + c1)(2 s_xy + c2) / ((mu_x² + mu_y² + c1)(s_x² + s_y² + c2)) over the 3x3 window
    centred on the pixel; variances are biased (divided by 9).
    """
    mu_x, mu_y = _local_mean(x), _local_mean(y)
    var_x = _local_mean(x * x) - mu_x * mu_x
    var_y = _local_mean(y * y) - mu_y * mu_y
    cov = _local_mean(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * cov + c2)
    den = (mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)
    return num / den


def ssim_dissimilarity(x: Tensor, y: Tensor, c1: float = C1, c2: float = C2) -> Tensor:
    """(1 - SSIM) / 2 clamped to [0, 1], per pixel and channel (B, C, H, W): 0 for identical windows."""
    return ((1.0 - ssim(x, y, c1, c2)) / 2.0).clamp(0.0, 1.0)
