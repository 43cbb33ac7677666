"""Translation-magnitude supervision of the pose network from the IMU/OXTS (pose network ablations)."""

from __future__ import annotations

import torch
from torch import Tensor


def imu_loss(translation_pred: Tensor, imu_magnitude: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean over the batch of | ||t_pred|| - ||t_imu|| |, metres.

    translation_pred (B, 3) predicted translation of T_t_to_s; imu_magnitude (B,) the IMU translation
    magnitude between the two frames (for a vector use ``t.norm(dim=-1)``); valid (B,) bool, optional:
    elements without an IMU measurement are left out (0 when none is valid).
    """
    residual = (translation_pred.norm(dim=-1) - imu_magnitude).abs()
    if valid is None:
        return residual.mean()
    valid = valid.bool()
    return torch.where(valid, residual, torch.zeros_like(residual)).sum() / valid.sum().clamp_min(1)
