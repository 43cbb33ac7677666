"""LiDARTouch losses: photometric (SSIM + L1, auto-masking), LiDAR (naive / masked / hinted), smoothness, IMU."""

from learn.losses.imu import imu_loss
from learn.losses.lidar import (
    MODES,
    SPACES,
    dilate_sparse,
    hinted_loss,
    lidar_loss,
    lidar_residual,
    masked_loss,
    masked_mean,
    naive_loss,
)
from learn.losses.photometric import automask, min_over_sources, photometric_error, reprojection_error
from learn.losses.smoothness import smoothness_loss
from learn.losses.ssim import ssim, ssim_dissimilarity

__all__ = ["MODES", "SPACES", "automask", "dilate_sparse", "hinted_loss", "imu_loss", "lidar_loss", "lidar_residual",
           "masked_loss", "masked_mean", "min_over_sources", "naive_loss", "photometric_error", "reprojection_error",
           "smoothness_loss", "ssim", "ssim_dissimilarity"]
