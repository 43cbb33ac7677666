"""The LiDARTouch training objective, assembled once from the loss config: one function per term.

Per output of the network (a decoder scale, or one of several full-resolution outputs; each
disparity upsampled to the training resolution first, as Monodepth2 does), the loss is a data term
plus the edge-aware smoothness, averaged over the outputs (weighted, for a network that says so);
the IMU term of a pose network is added once per batch:

- data term, one of: :func:`supervised_term` (|D - ground truth|, the Lgt upper bound),
  :func:`photometric_term` (camera only), :func:`lidar_term` (the LiDAR naive / masked / hinted
  modes of paper eqs. 4-6, which decide where the photometric error counts);
- :func:`smoothness_term`, weighted and divided by 2^scale;
- :func:`imu_term` on the pose network's translations.

The photometric error map (minimum over the sources, auto-masked) is computed once per scale and
shared by the terms that read it. Sources without a usable pose are left out of the minimum (their
error is set above any real one); a pixel with no usable source at all drops out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import Tensor

from learn.config import LossConfig
from learn.data.batch import Batch
from learn.losses.imu import imu_loss
from learn.losses.lidar import dilate_sparse, lidar_loss, masked_mean
from learn.losses.photometric import automask, min_over_sources, photometric_error
from learn.losses.smoothness import smoothness_loss
from learn.warping import warp

# Larger than any photometric error (which lies in [0, 1]): a source without a pose never wins the minimum.
NO_SOURCE = 10.0

Parts = dict[str, Tensor]


@dataclass(frozen=True)
class PoseInputs:
    """The poses of a batch as the losses use them.

    T: (B, S, 4, 4) target camera -> source camera, metres, for warping (None: no photometric term);
    valid: (B, S) bool, the sources that have a usable pose; translation: (B, S, 3) the pose
    network's translations, which the IMU term supervises (None without a pose network).
    """

    T: Tensor | None
    valid: Tensor
    translation: Tensor | None = None


@dataclass
class ObjectiveResult:
    """loss: the scalar to minimise; parts: its logged parts, detached 0-dim tensors on the loss's device
    (read them with :func:`read_values`: one transfer for all, where a float() each would wait for the
    device once per part per scale); depth: (B, 1, H, W) full-resolution depth of scale 0, metres."""

    loss: Tensor
    parts: dict[str, Tensor] = field(default_factory=dict)
    depth: Tensor | None = None

    def read(self) -> dict[str, float]:
        return read_values(self.parts)


def read_values(values: dict[str, Tensor | float]) -> dict[str, float]:
    """The values as floats, the tensors among them copied to the host at once."""
    tensors = [k for k, v in values.items() if isinstance(v, Tensor)]
    out = {k: float(v) for k, v in values.items() if not isinstance(v, Tensor)}
    if tensors:
        device = values[tensors[0]].device
        stacked = torch.stack([values[k].detach().float().reshape(()).to(device) for k in tensors]).tolist()
        out.update(zip(tensors, stacked, strict=True))
    return out


@dataclass(frozen=True)
class PhotoMap:
    """error: (B, 1, H, W) minimum photometric error over the sources (0 outside ``mask``); mask:
    (B, 1, H, W) bool, the pixels with a usable source that warping explains (auto-masking)."""

    error: Tensor
    mask: Tensor


def unless_posed(error: Tensor, valid: Tensor) -> Tensor:
    """A (B, 1, H, W) error map of one source, set to :data:`NO_SOURCE` in the samples where that
    source has no usable pose ((B,) ``valid`` False), so it never wins a minimum."""
    return torch.where(valid.view(-1, 1, 1, 1), error, torch.full_like(error, NO_SOURCE))


def uses_photometric(cfg: LossConfig, poses: PoseInputs) -> bool:
    """Whether the photometric error enters the loss: asked for, poses to warp with, not the
    ground-truth-supervised upper bound."""
    return cfg.photometric and poses.T is not None and not cfg.supervised_gt


def warped_errors(depth: Tensor, batch: Batch, poses: PoseInputs, alpha: float) -> Tensor:
    """(B, S, H, W) photometric error of every source warped into the target with ``depth``."""
    errors = []
    for j in range(poses.T.shape[1]):
        warped, _ = warp(batch.sources[:, j], depth, poses.T[:, j], batch.K)
        errors.append(unless_posed(photometric_error(warped, batch.image, alpha), poses.valid[:, j]))
    return torch.cat(errors, dim=1)


@dataclass
class ScaleInputs:
    """What the terms of one scale read: the batch, its poses, the LiDAR supervision, the auto-mask's
    identity error, and this scale's disparity and depth."""

    cfg: LossConfig
    batch: Batch
    poses: PoseInputs
    supervision: Tensor            # (B, 1, H, W) LiDAR depth, dilated when the config says so
    identity: Tensor | None        # (B, 1, H, W) minimum error of the unwarped sources (auto-masking)
    scale: int                     # s where the disparity is 1 / 2^s of the training resolution
    disp: Tensor                   # (B, 1, H / 2^s, W / 2^s) sigmoid disparity of this scale
    depth: Tensor                  # (B, 1, H, W) metres, upsampled

    @cached_property
    def photo(self) -> PhotoMap:
        """The photometric error map of this scale (all zero, no pixel, without a photometric term)."""
        if not uses_photometric(self.cfg, self.poses):
            return PhotoMap(torch.zeros_like(self.depth), torch.zeros_like(self.depth, dtype=torch.bool))
        error = warped_errors(self.depth, self.batch, self.poses, self.cfg.ssim_alpha).min(dim=1, keepdim=True).values
        mask = error < NO_SOURCE
        if self.identity is not None:
            mask &= automask(error, self.identity)
        return PhotoMap(torch.where(mask, error, torch.zeros_like(error)), mask)


Term = Callable[[ScaleInputs], tuple[Tensor, Parts]]


def supervised_term(x: ScaleInputs) -> tuple[Tensor, Parts]:
    """Mean |D - ground truth| over the pixels with ground truth (Lgt)."""
    gt = x.batch.gt_train
    term = masked_mean((x.depth - gt).abs(), gt > 0)
    return term, {"supervised": term.detach()}


def photometric_term(x: ScaleInputs) -> tuple[Tensor, Parts]:
    """Mean photometric error over the auto-masked pixels (no LiDAR term)."""
    photo = x.photo
    term = masked_mean(photo.error, photo.mask)
    return term, {"photometric": term.detach(), "automask_fraction": photo.mask.float().mean()}


def lidar_term(x: ScaleInputs) -> tuple[Tensor, Parts]:
    """The LiDAR term in ``cfg.lidar`` mode (naive, masked, hinted) with the photometric term it
    combines with (paper eqs. 4-6)."""
    cfg, photo = x.cfg, x.photo
    hint = None
    if cfg.lidar == "hinted":
        # The photometric error with the LiDAR depth in place of the prediction where there is one.
        hinted_depth = torch.where(x.supervision > 0, x.supervision, x.depth.detach())
        hint = warped_errors(hinted_depth, x.batch, x.poses, cfg.ssim_alpha).min(dim=1, keepdim=True).values
    term, parts = lidar_loss(cfg.lidar, x.depth, x.supervision, photo.error, photo.mask, hint, cfg.lidar_space,
                             cfg.lidar_weight)
    return term, {**parts, "automask_fraction": photo.mask.float().mean()}


def smoothness_term(x: ScaleInputs) -> tuple[Tensor, Parts]:
    """Edge-aware smoothness of this scale's disparity, weighted by ``cfg.smoothness`` / 2^scale."""
    image = x.batch.image
    if x.scale:
        image = F.interpolate(image, size=x.disp.shape[-2:], mode="area")
    smooth = smoothness_loss(x.disp, image)
    return x.cfg.smoothness * smooth / (2 ** x.scale), {"smoothness": smooth.detach()}


def imu_term(cfg: LossConfig, batch: Batch, poses: PoseInputs) -> tuple[Tensor, Parts]:
    """| |t_pose network| - |t_OXTS| | over the sources with OXTS, weighted by ``cfg.imu``."""
    t = poses.translation
    imu = imu_loss(t.reshape(-1, 3), batch.imu_translation.reshape(-1), batch.imu_valid.reshape(-1))
    return cfg.imu * imu, {"imu": imu.detach(),
                           "pose_translation": t.detach().norm(dim=-1).mean() if t.shape[1] else imu.new_zeros(())}


def data_term(cfg: LossConfig) -> Term:
    """The data term the config asks for."""
    if cfg.supervised_gt:
        return supervised_term
    if cfg.lidar == "none":
        return photometric_term
    return lidar_term


def scale_of(disp: Tensor, size: tuple[int, int]) -> int:
    """s such that ``disp`` is 1 / 2^s of the training ``size``: a multi-scale decoder's scale index, 0 for
    every output of a network whose outputs are all at full resolution (ACMNet's three)."""
    return round(math.log2(size[0] / disp.shape[-2]))


def _upsample(disp: Tensor, size: tuple[int, int]) -> Tensor:
    return disp if disp.shape[-2:] == size else F.interpolate(disp, size=size, mode="bilinear", align_corners=False)


class Objective:
    """The loss of a batch for one :class:`LossConfig`: ``Objective(cfg)(disps, depth_of, batch, poses)``.

    disps: the network's sigmoid disparities, one per decoder scale (B, 1, H/2^s, W/2^s) or per output
    at full resolution (the first one the prediction; at most ``cfg.scales`` are used), weighted by
    ``weights`` (the network's ``output_weights``; None: the mean); depth_of: disparity ->
    metres (the network's ``depth``); batch: a collated :class:`Batch`; poses: :class:`PoseInputs`.
    """

    def __init__(self, cfg: LossConfig) -> None:
        self.cfg = cfg
        self.terms: list[Term] = [data_term(cfg)] + ([smoothness_term] if cfg.smoothness > 0 else [])

    def _context(self, batch: Batch, poses: PoseInputs) -> tuple[Tensor, Tensor | None]:
        """The LiDAR supervision and the auto-mask's identity error, the same at every scale."""
        cfg = self.cfg
        # A ring held out of the network's input still supervises it.
        sparse = batch.sparse_depth if batch.lidar_target is None else batch.lidar_target
        supervision = (dilate_sparse(sparse, cfg.lidar_dilation, cfg.lidar_dilation_iterations)
                       if cfg.lidar_dilation > 0 else sparse)
        identity = None
        if cfg.automask and uses_photometric(cfg, poses):
            errors = [photometric_error(batch.sources[:, j], batch.image, cfg.ssim_alpha)
                      for j in range(poses.T.shape[1])]
            identity = min_over_sources([unless_posed(e, poses.valid[:, j]) for j, e in enumerate(errors)])
        return supervision, identity

    def __call__(self, disps: list[Tensor], depth_of: Callable[[Tensor], Tensor], batch: Batch,
                 poses: PoseInputs, weights: Sequence[float] | None = None) -> ObjectiveResult:
        cfg = self.cfg
        size = tuple(batch.image.shape[-2:])
        supervision, identity = self._context(batch, poses)
        n = min(cfg.scales, len(disps))
        w = [1.0] * n if weights is None else [float(v) for v in weights[:n]]
        total_weight = sum(w)
        total = torch.zeros((), device=batch.sparse_depth.device)
        sums: dict[str, Tensor] = {}
        depth0 = None
        for s in range(n):
            depth = depth_of(_upsample(disps[s], size))
            depth0 = depth if s == 0 else depth0
            x = ScaleInputs(cfg, batch, poses, supervision, identity, scale_of(disps[s], size), disps[s], depth)
            term = None
            for fn in self.terms:
                value, parts = fn(x)
                term = value if term is None else term + value
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + w[s] * v.detach().float()
            total = total + w[s] * term
        total = total / total_weight
        out = {k: v / total_weight for k, v in sums.items()}
        if cfg.imu > 0 and poses.translation is not None:
            imu, parts = imu_term(cfg, batch, poses)
            total = total + imu
            out.update(parts)
        out["loss"] = total.detach()
        return ObjectiveResult(total, out, depth0)
