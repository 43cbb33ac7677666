"""The LiDARTouch training objective of one batch: multi-scale photometric + LiDAR + smoothness (+ IMU).

Every decoder scale is upsampled to the training resolution before the losses (Monodepth2), the
photometric error is the per-pixel minimum over the sources with auto-masking, and the LiDAR term is
naive, masked or hinted (paper eqs. 4-6). Sources without a usable pose are left out of the minimum
(their error is set above any real one); a pixel with no usable source at all drops out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from learn.config import LossConfig
from learn.losses.imu import imu_loss
from learn.losses.lidar import dilate_sparse, lidar_loss, masked_mean
from learn.losses.photometric import automask, min_over_sources, photometric_error
from learn.losses.smoothness import smoothness_loss
from learn.warping import warp

# Larger than any photometric error (which lies in [0, 1]): a source without a pose never wins the minimum.
NO_SOURCE = 10.0


@dataclass
class Objective:
    loss: Tensor
    parts: dict[str, float] = field(default_factory=dict)
    depth: Tensor | None = None          # (B, 1, H, W) full-resolution depth of scale 0, metres


def _upsample(disp: Tensor, size: tuple[int, int]) -> Tensor:
    return disp if disp.shape[-2:] == size else F.interpolate(disp, size=size, mode="bilinear", align_corners=False)


def _photo_errors(depth: Tensor, batch: dict, T: Tensor, pose_valid: Tensor, alpha: float) -> Tensor:
    """(B, S, H, W) photometric error of every source warped with ``depth``."""
    errors = []
    for j in range(T.shape[1]):
        warped, _ = warp(batch["sources"][:, j], depth, T[:, j], batch["K"])
        e = photometric_error(warped, batch["image"], alpha)
        errors.append(torch.where(pose_valid[:, j].view(-1, 1, 1, 1), e, torch.full_like(e, NO_SOURCE)))
    return torch.cat(errors, dim=1)


def compute_objective(disps: list[Tensor], depth_of, batch: dict, T: Tensor | None, pose_valid: Tensor,
                      cfg: LossConfig, translation_pred: Tensor | None = None) -> Objective:
    """The loss of one batch.

    disps: the network's sigmoid disparities per scale, (B, 1, H/2^s, W/2^s); depth_of: disparity ->
    metres (the network's ``depth``); batch: a collated sample dict (see learn.data.dataset);
    T: (B, S, 4, 4) target -> source poses used for warping (None: no photometric term possible);
    pose_valid: (B, S) bool; translation_pred: (B, S, 3) pose-network translations for the IMU loss.
    """
    size = tuple(batch["image"].shape[-2:])
    sparse = batch["sparse_depth"]
    supervision = (dilate_sparse(sparse, cfg.lidar_dilation, cfg.lidar_dilation_iterations)
                   if cfg.lidar_dilation > 0 else sparse)
    use_photo = cfg.photometric and T is not None and not cfg.supervised_gt
    identity = None
    if use_photo and cfg.automask:
        idents = [photometric_error(batch["sources"][:, j], batch["image"], cfg.ssim_alpha)
                  for j in range(T.shape[1])]
        identity = min_over_sources([torch.where(pose_valid[:, j].view(-1, 1, 1, 1), e, torch.full_like(e, NO_SOURCE))
                                     for j, e in enumerate(idents)])
    total = torch.zeros((), device=sparse.device)
    sums: dict[str, float] = {}
    depth0 = None
    for s in range(min(cfg.scales, len(disps))):
        disp = _upsample(disps[s], size)
        depth = depth_of(disp)
        if s == 0:
            depth0 = depth
        parts: dict[str, Tensor] = {}
        if cfg.supervised_gt:
            gt = batch["gt_train"]
            term = masked_mean((depth - gt).abs(), gt > 0)
            parts["supervised"] = term.detach()
        else:
            if use_photo:
                errors = _photo_errors(depth, batch, T, pose_valid, cfg.ssim_alpha)
                photo = errors.min(dim=1, keepdim=True).values
                mask = photo < NO_SOURCE
                if identity is not None:
                    mask &= automask(photo, identity)
                photo = torch.where(mask, photo, torch.zeros_like(photo))
            else:
                photo = torch.zeros_like(depth)
                mask = torch.zeros_like(depth, dtype=torch.bool)
            if cfg.lidar == "none":
                term = masked_mean(photo, mask)
                parts["photometric"] = term.detach()
            else:
                hint = None
                if cfg.lidar == "hinted":
                    hinted_depth = torch.where(supervision > 0, supervision, depth.detach())
                    hint = _photo_errors(hinted_depth, batch, T, pose_valid, cfg.ssim_alpha)
                    hint = hint.min(dim=1, keepdim=True).values
                term, lparts = lidar_loss(cfg.lidar, depth, supervision, photo, mask, hint, cfg.lidar_space,
                                          cfg.lidar_weight)
                parts.update(lparts)
            parts["automask_fraction"] = mask.float().mean()
        if cfg.smoothness > 0:
            image_s = F.interpolate(batch["image"], size=disps[s].shape[-2:], mode="area") if s else batch["image"]
            smooth = smoothness_loss(disps[s], image_s)
            term = term + cfg.smoothness * smooth / (2 ** s)
            parts["smoothness"] = smooth.detach()
        total = total + term
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + float(v)
    n = min(cfg.scales, len(disps))
    total = total / n
    out = {k: v / n for k, v in sums.items()}
    if cfg.imu > 0 and translation_pred is not None:
        S = translation_pred.shape[1]
        imu = imu_loss(translation_pred.reshape(-1, 3), batch["imu_translation"].reshape(-1),
                       batch["imu_valid"].reshape(-1))
        total = total + cfg.imu * imu
        out["imu"] = float(imu.detach())
        out["pose_translation"] = float(translation_pred.detach().norm(dim=-1).mean()) if S else 0.0
    out["loss"] = float(total.detach())
    return Objective(total, out, depth0)
