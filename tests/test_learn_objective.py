"""The assembled training objective: sources without a pose, LiDAR-only and ground-truth supervision."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from learn.config import LossConfig
from learn.data.batch import Batch
from learn.networks.base import disp_to_depth
from learn.training.objective import (
    Objective,
    ObjectiveResult,
    PoseInputs,
    ScaleInputs,
    lidar_term,
    photometric_term,
    smoothness_term,
    supervised_term,
)


def _batch(b: int = 2, h: int = 16, w: int = 24, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(b, 3, h, w, generator=g)
    sources = torch.stack([image.roll(1, dims=-1), image.roll(-1, dims=-1)], dim=1)
    sparse = torch.zeros(b, 1, h, w)
    sparse[:, :, 5, ::3] = 8.0
    K = torch.tensor([[20.0, 0, (w - 1) / 2], [0, 20.0, (h - 1) / 2], [0, 0, 1]]).expand(b, 3, 3)
    return Batch(image=image, image_aug=image, sources=sources, sources_aug=sources, sparse_depth=sparse, K=K.clone(),
                 pose_valid=torch.ones(b, 2, dtype=torch.bool), imu_translation=torch.ones(b, 2),
                 imu_valid=torch.ones(b, 2, dtype=torch.bool), frame=torch.arange(b), drive=torch.zeros(b),
                 flipped=torch.zeros(b, dtype=torch.bool))


def compute_objective(disps, depth_of, batch: Batch, T, valid, cfg: LossConfig, translation=None) -> ObjectiveResult:
    return Objective(cfg)(disps, depth_of, batch, PoseInputs(T, valid, translation))


def _depth(d):
    return disp_to_depth(d, 0.1, 100.0)


def _disps(b: int = 2, h: int = 16, w: int = 24, value: float = 0.3) -> list[torch.Tensor]:
    return [torch.full((b, 1, h // 2 ** s, w // 2 ** s), value) for s in range(4)]


def test_a_source_without_pose_never_counts() -> None:
    batch = _batch()
    T = torch.eye(4).expand(2, 2, 4, 4).clone()
    T[:, :, 0, 3] = 0.1
    cfg = LossConfig(lidar="none", smoothness=0.0, automask=False, scales=1)
    one_valid = torch.tensor([[True, False], [True, False]])
    ref = compute_objective(_disps(), _depth, batch, T, one_valid, cfg).loss
    garbage = replace(batch, sources=batch.sources.clone())
    garbage.sources[:, 1] = torch.rand_like(garbage.sources[:, 1])
    assert torch.allclose(compute_objective(_disps(), _depth, garbage, T, one_valid, cfg).loss, ref)
    only_first = replace(batch, sources=batch.sources[:, :1])
    alone = compute_objective(_disps(), _depth, only_first, T[:, :1], one_valid[:, :1], cfg).loss
    assert torch.allclose(alone, ref)
    none_valid = torch.zeros(2, 2, dtype=torch.bool)
    assert compute_objective(_disps(), _depth, batch, T, none_valid, cfg).loss == 0


def test_masked_lidar_term_is_the_mean_abs_depth_error_at_lidar_pixels() -> None:
    batch = _batch()
    cfg = LossConfig(photometric=False, lidar="masked", smoothness=0.0, scales=4)
    disps = _disps(value=0.3)
    obj = compute_objective(disps, _depth, batch, None, torch.zeros(2, 2, dtype=torch.bool), cfg)
    expected = (_depth(torch.tensor(0.3)) - 8.0).abs()
    assert torch.allclose(obj.loss, expected, rtol=1e-5)
    assert obj.read()["photometric"] == 0


def test_supervised_ground_truth_loss() -> None:
    batch = _batch()
    gt = torch.zeros(2, 1, 16, 24)
    gt[:, :, 10:, :] = 5.0
    batch.gt_train = gt
    cfg = LossConfig(supervised_gt=True, photometric=False, lidar="none", smoothness=0.0, scales=1)
    obj = compute_objective(_disps(value=0.5), _depth, batch, None, torch.zeros(2, 2, dtype=torch.bool), cfg)
    assert torch.allclose(obj.loss, (_depth(torch.tensor(0.5)) - 5.0).abs(), rtol=1e-5)


def test_imu_loss_joins_with_its_weight() -> None:
    batch = _batch()
    T = torch.eye(4).expand(2, 2, 4, 4).clone()
    valid = torch.ones(2, 2, dtype=torch.bool)
    cfg = LossConfig(lidar="none", smoothness=0.0, scales=1, imu=0.5)
    trans = torch.zeros(2, 2, 3)
    trans[..., 2] = 3.0                      # |t| = 3 m against an IMU magnitude of 1 m
    with_imu = compute_objective(_disps(), _depth, batch, T, valid, cfg, trans)
    without = compute_objective(_disps(), _depth, batch, T, valid, cfg.model_copy(update={"imu": 0.0}), trans)
    assert abs(with_imu.read()["imu"] - 2.0) < 1e-6
    assert torch.allclose(with_imu.loss - without.loss, torch.tensor(1.0))


def test_the_default_photometric_term_weighs_ssim_by_the_papers_alpha() -> None:
    """Identity poses on uniform images: the default config's photometric part is, by hand,
    0.85 (1 - SSIM) / 2 + 0.15 |I_t - I_s| (the paper's alpha, docs/training.md)."""
    from learn.losses.ssim import C1

    batch = _batch()
    batch = replace(batch, image=torch.full_like(batch.image, 0.2), sources=torch.full_like(batch.sources, 0.5))
    T = torch.eye(4).expand(2, 2, 4, 4).clone()
    cfg = LossConfig().model_copy(update={"lidar": "none", "smoothness": 0.0, "automask": False, "scales": 1})
    obj = compute_objective(_disps(), _depth, batch, T, torch.ones(2, 2, dtype=torch.bool), cfg)
    s = (2 * 0.2 * 0.5 + C1) / (0.04 + 0.25 + C1)  # variances and covariance of uniform images are 0
    assert obj.read()["photometric"] == pytest.approx(0.85 * (1 - s) / 2 + 0.15 * 0.3, rel=1e-5)  # float32


def test_photometric_objective_is_lowest_at_the_true_depth_with_cached_pnp_poses(synthetic_drive, pose_cache_of
                                                                                   ) -> None:
    """The whole chain (synthetic drive, PnP pose cache, dataset, warping, loss) rewards the true depth."""
    from learn.config import load_config
    from learn.data.batch import collate
    from learn.training.trainer import build_dataset, with_resolution

    root = synthetic_drive(frames=4, seed=5, width=320, height=96, lead_vehicles=0)
    cfg = with_resolution(load_config(None), 96, 320)
    ds = build_dataset(cfg, [root], pose_cache_of(root), train=False)
    batch = collate([ds[i] for i in range(len(ds))])
    assert batch.pose_valid.all()
    gt = torch.where(batch.gt_depth > 0, batch.gt_depth, torch.full_like(batch.gt_depth, 100.0))
    cfg_loss = LossConfig(lidar="none", smoothness=0.0, scales=1, automask=False)
    errors = {}
    for scale in (0.8, 0.9, 1.0, 1.1, 1.25):
        d = (gt * scale).clamp(0.1, 100.0)
        disp = (1 / d - 1 / 100.0) / (1 / 0.1 - 1 / 100.0)
        obj = compute_objective([disp], _depth, batch, batch.T, batch.pose_valid, cfg_loss)
        errors[scale] = obj.read()["photometric"]
    assert min(errors, key=errors.get) == 1.0
    # at 96x320 interpolation blurs the optimum: measured 0.041 at the true depth, 0.050 at x0.9, 0.054 at x1.1
    assert errors[1.0] < 0.9 * min(errors[0.9], errors[1.1])
    assert errors[0.8] > errors[0.9] and errors[1.25] > errors[1.1]


def test_the_objective_is_the_mean_over_scales_of_the_terms_its_config_names() -> None:
    assert Objective(LossConfig()).terms == [lidar_term, smoothness_term]
    assert Objective(LossConfig(lidar="none", smoothness=0.0)).terms == [photometric_term]
    assert Objective(LossConfig(supervised_gt=True, photometric=False, lidar="none")).terms == [supervised_term,
                                                                                                  smoothness_term]
    batch = _batch()
    T = torch.eye(4).expand(2, 2, 4, 4).clone()
    T[:, 0, 0, 3], T[:, 1, 2, 3] = 0.2, -0.3
    poses = PoseInputs(T, torch.tensor([[True, True], [True, False]]))
    cfg = LossConfig(lidar="hinted", scales=2, smoothness=1e-2, automask=False)
    g = torch.Generator().manual_seed(1)
    disps = [torch.rand(2, 1, 16 // 2 ** s, 24 // 2 ** s, generator=g) * 0.5 + 0.05 for s in range(4)]
    result = Objective(cfg)(disps, _depth, batch, poses)
    by_hand = []
    for s in range(2):
        depth = _depth(torch.nn.functional.interpolate(disps[s], size=(16, 24), mode="bilinear", align_corners=False))
        x = ScaleInputs(cfg, batch, poses, batch.sparse_depth, None, s, disps[s], depth)
        by_hand.append(lidar_term(x)[0] + smoothness_term(x)[0])
    torch.testing.assert_close(result.loss, (by_hand[0] + by_hand[1]) / 2)
    assert {"lidar", "photometric", "hint_fraction", "smoothness", "loss"} <= set(result.parts)
