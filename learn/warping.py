"""The one view-synthesis implementation: back-project target pixels with depth, move them into the
source camera, project, and sample the source image there.

Conventions: pixel (u, v) with integer u, v is the CENTRE of column u, row v (OpenCV / KITTI); K is the
(3, 3) pinhole matrix of that convention. ``T_t_to_s`` maps points of the target camera frame into the
source camera frame (X_s = T_t_to_s @ X_t). Depth is camera z in metres. Sampling uses
``grid_sample(align_corners=False)`` with normalised x = (2u + 1) / W - 1, which puts the integer pixel
u exactly on the centre of texel u, and border padding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

# Points closer than this (metres, camera z) count as behind the camera.
MIN_Z = 1e-3
# Below this angle (radians) the Rodrigues coefficients use their Taylor series.
SMALL_ANGLE = 1e-4


def pixel_coordinates(height: int, width: int, device: torch.device | None = None,
                      dtype: torch.dtype = torch.float32) -> Tensor:
    """(3, H*W) homogeneous pixel centres (u, v, 1), row-major like ``depth.view(B, 1, H*W)``."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def backproject(depth: Tensor, inv_K: Tensor) -> Tensor:
    """Camera-frame points (B, 3, H*W) in metres of every pixel of ``depth`` (B, 1, H, W), with inv_K (B, 3, 3)."""
    b, _, h, w = depth.shape
    pix = pixel_coordinates(h, w, depth.device, depth.dtype)
    rays = inv_K.to(depth.dtype) @ pix  # (B, 3, H*W), z = 1
    return rays * depth.reshape(b, 1, h * w)


def transform(T: Tensor, points: Tensor) -> Tensor:
    """Apply (B, 4, 4) rigid transforms to (B, 3, N) points -> (B, 3, N)."""
    T = T.to(points.dtype)
    return T[:, :3, :3] @ points + T[:, :3, 3:]


def project(points: Tensor, K: Tensor) -> Tensor:
    """Pixel coordinates (B, 2, N) = (u, v) of camera-frame points (B, 3, N) through K (B, 3, 3).

    Points at or behind the camera (z <= MIN_Z) get finite but meaningless coordinates; mask them with z.
    """
    proj = K.to(points.dtype) @ points
    return proj[:, :2] / proj[:, 2:3].clamp_min(MIN_Z)


def pixels_to_grid(pixels: Tensor, height: int, width: int, image_height: int, image_width: int) -> Tensor:
    """``grid_sample`` grid (B, height, width, 2) from pixel coordinates (B, 2, height*width) into an image of
    size (image_height, image_width), for ``align_corners=False``."""
    b = pixels.shape[0]
    x = (2.0 * pixels[:, 0] + 1.0) / image_width - 1.0
    y = (2.0 * pixels[:, 1] + 1.0) / image_height - 1.0
    return torch.stack([x, y], dim=-1).reshape(b, height, width, 2)


def warp(source_image: Tensor, depth_t: Tensor, T_t_to_s: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Synthesise the target view from a source image.

    Args:
        source_image: (B, C, Hs, Ws) image of the source camera.
        depth_t: (B, 1, H, W) target depth in metres.
        T_t_to_s: (B, 4, 4) target camera frame -> source camera frame.
        K: (B, 3, 3) intrinsics, shared by both cameras, at the resolution of depth_t and source_image.

    Returns:
        warped (B, C, H, W): the source image sampled at the projection of every target pixel.
        valid (B, 1, H, W) bool: the point is in front of the source camera and projects inside the source
        image rectangle [-0.5, Ws - 0.5] x [-0.5, Hs - 0.5] (pixel edges, so border padding never extrapolates).
    """
    b, _, h, w = depth_t.shape
    hs, ws = source_image.shape[-2:]
    points_s = transform(T_t_to_s, backproject(depth_t, torch.linalg.inv(K.to(depth_t.dtype))))
    pixels = project(points_s, K)
    grid = pixels_to_grid(pixels, h, w, hs, ws)
    warped = F.grid_sample(source_image, grid.to(source_image.dtype), mode="bilinear", padding_mode="border",
                           align_corners=False)
    u, v, z = pixels[:, 0], pixels[:, 1], points_s[:, 2]
    inside = (u >= -0.5) & (u <= ws - 0.5) & (v >= -0.5) & (v <= hs - 0.5)
    valid = (inside & (z > MIN_Z)).reshape(b, 1, h, w)
    return warped, valid


def _skew(w: Tensor) -> Tensor:
    """(B, 3) -> (B, 3, 3) cross-product matrices."""
    zero = torch.zeros_like(w[:, 0])
    x, y, z = w.unbind(dim=1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).reshape(-1, 3, 3)


def axis_angle_to_matrix(axisangle: Tensor) -> Tensor:
    """Rotation matrices (B, 3, 3) of axis-angle vectors (B, 3) (direction = axis, norm = angle in radians).

    Rodrigues with the unnormalised skew matrix S: R = I + sin(θ)/θ S + (1 - cos θ)/θ² S²; near θ = 0 the
    two coefficients switch to their Taylor series so values and gradients stay finite at zero rotation.
    """
    theta2 = (axisangle * axisangle).sum(dim=1)
    small = theta2 < SMALL_ANGLE**2
    # Keep the exact branch away from 0/0 even where it is not selected: torch.where back-propagates both.
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    c = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    S = _skew(axisangle)
    eye = torch.eye(3, dtype=axisangle.dtype, device=axisangle.device).expand_as(S)
    return eye + a[:, None, None] * S + c[:, None, None] * (S @ S)


def pose_vec_to_matrix(axisangle: Tensor, translation: Tensor) -> Tensor:
    """(B, 4, 4) rigid transform X' = R(axisangle) X + translation, from (B, 3) and (B, 3)."""
    b = axisangle.shape[0]
    T = torch.zeros(b, 4, 4, dtype=axisangle.dtype, device=axisangle.device)
    T[:, :3, :3] = axis_angle_to_matrix(axisangle)
    T[:, :3, 3] = translation
    T[:, 3, 3] = 1.0
    return T
