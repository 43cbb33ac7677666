"""Pose network: ResNet-18 on the (target, source) image pair, Monodepth2 pose decoder, SE(3) output."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learn.networks.base import normalise_image
from learn.networks.resnet import ResNetEncoder
from learn.warping import pose_vec_to_matrix


class PoseDecoder(nn.Module):
    """1x1 squeeze, two 3x3 convs, 1x1 to 6 numbers per pixel, averaged over the image.

    ``forward(f (B, C, h, w)) -> (B, 6)``: axis-angle (3) then translation (3), unscaled.
    """

    def __init__(self, in_channels: int, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 6, 1),
        )

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features).mean(dim=(2, 3))


class PoseNet(nn.Module):
    """Relative pose of a source frame from a target frame.

    Args:
        num_layers: ResNet depth (18 or 34).
        output_scale: multiplies the raw 6-vector so that the initial pose is close to identity
            (0.01 as Monodepth2; the official LiDARTouch code uses 0.1).

    ``forward(image_t, image_s)``: both (B, 3, H, W) float in [0, 1] -> T_t_to_s (B, 4, 4), mapping points
    of the target camera frame into the source camera frame (translation in the network's units, metres
    once trained against metric poses or depth).
    """

    def __init__(self, num_layers: int = 18, output_scale: float = 0.01) -> None:
        super().__init__()
        self.output_scale = float(output_scale)
        self.encoder = ResNetEncoder(num_layers, in_channels=6)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1])

    def pose_vectors(self, image_t: Tensor, image_s: Tensor) -> tuple[Tensor, Tensor]:
        """Axis-angle (B, 3) in radians and translation (B, 3) of T_t_to_s."""
        if image_t.shape != image_s.shape or image_t.dim() != 4 or image_t.shape[1] != 3:
            raise ValueError(f"need two (B, 3, H, W) images of one shape, got {tuple(image_t.shape)} "
                             f"and {tuple(image_s.shape)}")
        pair = normalise_image(torch.cat([image_t, image_s], dim=1))
        out = self.output_scale * self.decoder(self.encoder(pair)[-1])
        return out[:, :3], out[:, 3:]

    def forward(self, image_t: Tensor, image_s: Tensor) -> Tensor:
        return pose_vec_to_matrix(*self.pose_vectors(image_t, image_s))
