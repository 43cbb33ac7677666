"""Convolutions on the active pixels of a sparse map only: the dense equivalent of the Minkowski
sparse convolutions of PackNet-SAN, written with ordinary convolutions.

``MaskedConv2d(x, mask) = conv(x * mask) * mask``: inactive inputs contribute nothing, and outputs
exist only at the active sites (zero elsewhere, bias included), which is what a stride-1 sparse
convolution computes. A sparse stride-2 max-pool is a dense max-pool of the zero-filled map (values
are >= 0 after ReLU) with the mask max-pooled 2x2: a coarse cell is active where any of its four
fine cells is. A sparse batch norm takes its statistics over the active sites only
(:class:`MaskedBatchNorm2d`). Nothing is compiled, and nothing depends on the number of points.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def pooled_mask(mask: Tensor) -> Tensor:
    """(B, 1, H, W) {0, 1} mask -> (B, 1, H / 2, W / 2): active where any input of the 2x2 cell is."""
    return F.max_pool2d(mask, 2, 2)


class MaskedConv2d(nn.Conv2d):
    """A k x k conv (stride 1, same size) evaluated at the active sites only; see the module docstring."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        super().__init__(in_channels, out_channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:  # type: ignore[override]
        return super().forward(x * mask) * mask


class MaskedBatchNorm2d(nn.BatchNorm2d):
    """Batch norm whose statistics are those of the active sites (a Minkowski batch norm); inactive
    sites stay zero. ``forward(x (B, C, H, W), mask (B, 1, H, W))``; running statistics as
    :class:`torch.nn.BatchNorm2d` (momentum None: the cumulative average)."""

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:  # type: ignore[override]
        if self.training:
            xf, m = x.float(), mask.float()
            n = m.sum().clamp_min(1.0)
            mean = (xf * m).sum(dim=(0, 2, 3)) / n
            var = ((xf - mean.view(1, -1, 1, 1)) ** 2 * m).sum(dim=(0, 2, 3)) / n
            with torch.no_grad():
                self.num_batches_tracked += 1
                factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
                unbiased = var * (n / (n - 1).clamp_min(1.0))
                self.running_mean.mul_(1 - factor).add_(factor * mean)
                self.running_var.mul_(1 - factor).add_(factor * unbiased)
        else:
            mean, var = self.running_mean, self.running_var
        scale = self.weight / torch.sqrt(var + self.eps)
        shift = self.bias - mean * scale
        return (x * scale.view(1, -1, 1, 1).to(x.dtype) + shift.view(1, -1, 1, 1).to(x.dtype)) * mask


class MaskedConvBN(nn.Module):
    """Masked conv, masked batch norm, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = MaskedConv2d(in_channels, out_channels, kernel_size)
        self.bn = MaskedBatchNorm2d(out_channels)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        return F.relu(self.bn(self.conv(x, mask), mask))


class SparseStage(nn.Module):
    """One stage of the sparse auxiliary encoder (PackNet-SAN's): a sparse 3x3 stride-2 max-pool, then
    three parallel branches of 1, 2 and 3 masked conv + batch norm + ReLU, summed, batch norm, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            nn.ModuleList(MaskedConvBN(in_channels if i == 0 else out_channels, out_channels, kernel_size)
                          for i in range(depth))
            for depth in (1, 2, 3))
        self.bn = MaskedBatchNorm2d(out_channels)

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        mask = pooled_mask(mask)
        x = F.max_pool2d(x, 3, stride=2, padding=1) * mask
        total = 0
        for branch in self.branches:
            y = x
            for layer in branch:
                y = layer(y, mask)
            total = total + y
        return F.relu(self.bn(total, mask)), mask


class SparseEncoder(nn.Module):
    """Five :class:`SparseStage` s: ``forward(x (B, C_in, H, W), mask (B, 1, H, W))`` -> five maps at
    strides 2 .. 32 with ``channels`` channels, zero at the inactive sites."""

    def __init__(self, in_channels: int, channels: list[int] | tuple[int, ...],
                 kernels: tuple[int, ...] = (5, 5, 3, 3, 3)) -> None:
        super().__init__()
        ins = (in_channels, *channels[:-1])
        self.stages = nn.ModuleList(SparseStage(i, o, k) for i, o, k in zip(ins, channels, kernels, strict=True))

    def forward(self, x: Tensor, mask: Tensor) -> list[Tensor]:
        out = []
        for stage in self.stages:
            x, mask = stage(x, mask)
            out.append(x)
        return out
