"""Training on accumulated LiDAR targets (data.accumulate, loss.lidar_target accumulated) on a synthetic
drive with exact poses and exact depth: the targets hold the frame's own returns and more, the input
stays the frame's own, and the LiDAR term is zero at the true depth, larger at a wrong one, and reads
the targets' pixels only."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from api.cli.main import main
from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import DEFAULT_FILTERS, AccumulateParams
from learn.config import TARGET_FILTERS, ConfigError, load_config
from learn.data.dataset import DatasetConfig, DepthDataset
from learn.losses.lidar import masked_loss
from learn.training.runlog import read_metrics
from learn.training.trainer import dataset_config

SIZE = (96, 320)


def _sample(exact_cache, tmp_path, accumulate: bool):
    drive, cache = exact_cache
    cfg = DatasetConfig(height=SIZE[0], width=SIZE[1], flip_prob=0.0, jitter=None, cache_dir=str(tmp_path),
                        accumulate=AccumulateParams(Window(2, 2)) if accumulate else None)
    ds = DepthDataset([drive], cfg, samples=[(0, 3)], pose_cache=cache)
    return ds[0]


def test_accumulated_targets_hold_the_own_returns_and_more(exact_cache, tmp_path) -> None:
    s = _sample(exact_cache, tmp_path, True)
    plain = _sample(exact_cache, tmp_path / "plain", False)
    own, target = s.sparse_depth[0].numpy(), s.lidar_target[0].numpy()
    assert np.array_equal(own, plain.sparse_depth[0].numpy()) and plain.lidar_target is None
    assert (target > 0).sum() > 2 * (own > 0).sum()
    both = (own > 0) & (target > 0)
    assert both.sum() > 0.95 * (own > 0).sum()
    # The target keeps the nearest return of each pixel: the own one, or another frame's a little nearer.
    assert (target[both] <= own[both]).all()
    assert np.median(own[both] - target[both]) == 0 and np.percentile((own - target)[both] / own[both], 95) < 0.02
    # Made once: the frame cache holds the entry, and a second read gives the same map.
    assert list(tmp_path.glob("**/accumulated_*/0000000003.npz"))
    assert torch.equal(_sample(exact_cache, tmp_path, True).lidar_target, s.lidar_target)


def test_the_targets_lie_at_the_true_depth(exact_cache, tmp_path) -> None:
    drive, _ = exact_cache
    target = _sample(exact_cache, tmp_path, True).lidar_target[0].numpy()
    # The scene's depth cast through the training pixels' centres (the full-size map, nearest).
    gt = cv2.resize(drive.depth_gt(3), SIZE[::-1], interpolation=cv2.INTER_NEAREST)
    has = (target > 0) & (gt > 0)
    rel = np.abs(target[has] - gt[has]) / gt[has]
    # Off by a point's offset from its pixel's centre; the large errors are depth edges and the few
    # smeared points of the lead vehicles that the filters leave.
    assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.9


def test_the_accumulated_lidar_term_is_zero_at_the_targets_and_reads_only_their_pixels(exact_cache,
                                                                                        tmp_path) -> None:
    target = _sample(exact_cache, tmp_path, True).lidar_target[None]
    photo = torch.zeros_like(target)

    def lidar_term(depth: torch.Tensor) -> float:
        return float(masked_loss(depth, target, photo)[1]["lidar"])

    depth = torch.where(target > 0, target, torch.full_like(target, 20.0))
    assert lidar_term(depth) == 0.0
    mean_target = float(target[target > 0].mean())
    assert lidar_term(torch.where(target > 0, 1.1 * target, depth)) == pytest.approx(0.1 * mean_target, rel=1e-5)
    elsewhere = depth.clone()
    elsewhere[target == 0] = 3.0
    assert lidar_term(elsewhere) == 0.0


def test_the_config_asks_for_window_and_target_together(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"lidar_target accumulated and data\.accumulate"):
        load_config(None, ["loss.lidar_target=accumulated"])
    with pytest.raises(ConfigError, match=r"accumulate is \[P, F\]"):
        load_config(None, ["data.accumulate=[-1, 2]", "loss.lidar_target=accumulated"])
    cfg = load_config(None, ["data.accumulate=[5, 0]", "loss.lidar_target=accumulated"])
    assert cfg.data.accumulate == [5, 0]
    # The targets' default filters: the three measured best as targets, not the points' default (+ edge).
    assert dataset_config(cfg).accumulate == AccumulateParams(Window(5, 0), TARGET_FILTERS)
    assert set(DEFAULT_FILTERS) - set(TARGET_FILTERS) == {"edge"}
    # The ablation's knob: the filters the targets pass, by name, reaching the dataset (and its cache key).
    cfg = load_config(None, ["data.accumulate=[2, 2]", "loss.lidar_target=accumulated",
                             "data.accumulate_filters=[occlusion]"])
    assert dataset_config(cfg).accumulate.filters == ("occlusion",)
    assert dataset_config(cfg, train=False).accumulate is None      # validation reads the 64-beam scan
    with pytest.raises(ConfigError, match=r"data\.accumulate_filters"):
        load_config(None, ["data.accumulate_filters=[sharpness]"])


def test_a_run_on_accumulated_targets_supervises_more_pixels(tiny_drive, tmp_path) -> None:
    common = ["train", "--config", "configs/cpu_recipe.yaml", "--drive", str(tiny_drive), "--workers", "1",
              "--height", "64", "--width", "192", "--max-steps", "3", "--set", "data.batch_size=2",
              "--set", "run.log_every=1", "--set", "data.holdout_ring_prob=0"]
    assert main([*common, "--out", str(tmp_path / "plain"), "--set", "data.accumulate=null",
                 "--set", "loss.lidar_target=input"]) == 0
    assert main([*common, "--out", str(tmp_path / "acc"), "--set", "data.accumulate=[2, 2]"]) == 0
    plain, acc = read_metrics(tmp_path / "plain"), read_metrics(tmp_path / "acc")
    assert [r["step"] for r in acc] == [1, 2, 3]
    assert np.mean([r["train/lidar_fraction"] for r in acc]) > 1.5 * np.mean([r["train/lidar_fraction"] for r in plain])
    assert list((tmp_path / "acc").glob("frame_cache/**/accumulated_*/*.npz"))
