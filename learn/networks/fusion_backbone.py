"""The early-fusion encoder-decoder of Ma et al.'s sparse-to-dense network, shared by S2D and NLSPN.

The sparse depth (as inverse depth, 1/m) and the image are convolved separately at full resolution
(3x3 to 16 and 48 channels) and concatenated; a ResNet-34 body without its stem and max-pool follows
(layer1 at full resolution, layer4 at 1/8), then one more stride-2 conv (1/16, 512 channels) and a
transposed-conv decoder with a skip from every encoder stage back to full resolution.

``forward(image (B, 3, H, W) normalised, inverse_depth (B, C, H, W)) -> (B, 128, H, W)`` features
(C = ``lidar_channels``: 1, or 2 with the prior of :mod:`learn.networks.prior`):
the last decoder stage concatenated with the first fusion layer (what S2D's head reads). H and W
must be multiples of 16.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learn.networks.base import conv_bn_relu
from learn.networks.resnet import BLOCKS_PER_LAYER, LAYER_CHANNELS, init_resnet_weights, make_layer

RGB_CHANNELS = 48
SPARSE_CHANNELS = 16
FEATURE_CHANNELS = 128


def up_bn_relu(in_channels: int, out_channels: int) -> nn.Sequential:
    """3x3 transposed conv doubling the size exactly, + batch norm + ReLU."""
    return nn.Sequential(nn.ConvTranspose2d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1,
                                            bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class FusionBackbone(nn.Module):
    """Ma et al.'s encoder-decoder (see the module docstring); ``num_layers`` 18 or 34 sets the body."""

    def __init__(self, num_layers: int = 34, lidar_channels: int = 1) -> None:
        super().__init__()
        self.rgb_conv = conv_bn_relu(3, RGB_CHANNELS)
        self.sparse_conv = conv_bn_relu(lidar_channels, SPARSE_CHANNELS)
        blocks = BLOCKS_PER_LAYER[num_layers]
        ins = (RGB_CHANNELS + SPARSE_CHANNELS, *LAYER_CHANNELS[:-1])
        self.layers = nn.ModuleList(make_layer(i, o, n, 1 if k == 0 else 2)
                                    for k, (i, o, n) in enumerate(zip(ins, LAYER_CHANNELS, blocks, strict=True)))
        self.conv6 = conv_bn_relu(512, 512, stride=2)
        # Decoder: 1/16 -> 1/8 (+ layer4) -> 1/4 (+ layer3) -> 1/2 (+ layer2) -> 1 (+ layer1).
        self.up = nn.ModuleList([up_bn_relu(512, 256), up_bn_relu(256 + 512, 128), up_bn_relu(128 + 256, 64),
                                 up_bn_relu(64 + 128, 64)])
        self.last = conv_bn_relu(64 + 64, 64)
        init_resnet_weights(self)

    def forward(self, image: Tensor, inverse_depth: Tensor) -> Tensor:
        fused = torch.cat([self.rgb_conv(image), self.sparse_conv(inverse_depth)], dim=1)
        skips = []
        x = fused
        for layer in self.layers:
            x = layer(x)
            skips.append(x)
        x = self.conv6(x)
        for up, skip in zip(self.up, reversed(skips), strict=True):
            x = torch.cat([up(x), skip], dim=1)
        return torch.cat([self.last(x), fused], dim=1)
