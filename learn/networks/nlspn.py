"""LiDARTouch-NLSPN: Park et al.'s non-local spatial propagation, with nothing compiled.

The early-fusion backbone of :mod:`learn.networks.fusion_backbone` feeds three heads: an initial depth
(sigmoid disparity in the depth range), a guidance map (per pixel, 2 x 8 offsets in pixels and 8
affinity logits) and a confidence in (0, 1). The initial depth is then refined by 18 propagation steps
over 8 learned neighbours per pixel; the neighbours, their confidence-weighted affinities and the
sampling grid are computed once per forward and reused by every step.

Affinities follow NLSPN's tanh-gamma normalisation: a_k = tanh(logit_k) / gamma (gamma learnable,
initialised to 0.5 x the number of neighbours), times the confidence at the neighbour (sampled where
the neighbour is, offset included: the original misses the base offset, its issue #46), scaled so that
sum_k |a_k| <= 1; the pixel keeps 1 - sum_k a_k of itself. The modulated deformable sampling of
the original (a DCNv2 CUDA kernel) is a bilinear ``grid_sample`` with zeros outside the image.
The propagation runs on depth in metres, as in the original; the output is given back as the
equivalent disparity (the depth clamped to the network's range first).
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
from learn.networks.fusion_backbone import FEATURE_CHANNELS, FusionBackbone

NEIGHBOURS = 8
ITERATIONS = 18
GAMMA_INIT = 0.5 * NEIGHBOURS
# Initial affinity logits: tanh(0.5) / 4 = 0.12 per neighbour (times the confidence), small weights.
AFFINITY_BIAS_INIT = 0.5
AFFINITY_WEIGHT_STD = 1e-3
# The 3x3 window without its centre, (dy, dx) in pixels: where the neighbours sit before their offsets.
BASE_OFFSETS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))


def sampling_grid(offsets: Tensor) -> Tensor:
    """``grid_sample`` coordinates of the neighbours of every pixel.

    offsets: (B, 2 * N, H, W), pixels, (dy, dx) per neighbour, added to :data:`BASE_OFFSETS` (N = 8).
    Returns (B, N * H, W, 2) normalised (x, y) coordinates, align_corners=True (-1 and 1 are the
    centres of the first and last pixels).
    """
    b, two_n, h, w = offsets.shape
    n = two_n // 2
    base = torch.tensor(BASE_OFFSETS[:n], dtype=offsets.dtype, device=offsets.device)        # (N, 2) dy, dx
    ys = torch.arange(h, dtype=offsets.dtype, device=offsets.device).view(1, 1, h, 1)
    xs = torch.arange(w, dtype=offsets.dtype, device=offsets.device).view(1, 1, 1, w)
    off = offsets.view(b, n, 2, h, w)
    y = ys + base[:, 0].view(1, n, 1, 1) + off[:, :, 0]
    x = xs + base[:, 1].view(1, n, 1, 1) + off[:, :, 1]
    gx = 2.0 * x / max(w - 1, 1) - 1.0
    gy = 2.0 * y / max(h - 1, 1) - 1.0
    return torch.stack([gx, gy], dim=-1).view(b, n * h, w, 2)


def sample_neighbours(x: Tensor, grid: Tensor) -> Tensor:
    """(B, C, H, W) map bilinearly sampled at the grid of :func:`sampling_grid`, zeros outside the
    image: (B, C, N, H, W)."""
    b, c, h, w = x.shape
    n = grid.shape[1] // h
    sampled = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return sampled.view(b, c, n, h, w)


def normalise_affinity(logits: Tensor, confidence: Tensor, gamma: Tensor) -> Tensor:
    """(B, N, H, W) affinities: tanh(logits) / gamma times the (B, N, H, W) neighbour confidence,
    divided by sum_k |a_k| where that exceeds 1."""
    a = torch.tanh(logits) / gamma * confidence
    total = a.abs().sum(dim=1, keepdim=True)
    return a / total.clamp_min(1.0)


def propagate(depth: Tensor, affinity: Tensor, grid: Tensor, iterations: int = ITERATIONS) -> Tensor:
    """``iterations`` steps of d <- sum_k a_k d(neighbour k) + (1 - sum_k a_k) d.

    depth: (B, 1, H, W); affinity: (B, N, H, W) (see :func:`normalise_affinity`); grid: (B, N * H, W, 2)
    from :func:`sampling_grid`. Returns (B, 1, H, W).
    """
    centre = 1.0 - affinity.sum(dim=1, keepdim=True)
    for _ in range(iterations):
        neighbours = sample_neighbours(depth, grid)[:, 0]                # (B, N, H, W)
        depth = (affinity * neighbours).sum(dim=1, keepdim=True) + centre * depth
    return depth


def head(out_channels: int) -> nn.Sequential:
    return nn.Sequential(conv_bn_relu(FEATURE_CHANNELS, 64), Conv3x3(64, out_channels))


class NLSPN(DepthNet):
    """``forward(image (B, 3, H, W) in [0, 1], sparse_depth (B, 1, H, W) metres) -> [disp (B, 1, H, W)]``."""

    name = "nlspn"
    display_name = "NLSPN"
    default_layers = 34

    def __init__(self, num_layers: int = 34, min_depth: float = 0.1, max_depth: float = 100.0,
                 iterations: int = ITERATIONS) -> None:
        super().__init__(min_depth, max_depth)
        self.iterations = iterations
        self.backbone = FusionBackbone(num_layers)
        self.init_head = head(1)
        self.guidance_head = head(3 * NEIGHBOURS)
        self.confidence_head = head(1)
        self.gamma = nn.Parameter(torch.tensor(GAMMA_INIT))
        # Affinities start positive: the first propagations are then a convex combination, a stable
        # diffusion. With default-initialised (random-sign) logits, a step can amplify the high
        # frequencies of the depth up to 3x (centre weight up to 2, neighbours negative), 18 steps
        # drive it out of the depth range, and its clamp leaves no gradient: on the real drive the
        # depth had not left its 0.2 m start after 40 steps (0.6 s per step) where it reached ~9 m
        # without propagation.
        logits = self.guidance_head[-1].conv
        nn.init.normal_(logits.weight[2 * NEIGHBOURS:], std=AFFINITY_WEIGHT_STD)
        nn.init.constant_(logits.bias[2 * NEIGHBOURS:], AFFINITY_BIAS_INIT)
        self.start_at_the_middle_depth()

    def disparity_heads(self) -> list[nn.Module]:
        return [self.init_head]

    def initial(self, image: Tensor, sparse_depth: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Initial depth (B, 1, H, W) metres, offsets (B, 16, H, W) px, affinity logits (B, 8, H, W)
        and confidence (B, 1, H, W) in (0, 1)."""
        features = self.backbone(normalise_image(image), sparse_to_inverse_depth(sparse_depth))
        depth0 = self.depth(disparity_head(self.init_head, features))
        guidance = self.guidance_head(features)
        offsets, logits = guidance[:, :2 * NEIGHBOURS], guidance[:, 2 * NEIGHBOURS:]
        return depth0, offsets, logits, torch.sigmoid(self.confidence_head(features))

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        depth0, offsets, logits, confidence = self.initial(image, sparse_depth)
        grid = sampling_grid(offsets.float())
        affinity = normalise_affinity(logits.float(), sample_neighbours(confidence.float(), grid)[:, 0],
                                      self.gamma)
        refined = propagate(depth0.float(), affinity, grid, self.iterations)
        return [self.disp(refined)]
