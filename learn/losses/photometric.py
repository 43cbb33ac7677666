"""Photometric reprojection error, per-pixel minimum over source frames, and auto-masking (Monodepth2)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from learn.losses.ssim import C1, C2, ssim_dissimilarity

ALPHA = 0.85


def photometric_error(pred: Tensor, target: Tensor, alpha: float = ALPHA, c1: float = C1, c2: float = C2) -> Tensor:
    """pe = alpha (1 - SSIM) / 2 + (1 - alpha) |target - pred|, averaged over channels.

    pred, target: (B, C, H, W) images in [0, 1]. Returns (B, 1, H, W).
    """
    l1 = (target - pred).abs().mean(dim=1, keepdim=True)
    dssim = ssim_dissimilarity(pred, target, c1, c2).mean(dim=1, keepdim=True)
    return alpha * dssim + (1.0 - alpha) * l1


def min_over_sources(errors: Sequence[Tensor]) -> Tensor:
    """Per-pixel minimum (B, 1, H, W) of one (B, 1, H, W) error map per source frame (handles occlusion)."""
    if len(errors) == 0:
        raise ValueError("need at least one error map")
    return torch.cat(list(errors), dim=1).min(dim=1, keepdim=True).values


def automask(min_reprojection: Tensor, min_identity: Tensor, tie_break: float = 0.0,
             generator: torch.Generator | None = None) -> Tensor:
    """Monodepth2 auto-mask (B, 1, H, W) bool: True where warping explains the target better than not moving.

    min_reprojection: min over sources of the error of the warped sources; min_identity: the same for the
    unwarped sources. Pixels that look as good unwarped (static camera, objects moving with the camera,
    textureless areas) are excluded; ties count as not explained. ``tie_break`` > 0 adds uniform noise in
    [0, tie_break) to the identity error, as Monodepth2 does with 1e-5; the default 0 keeps it deterministic.
    """
    identity = min_identity
    if tie_break > 0:
        noise = torch.rand(identity.shape, generator=generator, dtype=identity.dtype, device=identity.device)
        identity = identity + tie_break * noise
    return min_reprojection < identity


def reprojection_error(target: Tensor, warped_sources: Sequence[Tensor], sources: Sequence[Tensor] | None = None,
                       alpha: float = ALPHA, tie_break: float = 0.0, generator: torch.Generator | None = None,
                       c1: float = C1, c2: float = C2) -> tuple[Tensor, Tensor]:
    """Min-over-sources photometric error of the target and its auto-mask.

    target (B, 3, H, W); warped_sources: each source warped into the target (B, 3, H, W); sources: the
    same sources unwarped, for auto-masking (None: no auto-masking, the mask is all True).
    Returns (error (B, 1, H, W), mask (B, 1, H, W) bool).
    """
    error = min_over_sources([photometric_error(w, target, alpha, c1, c2) for w in warped_sources])
    if sources is None:
        return error, torch.ones_like(error, dtype=torch.bool)
    identity = min_over_sources([photometric_error(s, target, alpha, c1, c2) for s in sources])
    return error, automask(error, identity, tie_break, generator)
