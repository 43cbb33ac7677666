"""CDR on hand-built masks: which masks are kept, R_k and CDR(tau) by hand, CSV and plot output."""

from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest

from learn.evaluation.cdr import (
    TAUS,
    CDRAccumulator,
    CDRParams,
    cdr_curve,
    format_cdr_table,
    frame_mask_ratios,
    is_approximately_convex,
    mask_ratios,
    plot_cdr,
    read_cdr_csv,
    write_cdr_csv,
)

H, W = 400, 1000  # central band: centroid column within 499.5 +- 100


def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pred, gt, instances) with eight hand-placed masks; GT 10 m everywhere unless noted."""
    inst = np.zeros((H, W), np.int32)
    gt = np.full((H, W), 10.0)
    pred = np.full((H, W), 10.0)
    inst[20:60, 480:520] = 1  # kept square; rows 20..25 without GT
    gt[20:25, 480:520] = 0.0
    pred[20:40, 480:520] = 15.0
    pred[40:60, 480:520] = 17.0
    inst[80:84, 498:502] = 2  # 16 px: too small
    inst[20:60, 100:140] = 3  # off-centre
    inst[100:250, 425:575] = 4  # ring: its 80 px hole survives the dilation
    inst[135:215, 460:540] = 0
    inst[270:390, 440:560] = 5  # C-shape open to the right
    inst[300:360, 490:560] = 0
    inst[60:90, 530:560] = 6  # kept shape but no GT
    gt[60:90, 530:560] = 0.0
    inst[20:50, 540:570] = 7  # kept, predicted 2.2x too far
    pred[20:50, 540:570] = 22.0
    inst[100:140, 405:420] = 8  # kept, predicted too near
    pred[100:140, 405:420] = 5.0
    return pred, gt, inst


def test_selection_and_ratios_by_hand():
    pred, gt, inst = scene()
    kept, stats = frame_mask_ratios(pred, gt, inst)
    assert [k.instance_id for k in kept] == [1, 7, 8]
    r1 = (15 * 40 * 0.5 + 20 * 40 * 0.7) / (35 * 40)
    assert kept[0].ratio == pytest.approx(r1) and kept[0].pixels == 35 * 40
    assert kept[1].ratio == pytest.approx(1.2) and kept[1].pixels == 900
    assert kept[2].ratio == pytest.approx(-0.5)
    assert (stats.masks, stats.too_small, stats.off_centre, stats.not_convex, stats.no_gt, stats.kept) == (
        8, 1, 1, 2, 1, 3)
    assert mask_ratios(pred, gt, inst) == kept
    curve = cdr_curve(kept)
    assert list(curve) == list(TAUS) and len(TAUS) == 10
    assert curve[0.5] == pytest.approx(2 / 3)
    assert curve[0.6] == pytest.approx(2 / 3)  # r1 = 0.614 > 0.6
    assert curve[0.7] == pytest.approx(1 / 3)
    assert curve[1.0] == pytest.approx(1 / 3)


def test_band_rule_uses_the_centroid():
    pred, gt = np.full((H, W), 10.0), np.full((H, W), 10.0)
    inst = np.zeros((H, W), np.int32)
    inst[10:30, 590:610] = 1  # centroid 599.5: on the band edge, kept
    inst[40:60, 592:612] = 2  # centroid 601.5: out
    assert [k.instance_id for k in mask_ratios(pred, gt, inst)] == [1]
    wide = mask_ratios(pred, gt, inst, CDRParams(band_fraction=0.3))
    assert [k.instance_id for k in wide] == [1, 2]


def test_convexity_rule():
    def canvas():
        return np.zeros((300, 300), np.uint8)

    for r in (3, 10, 40):
        m = canvas()
        cv2.circle(m, (150, 150), r, 1, -1)
        assert is_approximately_convex(m > 0), r
    m = canvas()
    cv2.ellipse(m, (150, 150), (80, 30), 17, 0, 360, 1, -1)
    assert is_approximately_convex(m > 0)
    m = canvas()
    m[100:160, 60:240] = 1
    m[:, 148:153] = 0  # a pole splits the car by 5 px: the dilation joins it again
    assert is_approximately_convex(m > 0)
    m[:, 120:180] = 0  # 60 px apart: two regions
    assert not is_approximately_convex(m > 0)
    assert not is_approximately_convex(canvas() > 0)


def test_accumulator_over_frames():
    pred, gt, inst = scene()
    acc = CDRAccumulator()
    acc.add(pred, gt, inst, key=("d", 0))
    acc.add(pred, gt, inst, key=("d", 1))
    assert acc.add(pred, gt, None) == []
    assert acc.frames == 2 and len(acc.records) == 6
    assert acc.records[3][0] == ("d", 1)
    assert (acc.stats.masks, acc.stats.kept, acc.stats.no_gt) == (16, 6, 2)
    assert acc.curve()[0.5] == pytest.approx(2 / 3)
    assert all(math.isnan(v) for v in CDRAccumulator().curve().values())
    wrong = re.escape(f"prediction {pred.shape}, ground truth {gt.shape} and instances {inst[:10].shape} must be")
    with pytest.raises(ValueError, match=wrong):
        acc.add(pred, gt, inst[:10])


def test_csv_round_trip_table_and_plot(tmp_path):
    curves = {"ours": cdr_curve([0.05, 0.3, 0.61, 2.0]), "baseline, camera only": cdr_curve([1 / 3, 0.9])}
    path = tmp_path / "cdr.csv"
    write_cdr_csv(path, curves)
    assert read_cdr_csv(path) == curves
    assert path.read_text().splitlines()[0] == "model,tau,cdr"
    table = format_cdr_table(curves)
    assert "CDR(0.5)" in table and "| ours | 75.00 %" in table
    pytest.importorskip("matplotlib")
    png = tmp_path / "cdr.png"
    plot_cdr(png, curves)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
