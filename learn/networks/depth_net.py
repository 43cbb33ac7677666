"""Depth networks: Monodepth2 (image only), Monodepth2-L (image + few-beam LiDAR, feature
concatenation), and the registry of every network (:data:`NETWORKS`, :func:`build_depth_net`).

Monodepth2 and Monodepth2-L: ``forward(image, sparse_depth) -> [disp_0 .. disp_3]``, disp_s
(B, 1, H / 2^s, W / 2^s) (the contract of :mod:`learn.networks.base`); Monodepth2 ignores the
sparse depth, which may be None. The depth-completion networks of the paper live in their own
modules: :mod:`~learn.networks.s2d`, :mod:`~learn.networks.nlspn`, :mod:`~learn.networks.acmnet`,
:mod:`~learn.networks.san`.
"""

from __future__ import annotations

from typing import get_args

import torch
from torch import Tensor, nn

from learn.config import Arch
from learn.networks.acmnet import ACMNet
from learn.networks.base import (
    DepthNet,
    check_image,
    check_sparse,
    normalise_image,
    sparse_to_inverse_depth,
)
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.nlspn import NLSPN
from learn.networks.prior import PriorCorrection
from learn.networks.resnet import ResNetEncoder
from learn.networks.s2d import S2D
from learn.networks.san import SAN

ARCHS: tuple[str, ...] = get_args(Arch)


class Monodepth2(DepthNet):
    """ResNet encoder + Monodepth2 decoder on the image alone."""

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0) -> None:
        super().__init__(min_depth, max_depth)
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.start_at_the_middle_depth()

    def disparity_heads(self) -> list[nn.Module]:
        return list(self.decoder.dispconv)

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None) -> list[Tensor]:
        check_image(image)
        return self.decoder(self.encoder(normalise_image(image)))


class Monodepth2L(DepthNet):
    """Monodepth2-L: an image ResNet and a LiDAR ResNet-18, features concatenated at every scale.

    The LiDAR branch is a ResNet-18 whatever ``num_layers`` (which sets the image branch); it sees inverse
    depth (1 channel, or ``lidar_channels`` = 2 with the prior of :mod:`learn.networks.prior`), has no
    first batch norm and no max-pool (its layer1 downsamples instead, so the feature maps of both
    branches have the same shapes).
    """

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0,
                 lidar_channels: int = 1) -> None:
        super().__init__(min_depth, max_depth)
        self.lidar_channels = lidar_channels
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.lidar_encoder = ResNetEncoder(18, in_channels=lidar_channels, first_bn=False, maxpool=False)
        fused = [a + b for a, b in zip(self.encoder.num_ch_enc, self.lidar_encoder.num_ch_enc, strict=True)]
        self.decoder = DepthDecoder(fused)
        self.start_at_the_middle_depth()

    def disparity_heads(self) -> list[nn.Module]:
        return list(self.decoder.dispconv)

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None) -> list[Tensor]:
        check_image(image)
        sparse_depth = check_sparse(image, sparse_depth, "Monodepth2L", self.lidar_channels)
        image_features = self.encoder(normalise_image(image))
        lidar_features = self.lidar_encoder(sparse_to_inverse_depth(sparse_depth))
        fused = [torch.cat([a, b], dim=1) for a, b in zip(image_features, lidar_features, strict=True)]
        return self.decoder(fused)


# Every depth network, by its config name (``model.arch``).
NETWORKS: dict[str, type[DepthNet]] = {"monodepth2": Monodepth2, "monodepth2l": Monodepth2L, "s2d": S2D,
                                       "nlspn": NLSPN, "acmnet": ACMNet, "san": SAN}
# How the paper names them.
DISPLAY_NAMES = {"monodepth2": "Monodepth2", "monodepth2l": "Monodepth2-L", "s2d": "S2D", "nlspn": "NLSPN",
                 "acmnet": "ACMNet", "san": "SAN"}
# The networks trained on (and fed) the sparse depth; the SAN also predicts without it.
LIDAR_ARCHS = ("monodepth2l", "s2d", "nlspn", "acmnet", "san")
# The networks that take the classical completion as a second LiDAR channel (model.prior).
PRIOR_ARCHS = ("monodepth2l", "s2d")


def build_depth_net(arch: str, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0,
                    prior: str = "none", prior_bound: float = 0.0) -> nn.Module:
    """The depth network named ``arch`` (one of :data:`NETWORKS`), freshly initialised. ``prior``
    other than "none": the network of :mod:`learn.networks.prior`, fed the classical completion of its
    LiDAR as a second channel, correcting it by at most ``prior_bound`` in log depth (0: not bounded,
    the network predicts the depth itself)."""
    if arch not in NETWORKS:
        raise ValueError(f"unknown depth network {arch!r}; allowed: {', '.join(ARCHS)}")
    if prior == "none":
        return NETWORKS[arch](num_layers, min_depth, max_depth)
    if arch not in PRIOR_ARCHS:
        raise ValueError(f"model.prior is built for {', '.join(PRIOR_ARCHS)}, not {arch}")
    return PriorCorrection(NETWORKS[arch](num_layers, min_depth, max_depth, lidar_channels=2), prior_bound)
