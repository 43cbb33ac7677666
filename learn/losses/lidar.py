"""LiDAR supervision combined with the photometric term (LiDARTouch, paper eqs. 4-6).

Every loss takes the target depth prediction D (B, 1, H, W) metres, the sparse LiDAR H (B, 1, H, W)
metres (0 = no return) and per-pixel photometric error map(s) (B, 1, H, W) (already the minimum over
sources), and returns ``(scalar loss, parts)``; ``parts`` holds detached tensors for logging.

Normalisation: the LiDAR term is the mean of |D - H| over the pixels it covers and the photometric term
the mean of the error over the pixels it covers (intersected with the optional auto-mask), so each term
keeps its scale whatever the LiDAR density; ``loss = lidar_weight * lidar + photometric``.
With ``space="inverse_depth"`` the LiDAR residual is |1/D - 1/H| (official code) instead of |D - H| (paper).
"""

from __future__ import annotations

from typing import get_args

import torch
import torch.nn.functional as F
from torch import Tensor

from learn.config import LidarMode, LidarSpace
from learn.networks.base import sparse_to_inverse_depth

SPACES: tuple[str, ...] = get_args(LidarSpace)
MODES: tuple[str, ...] = get_args(LidarMode)


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over ``mask`` (same shape, bool); 0 when the mask is empty. Pixels outside get no gradient."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / mask.sum().clamp_min(1).to(values.dtype)


def lidar_residual(depth: Tensor, sparse: Tensor, space: str = "depth") -> Tensor:
    """(B, 1, H, W) |D - H| (m) or |1/D - 1/H| (1/m) where H > 0, 0 elsewhere."""
    if space not in SPACES:
        raise ValueError(f"unknown space {space!r}; allowed: {', '.join(SPACES)}")
    has = sparse > 0
    residual = (depth - sparse).abs() if space == "depth" else (1.0 / depth - sparse_to_inverse_depth(sparse)).abs()
    return torch.where(has, residual, torch.zeros_like(residual))


def _photo_mask(photo_error: Tensor, photo_mask: Tensor | None) -> Tensor:
    return torch.ones_like(photo_error, dtype=torch.bool) if photo_mask is None else photo_mask.bool()


def _combine(lidar: Tensor, photo: Tensor, lidar_weight: float, lidar_pixels: Tensor,
             extra: dict[str, Tensor] | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    loss = lidar_weight * lidar + photo
    parts = {"lidar": lidar.detach(), "photometric": photo.detach(), "lidar_fraction": lidar_pixels.float().mean()}
    parts.update(extra or {})
    return loss, parts


def naive_loss(depth: Tensor, sparse: Tensor, photo_error: Tensor, photo_mask: Tensor | None = None,
               space: str = "depth", lidar_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """|D - H| where H > 0, plus the photometric error everywhere (within ``photo_mask``)."""
    has = sparse > 0
    lidar = masked_mean(lidar_residual(depth, sparse, space), has)
    photo = masked_mean(photo_error, _photo_mask(photo_error, photo_mask))
    return _combine(lidar, photo, lidar_weight, has)


def masked_loss(depth: Tensor, sparse: Tensor, photo_error: Tensor, photo_mask: Tensor | None = None,
                space: str = "depth", lidar_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """|D - H| where H > 0, the photometric error only where H = 0 (the best variant in the paper)."""
    has = sparse > 0
    lidar = masked_mean(lidar_residual(depth, sparse, space), has)
    photo = masked_mean(photo_error, _photo_mask(photo_error, photo_mask) & ~has)
    return _combine(lidar, photo, lidar_weight, has)


def hinted_loss(depth: Tensor, sparse: Tensor, photo_error: Tensor, hint_error: Tensor,
                photo_mask: Tensor | None = None, space: str = "depth",
                lidar_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """|D - H| only where H > 0 and the LiDAR explains the image better, plus the photometric error everywhere.

    hint_error (B, 1, H, W): photometric error obtained by warping with H in place of D (read only where
    H > 0; e.g. warp with ``torch.where(H > 0, H, D.detach())`` so SSIM windows stay meaningful).
    """
    has = sparse > 0
    hinted = has & (hint_error < photo_error)
    lidar = masked_mean(lidar_residual(depth, sparse, space), hinted)
    photo = masked_mean(photo_error, _photo_mask(photo_error, photo_mask))
    hint_fraction = hinted.sum().float() / has.sum().clamp_min(1).float()
    return _combine(lidar, photo, lidar_weight, has, {"hint_fraction": hint_fraction})


def lidar_loss(mode: str, depth: Tensor, sparse: Tensor, photo_error: Tensor, photo_mask: Tensor | None = None,
               hint_error: Tensor | None = None, space: str = "depth",
               lidar_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """Dispatch to :func:`naive_loss`, :func:`masked_loss` or :func:`hinted_loss` by ``mode``."""
    if mode == "naive":
        return naive_loss(depth, sparse, photo_error, photo_mask, space, lidar_weight)
    if mode == "masked":
        return masked_loss(depth, sparse, photo_error, photo_mask, space, lidar_weight)
    if mode == "hinted":
        if hint_error is None:
            raise ValueError("the hinted LiDAR loss needs hint_error (photometric error warping with H)")
        return hinted_loss(depth, sparse, photo_error, hint_error, photo_mask, space, lidar_weight)
    raise ValueError(f"unknown LiDAR loss mode {mode!r}; allowed: {', '.join(MODES)}")


def dilate_sparse(sparse: Tensor, kernel: int, iterations: int = 1) -> Tensor:
    """Grow each LiDAR return over a kernel x kernel square, keeping the NEAREST return where squares overlap.

    sparse (B, 1, H, W) metres, 0 = no return -> same shape. Max-pooling inverse depth picks the nearest
    point and leaves empty pixels at 0. The window matches ``cv2.dilate`` with a kernel x kernel box and its
    default anchor (for even kernels, kernel // 2 pixels before and kernel // 2 - 1 after). The paper
    supervises with 2 iterations of a 10 x 10 dilation.
    """
    if kernel < 1 or iterations < 0:
        raise ValueError(f"need kernel >= 1 and iterations >= 0, got {kernel}, {iterations}")
    inv = sparse_to_inverse_depth(sparse)
    before, after = kernel // 2, kernel - 1 - kernel // 2
    for _ in range(iterations):
        inv = F.max_pool2d(F.pad(inv, (before, after, before, after)), kernel_size=kernel, stride=1)
    # The same map turns inverse depth back into depth (0 stays 0).
    return sparse_to_inverse_depth(inv)
