"""Monodepth2 multi-scale depth decoder: sigmoid disparities at 4 scales from 5 encoder feature maps."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from learn.networks.base import at_least_fp32, disparity_head

DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4


class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution (reflection avoids the dark border zero padding paints into depth).

    The padding runs in its input's dtype: CPU autocast lists reflection_pad2d among the fp32 ops, so
    under bf16 autocast it would cast every bf16 map to fp32 and the conv cast it back (a quarter of
    Monodepth2-L's bf16 forward at 192x640 went to those copies).
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)

    def forward(self, x: Tensor) -> Tensor:
        with torch.autocast(x.device.type, enabled=False):
            x = self.pad(x)
        return self.conv(x)


class ConvBlock(nn.Module):
    """Conv3x3 followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.act = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv(x))


class DepthDecoder(nn.Module):
    """U-Net style decoder with skip connections, one sigmoid disparity head per scale.

    ``num_ch_enc``: channels of the 5 encoder maps (strides 2 .. 32).
    ``forward(features) -> [disp_0 .. disp_3]``, disp_s of shape (B, 1, H / 2^s, W / 2^s) in (0, 1), where
    (H, W) is twice the size of features[0]. Level i of the decoder upsamples to stride 2^i, so scale s is
    the output of level s.

    In training the decoder computes in fp32, under autocast too (the encoders run in bf16 there):
    with the decoder in bf16, LiDARTouch-Monodepth2-L stopped learning on the real drive (median
    disparity at the LiDAR pixels stuck at 0.24 over 30 steps, a test AbsRel of 0.97 after 200 steps,
    against 0.23 in fp32); with it in fp32, bf16 training follows the fp32 run. Inference may set
    ``fp32_under_autocast = False`` (the predictions differ from fp32 by a fraction of a percent:
    bench/inference.py).
    """

    fp32_under_autocast: bool = True

    def __init__(self, num_ch_enc: list[int] | tuple[int, ...]) -> None:
        super().__init__()
        if len(num_ch_enc) != 5:
            raise ValueError(f"expected 5 encoder channel counts, got {len(num_ch_enc)}")
        self.num_ch_enc = list(num_ch_enc)
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):
            c_in = self.num_ch_enc[-1] if i == 4 else DECODER_CHANNELS[i + 1]
            self.upconv0.append(ConvBlock(c_in, DECODER_CHANNELS[i]))
            c_skip = self.num_ch_enc[i - 1] if i > 0 else 0
            self.upconv1.append(ConvBlock(DECODER_CHANNELS[i] + c_skip, DECODER_CHANNELS[i]))
        self.dispconv = nn.ModuleList(Conv3x3(DECODER_CHANNELS[s], 1) for s in range(NUM_SCALES))

    def forward(self, features: list[Tensor]) -> list[Tensor]:
        if not self.fp32_under_autocast:
            return self._decode(features)
        with torch.autocast(features[-1].device.type, enabled=False):
            return self._decode([at_least_fp32(f) for f in features])

    def _decode(self, features: list[Tensor]) -> list[Tensor]:
        x = features[-1]
        disps: dict[int, Tensor] = {}
        for i in range(4, -1, -1):
            x = self.upconv0[i](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.upconv1[i](x)
            if i < NUM_SCALES:
                disps[i] = disparity_head(self.dispconv[i], x)
        return [disps[s] for s in range(NUM_SCALES)]
