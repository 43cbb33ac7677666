"""LiDARTouch-ACMNet: Zhao et al.'s adaptive context-aware multi-modal network, in plain torch ops.

Two branches, one on the sparse depth (inverse depth) and one on the image, each an encoder down to
1/8 and a decoder back to full resolution. At 1/2, 1/4 and 1/8 the sparse points of that scale (the
max-pooled sparse depth, back-projected from the pixel each return came from) form a k-nearest-
neighbour graph (k = 6, :mod:`learn.networks.graph`); two co-attention guided graph propagation
blocks per scale let every point attend over its neighbours in both modalities (attention from the
feature differences of both branches and the 3D offsets), scatter the result back into the dense
maps and add it through a residual conv. The decoders meet in symmetric gated fusions at every
level. Three outputs, all full resolution: the fused prediction (first), the depth branch and the
image branch; training supervises all three with the original's weights 1, 0.5, 0.5.

The back-projection uses each sample's own intrinsics K (at the input size, flips included), so the
neighbourhoods are those of the scene in metres whatever the camera. The graphs depend on the sparse
depth and K only: training builds them in the data pipeline (:mod:`learn.data.point_graphs`, a k-d
tree per sample) and passes them in; given none, the network builds the same graphs itself
(:mod:`learn.networks.graph`, torch only, as inference and an exported model do).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from learn.networks.base import (
    DepthNet,
    conv_bn_relu,
    disparity_head,
    normalise_image,
    sparse_to_inverse_depth,
)
from learn.networks.depth_decoder import Conv3x3
from learn.networks.graph import PointGraph, point_graph
from learn.networks.resnet import BasicBlock, init_resnet_weights

CHANNELS = 64
STEM_CHANNELS = 32
K_NEIGHBOURS = 6
STRIDES = (2, 4, 8)
BLOCKS_PER_SCALE = 2
# Logit of a missing neighbour: finite (no NaN in a softmax over no neighbour at all), far below any real one.
NO_NEIGHBOUR = -1e4


def gather_points(x: Tensor, cells: Tensor) -> Tensor:
    """(B, C, h, w) map -> (M, C) features at the flat (B, h, w) ``cells``."""
    return x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])[cells]


def scatter_points(values: Tensor, cells: Tensor, like: Tensor) -> Tensor:
    """(M, C) point values written into a zero map shaped like ``like`` (B, C, h, w) at ``cells``."""
    b, c, h, w = like.shape
    dense = values.new_zeros(b * h * w, c).index_copy(0, cells, values)
    return dense.view(b, h, w, c).permute(0, 3, 1, 2)


class CoAttentionPropagation(nn.Module):
    """One co-attention guided graph propagation block on a depth and an image feature map of C channels.

    For point i with neighbours j: attention over j from [f_d(j) - f_d(i), f_rgb(j) - f_rgb(i),
    pos(p_j - p_i)] (one score MLP per branch, each reading both modalities), messages
    value(f(j)) + pos(p_j - p_i), the aggregate scattered to the point's cell and added to the
    branch through a residual conv.
    """

    def __init__(self, channels: int = CHANNELS) -> None:
        super().__init__()
        c = channels
        self.pos = nn.Sequential(nn.Linear(3, c), nn.ReLU(inplace=True), nn.Linear(c, c))
        # No bias on the last layer: a softmax ignores a constant added to every logit.
        self.score = nn.ModuleList(
            nn.Sequential(nn.Linear(3 * c, c), nn.ReLU(inplace=True), nn.Linear(c, 1, bias=False)) for _ in range(2))
        self.value = nn.ModuleList(nn.Linear(c, c) for _ in range(2))
        self.merge = nn.ModuleList(conv_bn_relu(2 * c, c) for _ in range(2))

    def forward(self, depth: Tensor, image: Tensor, graph: PointGraph) -> tuple[Tensor, Tensor]:
        feats = [gather_points(depth, graph.cells), gather_points(image, graph.cells)]       # (M, C) each
        neigh = [f[graph.neighbours] for f in feats]                                          # (M, k, C)
        diffs = [n - f[:, None] for n, f in zip(neigh, feats, strict=True)]
        pos = self.pos(graph.offsets.to(feats[0].dtype))
        out = []
        for b, x in enumerate((depth, image)):
            # The branch's own difference first: the two score MLPs see the same inputs in their own order.
            logits = self.score[b](torch.cat([diffs[b], diffs[1 - b], pos], dim=-1)).squeeze(-1)
            weights = torch.softmax(logits.masked_fill(~graph.valid, NO_NEIGHBOUR), dim=1) * graph.valid
            message = (weights.unsqueeze(-1).to(pos.dtype) * (self.value[b](neigh[b]) + pos)).sum(dim=1)
            dense = scatter_points(message.to(x.dtype), graph.cells, x)
            out.append(x + self.merge[b](torch.cat([x, dense], dim=1)))
        return out[0], out[1]


class GatedFusion(nn.Module):
    """Symmetric gated fusion: each branch takes in the other through a gate computed from both."""

    def __init__(self, channels: int = CHANNELS) -> None:
        super().__init__()
        self.gates = nn.ModuleList(nn.Conv2d(2 * channels, channels, 3, padding=1) for _ in range(2))

    def forward(self, depth: Tensor, image: Tensor) -> tuple[Tensor, Tensor]:
        g_depth = torch.sigmoid(self.gates[0](torch.cat([depth, image], dim=1)))
        g_image = torch.sigmoid(self.gates[1](torch.cat([image, depth], dim=1)))
        return depth + g_depth * image, image + g_image * depth


def encoder_stage(in_channels: int, channels: int) -> nn.Sequential:
    """Stride-2 conv and two residual blocks."""
    return nn.Sequential(conv_bn_relu(in_channels, channels, stride=2), BasicBlock(channels, channels),
                         BasicBlock(channels, channels))


class ACMNet(DepthNet):
    """``forward(image (B, 3, H, W) in [0, 1], sparse_depth (B, 1, H, W) metres, K (B, 3, 3) px[, graphs])
    -> [fused, depth branch, image branch]``, each a (B, 1, H, W) disparity. ``graphs``: the
    :class:`PointGraph` of each of :data:`STRIDES` for these inputs (built by the data pipeline), or None
    to build them here."""

    name = "acmnet"
    display_name = "ACMNet"
    takes_intrinsics = True
    layer_choices = ()
    default_layers = None
    output_weights = (1.0, 0.5, 0.5)
    graph_strides = STRIDES
    graph_k = K_NEIGHBOURS

    def __init__(self, min_depth: float = 0.1, max_depth: float = 100.0, channels: int = CHANNELS) -> None:
        super().__init__(min_depth, max_depth)
        c = channels
        self.stems = nn.ModuleList([conv_bn_relu(1, STEM_CHANNELS), conv_bn_relu(3, STEM_CHANNELS)])
        ins = (STEM_CHANNELS, c, c)
        self.encoders = nn.ModuleList(nn.ModuleList(encoder_stage(i, c) for i in ins) for _ in range(2))
        self.propagation = nn.ModuleList(nn.ModuleList(CoAttentionPropagation(c) for _ in range(BLOCKS_PER_SCALE))
                                         for _ in STRIDES)
        # Decoder levels 1/4, 1/2, 1: upsampled features + the encoder skip of that level.
        skips = (c, c, STEM_CHANNELS)
        self.decoders = nn.ModuleList(nn.ModuleList(nn.Sequential(conv_bn_relu(c + s, c), BasicBlock(c, c),
                                                                  BasicBlock(c, c))
                                                    for s in skips) for _ in range(2))
        self.fusions = nn.ModuleList(GatedFusion(c) for _ in range(len(skips) + 1))
        self.fused_head = nn.Sequential(conv_bn_relu(2 * c, c), Conv3x3(c, 1))
        self.branch_heads = nn.ModuleList(Conv3x3(c, 1) for _ in range(2))
        # He initialisation for the convolutions that a batch norm follows. The gates and the disparity
        # heads keep PyTorch's default, as every other network's heads do: He-initialised, a 3x3 head on
        # 64 channels starts with logits of ~10 (measured: median disparity 0.95, many exactly 0 or 1), in
        # a sigmoid that passes no gradient there, and short trainings did not get near the LiDAR.
        for body in (self.stems, self.encoders, self.propagation, self.decoders, self.fused_head[0]):
            init_resnet_weights(body)
        self.start_at_the_middle_depth()

    def disparity_heads(self) -> list[nn.Module]:
        return [self.fused_head, *self.branch_heads]

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None, K: Tensor | None = None,
                graphs: list[PointGraph] | None = None) -> list[Tensor]:
        self.check_inputs(image, sparse_depth, K)
        if graphs is None:
            with torch.no_grad():
                graphs = [point_graph(sparse_depth.float(), K.float(), s, self.graph_k) for s in STRIDES]
        elif len(graphs) != len(STRIDES) or any(g.neighbours.shape[1] != self.graph_k for g in graphs):
            raise ValueError(f"ACMNet reads one point graph of {self.graph_k} neighbours per stride {STRIDES}")
        x = [self.stems[0](sparse_to_inverse_depth(sparse_depth)), self.stems[1](normalise_image(image))]
        skips = [list(x)]
        for level, graph in enumerate(graphs):
            x = [self.encoders[br][level](x[br]) for br in range(2)]
            for block in self.propagation[level]:
                x = list(block(x[0], x[1], graph))
            skips.append(list(x))
        x = list(self.fusions[0](*x))
        for level, skip in enumerate(reversed(skips[:-1])):
            x = [self.decoders[br][level](torch.cat([F.interpolate(x[br], scale_factor=2.0, mode="bilinear",
                                                                   align_corners=False), skip[br]], dim=1))
                 for br in range(2)]
            x = list(self.fusions[level + 1](*x))
        fused = disparity_head(self.fused_head, torch.cat(x, dim=1))
        return [fused] + [disparity_head(head, f) for head, f in zip(self.branch_heads, x, strict=True)]
