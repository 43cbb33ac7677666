"""Depth networks: Monodepth2 (image only), Monodepth2-L (image + few-beam LiDAR, feature
concatenation), and the registry of every network (:data:`NETWORKS`, :func:`build_depth_net`).

Monodepth2 and Monodepth2-L: ``forward(image, sparse_depth) -> [disp_0 .. disp_3]``, disp_s
(B, 1, H / 2^s, W / 2^s) (the contract of :mod:`learn.networks.base`); Monodepth2 ignores the
sparse depth, which may be None. The depth-completion networks of the paper live in their own
modules: :mod:`~learn.networks.s2d`, :mod:`~learn.networks.nlspn`, :mod:`~learn.networks.acmnet`,
:mod:`~learn.networks.san`. What each network is (its name, what it takes) is said by the network
itself (:class:`~learn.networks.base.DepthNet`); the registry and its views are made from that.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learn.networks.acmnet import ACMNet
from learn.networks.base import DepthNet, normalise_image, sparse_to_inverse_depth
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.nlspn import NLSPN
from learn.networks.prior import PriorCorrection
from learn.networks.resnet import ResNetEncoder
from learn.networks.s2d import S2D
from learn.networks.san import SAN


class Monodepth2(DepthNet):
    """ResNet encoder + Monodepth2 decoder on the image alone."""

    name = "monodepth2"
    display_name = "Monodepth2"
    takes_lidar = False

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0) -> None:
        super().__init__(min_depth, max_depth)
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.start_at_the_middle_depth()

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        return self.decoder(self.encoder(normalise_image(image)))


class Monodepth2L(DepthNet):
    """Monodepth2-L: an image ResNet and a LiDAR ResNet-18, features concatenated at every scale.

    The LiDAR branch is a ResNet-18 whatever ``num_layers`` (which sets the image branch); it sees inverse
    depth (1 channel, or ``lidar_channels`` = 2 with the prior of :mod:`learn.networks.prior`), has no
    first batch norm and no max-pool (its layer1 downsamples instead, so the feature maps of both
    branches have the same shapes).
    """

    name = "monodepth2l"
    display_name = "Monodepth2-L"
    takes_prior = True

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0,
                 lidar_channels: int = 1) -> None:
        super().__init__(min_depth, max_depth)
        self.lidar_channels = lidar_channels
        self.encoder = ResNetEncoder(num_layers, in_channels=3)
        self.lidar_encoder = ResNetEncoder(18, in_channels=lidar_channels, first_bn=False, maxpool=False)
        fused = [a + b for a, b in zip(self.encoder.num_ch_enc, self.lidar_encoder.num_ch_enc, strict=True)]
        self.decoder = DepthDecoder(fused)
        self.start_at_the_middle_depth()

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        image_features = self.encoder(normalise_image(image))
        lidar_features = self.lidar_encoder(sparse_to_inverse_depth(sparse_depth))
        fused = [torch.cat([a, b], dim=1) for a, b in zip(image_features, lidar_features, strict=True)]
        return self.decoder(fused)


# Every depth network, by its config name (``model.arch``), and views of what they say of themselves.
NETWORKS: dict[str, type[DepthNet]] = {n.name: n for n in (Monodepth2, Monodepth2L, S2D, NLSPN, ACMNet, SAN)}
ARCHS: tuple[str, ...] = tuple(NETWORKS)
DISPLAY_NAMES: dict[str, str] = {name: n.display_name for name, n in NETWORKS.items()}
# The networks trained on (and fed) the sparse depth; the SAN also predicts without it.
LIDAR_ARCHS: tuple[str, ...] = tuple(name for name, n in NETWORKS.items() if n.takes_lidar)
# The networks that take the classical completion as a second LiDAR channel (model.prior).
PRIOR_ARCHS: tuple[str, ...] = tuple(name for name, n in NETWORKS.items() if n.takes_prior)


def network_class(arch: str) -> type[DepthNet]:
    """The network registered as ``arch``; ValueError listing the names otherwise."""
    if arch not in NETWORKS:
        raise ValueError(f"unknown depth network {arch!r}; allowed: {', '.join(ARCHS)}")
    return NETWORKS[arch]


def resolve_layers(arch: str, num_layers: int | None) -> int | None:
    """The ResNet depth ``arch`` is built with: ``num_layers``, or the paper's when None; ValueError for
    a depth the network cannot have, or any for a network without a ResNet body (ACMNet)."""
    net = network_class(arch)
    if not net.layer_choices:
        if num_layers is not None:
            raise ValueError(f"{net.display_name} has no ResNet body: model.num_layers does not apply")
        return None
    layers = net.default_layers if num_layers is None else num_layers
    if layers not in net.layer_choices:
        raise ValueError(f"{net.display_name} is built with a ResNet-{' or ResNet-'.join(map(str, net.layer_choices))}"
                         f", not {layers} layers")
    return layers


def build_depth_net(arch: str, num_layers: int | None = None, min_depth: float = 0.1, max_depth: float = 100.0,
                    prior: str = "none", prior_bound: float = 0.0) -> nn.Module:
    """The depth network named ``arch`` (one of :data:`NETWORKS`), freshly initialised, its body a
    ResNet of ``num_layers`` (None: the paper's; :func:`resolve_layers`). ``prior`` other than "none":
    the network of :mod:`learn.networks.prior`, fed the classical completion of its LiDAR as a second
    channel, correcting it by at most ``prior_bound`` in log depth (0: not bounded, the network predicts
    the depth itself)."""
    net = network_class(arch)
    layers = resolve_layers(arch, num_layers)
    args = {"min_depth": min_depth, "max_depth": max_depth}
    if layers is not None:
        args["num_layers"] = layers
    if prior == "none":
        return net(**args)
    if not net.takes_prior:
        raise ValueError(f"model.prior is built for {', '.join(PRIOR_ARCHS)}, not {arch}")
    return PriorCorrection(net(**args, lidar_channels=2), prior_bound)
