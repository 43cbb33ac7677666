"""Convolutions on the active pixels of a sparse map only: the dense equivalent of the Minkowski
sparse convolutions of PackNet-SAN, written with ordinary convolutions.

``MaskedConv2d(x, mask) = conv(x * mask) * mask``: inactive inputs contribute nothing, and outputs
exist only at the active sites (zero elsewhere, bias included), which is what a stride-1 sparse
convolution computes. A sparse stride-2 max-pool is a dense max-pool of the zero-filled map (values
are >= 0 after ReLU) with the mask max-pooled 2x2: a coarse cell is active where any of its four
fine cells is. Nothing is compiled, and nothing depends on the number of points.
"""

from __future__ import annotations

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


class SparseStage(nn.Module):
    """One stage of the sparse auxiliary encoder: a sparse 3x3 stride-2 max-pool, then three parallel
    branches of 1, 2 and 3 masked convs (each + ReLU) summed, and a ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            nn.ModuleList(MaskedConv2d(in_channels if i == 0 else out_channels, out_channels, kernel_size)
                          for i in range(depth))
            for depth in (1, 2, 3))

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        mask = pooled_mask(mask)
        x = F.max_pool2d(x, 3, stride=2, padding=1) * mask
        total = 0
        for branch in self.branches:
            y = x
            for conv in branch:
                y = F.relu(conv(y, mask))
            total = total + y
        return F.relu(total), mask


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
