"""LiDARTouch-SAN: PackNet-SAN's sparse auxiliary network on a Monodepth2 image network.

The image path is Monodepth2 (ResNet encoder, multi-scale decoder). A sparse auxiliary encoder of
five stages of masked convolutions (:mod:`learn.networks.sparse_conv`, the dense equivalent of the
original's Minkowski convolutions; kernels 5, 5, 3, 3, 3) reads the inverse sparse depth; its maps,
zero where no return reached, are fused with the image encoder's skips as PackNet-SAN does:
skip * w_i + sparse_i + b_i, with learned scalars w_i (initially 1) and b_i (initially 0) per scale.
Without LiDAR the same network predicts from the image path alone (the plain skips); with it, it
completes. Its sparse batch norms take their statistics over the active sites only, as Minkowski's do.
The sparse stages take the image encoder's channels (64, 64, 128, 256, 512 for a ResNet-18), so their
maps add to its skips.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learn.networks.base import DepthNet, normalise_image, sparse_to_inverse_depth
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.resnet import ResNetEncoder
from learn.networks.sparse_conv import SparseEncoder


class SAN(DepthNet):
    """``forward(image (B, 3, H, W) in [0, 1], sparse_depth (B, 1, H, W) metres or None)``
    -> [disp_0 .. disp_3] as Monodepth2."""

    name = "san"
    display_name = "SAN"
    lidar_optional = True

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0) -> None:
        super().__init__(min_depth, max_depth)
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.sparse_encoder = SparseEncoder(1, self.encoder.num_ch_enc)
        scales = len(self.encoder.num_ch_enc)
        self.skip_weights = nn.Parameter(torch.ones(scales))
        self.skip_biases = nn.Parameter(torch.zeros(scales))
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.start_at_the_middle_depth()

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        features = self.encoder(normalise_image(image))
        if sparse_depth is not None:
            mask = (sparse_depth > 0).to(image.dtype)
            sparse = self.sparse_encoder(sparse_to_inverse_depth(sparse_depth), mask)
            features = [f * w + s + b for f, w, s, b in
                        zip(features, self.skip_weights, sparse, self.skip_biases, strict=True)]
        return self.decoder(features)
