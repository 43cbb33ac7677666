"""ResNet-18/34 encoders (BasicBlock), written for this project and trained from scratch.

The encoder returns five feature maps at strides 2, 4, 8, 16 and 32 of the input. With ``maxpool=False``
(the LiDAR branch of Monodepth2-L) the first block of ``layer1`` takes stride 2 instead, so the five maps
keep exactly the strides, and therefore the shapes, of an image encoder with the max-pool: the two
branches can be concatenated scale by scale.
"""

from __future__ import annotations

from torch import Tensor, nn

BLOCKS_PER_LAYER = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
LAYER_CHANNELS = (64, 128, 256, 512)


def check_num_layers(num_layers: int) -> None:
    """ValueError unless ``num_layers`` is a ResNet depth written here (18 or 34)."""
    if num_layers not in BLOCKS_PER_LAYER:
        raise ValueError(f"num_layers must be one of {sorted(BLOCKS_PER_LAYER)}, got {num_layers}")


class BasicBlock(nn.Module):
    """Two 3x3 conv + BN, identity (or 1x1 conv + BN projection) shortcut, ReLU after the sum."""

    expansion = 1

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def make_layer(in_channels: int, out_channels: int, blocks: int, stride: int) -> nn.Sequential:
    """A ResNet stage: ``blocks`` BasicBlocks, the first one with ``stride`` (and a projection if needed)."""
    layer = [BasicBlock(in_channels, out_channels, stride)]
    layer += [BasicBlock(out_channels, out_channels) for _ in range(blocks - 1)]
    return nn.Sequential(*layer)


def init_resnet_weights(module: nn.Module) -> None:
    """He initialisation of every conv, unit-scale zero-shift batch norms (ResNet's initialisation)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class ResNetEncoder(nn.Module):
    """ResNet-18 or -34 feature extractor.

    Args:
        num_layers: 18 or 34.
        in_channels: input channels (3 for an image, 6 for an image pair, 1 for LiDAR inverse depth).
        first_bn: batch norm after the first 7x7 conv. The LiDAR branch drops it: its input is mostly
            zeros (no return), and batch statistics dominated by empty pixels would wash out the few returns.
        maxpool: 3x3 stride-2 max-pool after the first conv. Without it ``layer1`` downsamples instead
            (see the module docstring), so output strides are 2, 4, 8, 16, 32 either way.

    ``forward(x (B, in_channels, H, W)) -> [f0 .. f4]``, f_i of shape (B, num_ch_enc[i], H / 2^(i+1),
    W / 2^(i+1)) (rounded up for sizes that are not multiples of 32).
    """

    def __init__(self, num_layers: int = 18, in_channels: int = 3, first_bn: bool = True, maxpool: bool = True) -> None:
        super().__init__()
        check_num_layers(num_layers)
        self.num_layers = num_layers
        self.in_channels = in_channels
        self.num_ch_enc: list[int] = [64, *LAYER_CHANNELS]
        # Without BN the first conv keeps no bias either: an empty LiDAR input then gives zero activations.
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1: nn.Module = nn.BatchNorm2d(64) if first_bn else nn.Identity()
        self.relu = nn.ReLU(inplace=True)
        self.maxpool: nn.Module = nn.MaxPool2d(3, stride=2, padding=1) if maxpool else nn.Identity()
        blocks = BLOCKS_PER_LAYER[num_layers]
        strides = (1 if maxpool else 2, 2, 2, 2)
        ins = (64, *LAYER_CHANNELS[:-1])
        self.layer1, self.layer2, self.layer3, self.layer4 = (
            make_layer(i, o, n, s) for i, o, n, s in zip(ins, LAYER_CHANNELS, blocks, strides, strict=True))
        init_resnet_weights(self)

    def forward(self, x: Tensor) -> list[Tensor]:
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]

