"""Edge-aware smoothness of inverse depth (Monodepth2)."""

from __future__ import annotations

from torch import Tensor


def smoothness_loss(inv_depth: Tensor, image: Tensor) -> Tensor:
    """mean |dx d*| e^{-|dx I|} + mean |dy d*| e^{-|dy I|}, scalar.

    inv_depth (B, 1, H, W): disparity or inverse depth; d* = inv_depth / its per-image mean, so the loss
    does not reward shrinking the scene. image (B, C, H, W) in [0, 1] at the same size; its gradients are
    averaged over channels. H and W must be at least 2. Callers weight it (1e-3 / 1e-2) and divide by 2^scale.
    """
    d = inv_depth / (inv_depth.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx_d = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy_d = (d[..., 1:, :] - d[..., :-1, :]).abs()
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1, keepdim=True)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1, keepdim=True)
    return (dx_d * (-dx_i).exp()).mean() + (dy_d * (-dy_i).exp()).mean()
