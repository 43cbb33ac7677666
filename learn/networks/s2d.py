"""LiDARTouch-S2D: Ma et al.'s self-supervised sparse-to-dense network, as LiDARTouch adapts it.

The early-fusion ResNet-34 encoder-decoder of :mod:`learn.networks.fusion_backbone` on the image and
the sparse depth given as inverse depth; the head is a reflection-padded 3x3 conv and a sigmoid whose
output is a disparity in the network's depth range (the LiDARTouch adaptation: the original regresses
depth with a ReLU). Mono-scale: ``forward`` returns one full-resolution disparity.
"""

from __future__ import annotations

from torch import Tensor, nn

from learn.networks.base import DepthNet, disparity_head, normalise_image, sparse_to_inverse_depth
from learn.networks.depth_decoder import Conv3x3
from learn.networks.fusion_backbone import FEATURE_CHANNELS, FusionBackbone


class S2D(DepthNet):
    """``forward(image (B, 3, H, W) in [0, 1], sparse_depth (B, 1, H, W) metres) -> [disp (B, 1, H, W)]``."""

    name = "s2d"
    display_name = "S2D"
    default_layers = 34
    takes_prior = True

    def __init__(self, num_layers: int = 34, min_depth: float = 0.1, max_depth: float = 100.0,
                 lidar_channels: int = 1) -> None:
        super().__init__(min_depth, max_depth)
        self.lidar_channels = lidar_channels
        self.backbone = FusionBackbone(num_layers, lidar_channels)
        self.head = Conv3x3(FEATURE_CHANNELS, 1)
        self.start_at_the_middle_depth()

    def disparity_heads(self) -> list[nn.Module]:
        return [self.head]

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        features = self.backbone(normalise_image(image), sparse_to_inverse_depth(sparse_depth))
        return [disparity_head(self.head, features)]
