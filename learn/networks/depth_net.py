"""Depth networks: Monodepth2 (image only) and Monodepth2-L (image + few-beam LiDAR, feature concatenation).

Contract shared by both: ``forward(image, sparse_depth) -> [disp_0 .. disp_3]``, image (B, 3, H, W) float in
[0, 1], sparse_depth (B, 1, H, W) metres with 0 = no return (Monodepth2 ignores it, may be None), disp_s
(B, 1, H / 2^s, W / 2^s) sigmoid disparity in (0, 1); ``depth(disp)`` maps a disparity to metres in
[min_depth, max_depth]. H and W must be multiples of 32, at least 64.
"""

from __future__ import annotations

from typing import get_args

import torch
from torch import Tensor, nn

from learn.config import Arch
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.resnet import ResNetEncoder

# Monodepth2's input normalisation, applied inside the network so callers pass plain [0, 1] images.
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225
SIZE_MULTIPLE = 32
# The stride-32 map must be at least 2 x 2 for the decoder's reflection padding.
MIN_SIZE = 64
ARCHS: tuple[str, ...] = get_args(Arch)
# The networks whose forward needs the sparse depth.
LIDAR_ARCHS = ("monodepth2l",)


def disp_to_depth(disp: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """Monodepth2 mapping of a sigmoid disparity in [0, 1] to depth in metres in [min_depth, max_depth]."""
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def sparse_to_inverse_depth(sparse_depth: Tensor) -> Tensor:
    """1 / H where H > 0, else 0; same shape. Metres -> 1/m (and, applied twice, back)."""
    has_return = sparse_depth > 0
    # The clamp keeps the unused branch finite, so no inf/NaN leaks through torch.where.
    return torch.where(has_return, 1.0 / sparse_depth.clamp_min(1e-6), torch.zeros_like(sparse_depth))


def _check_image(image: Tensor) -> None:
    if image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W), got {tuple(image.shape)}")
    h, w = image.shape[-2:]
    if h % SIZE_MULTIPLE or w % SIZE_MULTIPLE or h < MIN_SIZE or w < MIN_SIZE:
        raise ValueError(f"image height and width must be multiples of {SIZE_MULTIPLE} and at least {MIN_SIZE}, "
                         f"got {h} x {w}")


class _DepthNet(nn.Module):
    """Depth range handling shared by the depth networks."""

    def __init__(self, min_depth: float, max_depth: float) -> None:
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)

    def depth(self, disp: Tensor) -> Tensor:
        """Metres in [min_depth, max_depth] from a sigmoid disparity of any shape."""
        return disp_to_depth(disp, self.min_depth, self.max_depth)


class Monodepth2(_DepthNet):
    """ResNet encoder + Monodepth2 decoder on the image alone."""

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0) -> None:
        super().__init__(min_depth, max_depth)
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None) -> list[Tensor]:
        _check_image(image)
        return self.decoder(self.encoder((image - IMAGE_MEAN) / IMAGE_STD))


class Monodepth2L(_DepthNet):
    """Monodepth2-L: an image ResNet and a LiDAR ResNet-18, features concatenated at every scale.

    The LiDAR branch is a ResNet-18 whatever ``num_layers`` (which sets the image branch); it sees inverse
    depth (1 channel), has no first batch norm and no max-pool (its layer1 downsamples instead, so the
    feature maps of both branches have the same shapes).
    """

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0) -> None:
        super().__init__(min_depth, max_depth)
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.lidar_encoder = ResNetEncoder(18, in_channels=1, first_bn=False, maxpool=False)
        fused = [a + b for a, b in zip(self.encoder.num_ch_enc, self.lidar_encoder.num_ch_enc, strict=True)]
        self.decoder = DepthDecoder(fused)

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None) -> list[Tensor]:
        _check_image(image)
        if sparse_depth is None:
            raise ValueError("Monodepth2L needs sparse_depth (B, 1, H, W) in metres, 0 = no return")
        expected = (image.shape[0], 1, *image.shape[-2:])
        if tuple(sparse_depth.shape) != expected:
            raise ValueError(f"sparse_depth must be {expected}, got {tuple(sparse_depth.shape)}")
        image_features = self.encoder((image - IMAGE_MEAN) / IMAGE_STD)
        lidar_features = self.lidar_encoder(sparse_to_inverse_depth(sparse_depth))
        fused = [torch.cat([a, b], dim=1) for a, b in zip(image_features, lidar_features, strict=True)]
        return self.decoder(fused)


def build_depth_net(arch: str, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0) -> nn.Module:
    """The depth network named ``arch`` ("monodepth2" or "monodepth2l")."""
    if arch == "monodepth2":
        return Monodepth2(num_layers, min_depth, max_depth)
    if arch == "monodepth2l":
        return Monodepth2L(num_layers, min_depth, max_depth)
    raise ValueError(f"unknown depth network {arch!r}; allowed: {', '.join(ARCHS)}")
