"""Eigen metrics against hand-computed values, the averaging rule, and ground truth for a frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geoservice.errors import DataError
from geoservice.geometry.projection import sparse_depth
from learn.data.ground_truth import ground_truth_depth
from learn.evaluation.metrics import (
    MetricsAccumulator,
    compute_depth_metrics,
    crop_mask,
    format_metrics_table,
)


@pytest.fixture(scope="module")
def small_drive(synthetic_drive):
    from geoservice.kitti.drive import open_drive

    return open_drive(synthetic_drive(frames=2, seed=5, width=160, height=64))


def test_hand_computed_2x2():
    gt = np.array([[2.0, 4.0], [0.0, 10.0]])
    pred = np.array([[3.8, 4.0], [5.0, 15.0]])
    m = compute_depth_metrics(pred, gt, crop="none")
    assert m.valid_pixels == 3
    assert m.abs_rel == pytest.approx(1.4 / 3)
    assert m.sq_rel == pytest.approx((3.24 / 2 + 25 / 10) / 3)
    assert m.rmse == pytest.approx(math.sqrt(28.24 / 3))
    assert m.rmse_log == pytest.approx(math.sqrt((math.log(1.9) ** 2 + math.log(1.5) ** 2) / 3))
    assert (m.a1, m.a2, m.a3) == pytest.approx((1 / 3, 2 / 3, 1.0))
    assert m.scale_ratio == pytest.approx(1.0)


def test_valid_range_and_clamping():
    gt = np.array([[50.0, 85.0], [1e-4, 0.0]])  # 85 m is beyond the cap, 1e-4 below the floor
    pred = np.array([[100.0, 1.0], [1.0, 1.0]])
    m = compute_depth_metrics(pred, gt, crop="none")
    assert m.valid_pixels == 1
    assert m.abs_rel == pytest.approx(30.0 / 50.0)  # 100 m is clamped to 80 m
    m = compute_depth_metrics(pred, gt, crop="none", max_depth=90.0)
    assert m.valid_pixels == 2
    assert compute_depth_metrics(np.ones((2, 2)), np.zeros((2, 2)), crop="none") is None


def test_garg_crop_bounds_and_effect():
    mask = crop_mask((375, 1242))
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
    gt = np.full((10, 20), 10.0)
    pred = gt.copy()
    pred[0, 5] = 20.0  # above the crop: only seen without it
    assert compute_depth_metrics(pred, gt).abs_rel == 0.0
    assert compute_depth_metrics(pred, gt, crop="none").abs_rel == pytest.approx(1.0 / 200)
    with pytest.raises(ValueError, match=r"crop must be one of \('garg', 'none'\), not 'eigen'"):
        crop_mask((10, 20), "eigen")


def test_rescaling():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2.0, 60.0, (6, 8))
    pred = 3.0 * gt
    metric = compute_depth_metrics(pred, gt, crop="none")
    assert metric.scale_ratio == pytest.approx(3.0)
    assert metric.abs_rel == pytest.approx(np.mean(np.abs(gt - np.clip(pred, 1e-3, 80)) / gt))
    rescaled = compute_depth_metrics(pred, gt, crop="none", rescale=True)
    assert rescaled.scale_ratio == pytest.approx(3.0)  # reported before rescaling
    assert rescaled.abs_rel == pytest.approx(0.0, abs=1e-12)
    assert rescaled.a1 == 1.0


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"prediction \(2, 2\) and ground truth \(2, 3\) must be the same"):
        compute_depth_metrics(np.ones((2, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="prediction holds 4 NaN values on valid pixels"):
        compute_depth_metrics(np.full((2, 2), np.nan), np.ones((2, 2)), crop="none")
    with pytest.raises(ValueError, match=r"cannot rescale: median prediction is 0\.0"):
        compute_depth_metrics(np.zeros((2, 2)), np.ones((2, 2)), crop="none", rescale=True)


def test_accumulator_divides_by_valid_images():
    gt = np.full((2, 2), 10.0)
    acc = MetricsAccumulator(crop="none")
    acc.update(np.full((2, 2), 15.0), gt)  # abs_rel 0.5
    acc.update(np.stack([np.full((2, 2), 11.0), np.ones((2, 2))]),  # abs_rel 0.1, then no GT
               np.stack([gt, np.zeros((2, 2))]))
    s = acc.result()
    assert (s.count, s.skipped) == (2, 1)
    assert s.abs_rel == pytest.approx(0.3)  # (0.5 + 0.1) / 2, not / 3
    assert s.scale_ratio_median == pytest.approx(1.3)
    assert "| a |" in format_metrics_table({"a": s})
    empty = MetricsAccumulator().result()
    assert empty.count == 0 and math.isnan(empty.rmse)


def test_ground_truth_sources(small_drive):
    gt, src = ground_truth_depth(small_drive, 1)
    assert src == "improved" and gt.shape == (64, 160) and gt.dtype == np.float32
    scan_gt, src = ground_truth_depth(small_drive, 1, "velodyne")
    assert src == "velodyne" and scan_gt.shape == gt.shape
    c = small_drive.calibration
    expected = sparse_depth(small_drive.scan(1).xyz, c.T_cam_velo, c.K, c.image_size).depth
    np.testing.assert_array_equal(scan_gt, expected)
    # The synthetic PNG is exact: the scan agrees with it where both have depth.
    both = (scan_gt > 0) & (gt > 0) & (gt < 80)
    assert both.sum() > 50
    assert np.median(np.abs(scan_gt[both] - gt[both]) / gt[both]) < 0.02
    with pytest.raises(ValueError, match=r"source must be one of .*, not 'lidar'"):
        ground_truth_depth(small_drive, 1, "lidar")


def test_real_drive_falls_back_to_scan(real_drive):
    gt, src = ground_truth_depth(real_drive, 0)
    assert src == "velodyne" and gt.shape == (375, 1242)
    assert (gt > 0).sum() > 10000
    with pytest.raises(DataError, match="no improved ground-truth depth PNG for this frame"):
        ground_truth_depth(real_drive, 0, "improved")
