"""A LiDAR network that starts from what interpolation knows (docs/training.md).

The network is fed, beside the image, its LiDAR as two channels: the returns (metres, 0 = none) and
their classical completion, the prior (:mod:`geoservice.depth.completion`, dense metres). With a bound
b > 0 its sigmoid output d in [0, 1] is a correction of the prior in log depth:

    depth = prior * exp(b * (2 d - 1)),    |log(depth / prior)| <= b,

so the network can never do worse than the prior by more than a factor e^b anywhere, and starts
at the prior (its output heads start with no bias and small weights: d ~ 0.5). With b = 0 the prior is only an input
and the network predicts the depth itself, as every other network does (the ablation "prior without
correction bound"). Either way ``forward`` returns disparities of the network's depth range, the
contract of :mod:`learn.networks.base`, so losses, inference and export see no difference.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from learn.networks.base import DepthNet

# The output convolutions of the heads start at this fraction of their initial weights, and no bias: the
# correction starts within ~2 % of the prior. Zeroed weights (an exact start) pass no gradient to the
# rest of the network, and the heads' own gradients, the correlation of random features with the
# residual, average out: after 239 steps on the real drives their weights were still ~6e-5 and the
# validation AbsRel had not moved in its sixth digit.
HEAD_WEIGHT_SCALE = 0.1


def prior_at(prior: Tensor, size: tuple[int, int]) -> Tensor:
    """(B, 1, H, W) metres -> (B, 1, h, w) metres: the prior averaged in inverse depth over each
    output pixel (area), so a far background does not outweigh a near edge."""
    if tuple(prior.shape[-2:]) == tuple(size):
        return prior
    inverse = F.interpolate(1.0 / prior, size=size, mode="area")
    return 1.0 / inverse


class PriorCorrection(DepthNet):
    """``inner``: a LiDAR network built with ``lidar_channels=2``; ``bound``: b above, in log depth
    (0.5: at most x1.65 or /1.65 of the prior; 0: not bounded)."""

    def __init__(self, inner: DepthNet, bound: float) -> None:
        super().__init__(inner.min_depth, inner.max_depth)
        self.display_name = f"{inner.display_name} with a prior"
        self.lidar_channels = 2
        if bound < 0:
            raise ValueError(f"prior_bound must be >= 0, got {bound}")
        self.inner = inner
        self.bound = float(bound)
        self.output_weights = inner.output_weights
        if self.bound > 0:
            for head in inner.disparity_heads():
                output = [m for m in head.modules() if isinstance(m, nn.Conv2d)][-1]
                with torch.no_grad():
                    output.weight.mul_(HEAD_WEIGHT_SCALE)
                    output.bias.zero_()

    def disparity_heads(self) -> list[nn.Module]:
        return self.inner.disparity_heads()

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        """image (B, 3, H, W) in [0, 1]; sparse_depth (B, 2, H, W) metres: the returns (0 = none) and
        the prior (dense; 0 where there is none, which is then the network's start depth)."""
        lidar = sparse_depth
        disps = self.inner(image, lidar, K)
        if self.bound == 0:
            return disps
        prior = lidar[:, 1:].float()
        prior = torch.where(prior > 0, prior, torch.full_like(prior, self.start_depth()))
        out = []
        for d in disps:
            correction = self.bound * (2.0 * d.float() - 1.0)
            out.append(self.disp(prior_at(prior, d.shape[-2:]) * torch.exp(correction)))
        return out
