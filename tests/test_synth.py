"""Synthetic drives: exact ground truth that the real readers and projection agree with."""

from __future__ import annotations

import json

import numpy as np

from geoservice.depth.compare import compare_with_dense
from geoservice.geometry.projection import sparse_depth
from geoservice.geometry.se3 import invert, make_T, rotation_angle
from geoservice.kitti.drive import open_drive
from geoservice.kitti.scan import azimuth_deg
from geoservice.synth.writer import synthetic_ground_truth, write_synthetic_drive


def test_lidar_depth_equals_rendered_depth(synth_drive):
    """Every projected LiDAR point (all 64 beams) against the dense ground truth at its sub-pixel
    position: within 1 cm, except points at depth edges and points hidden from the camera, which are
    counted and bounded. None may be nearer than the ground truth on a smooth surface."""
    calib = synth_drive.calibration
    totals = dict(points=0, within_tol=0, edge=0, occluded=0, nearer=0)
    for f in synth_drive.frames:
        sd = sparse_depth(synth_drive.scan(f).xyz, calib.T_cam_velo, calib.K, calib.image_size)
        c = compare_with_dense(sd, synth_drive.depth_gt(f))
        for k in totals:
            totals[k] += c[k]
        smooth_err = np.abs(c["errors"][c["smooth"] & (np.abs(c["errors"]) <= 0.01)])
        assert np.median(smooth_err) < 0.002  # PNG quantisation is 1/256 m
    n = totals["points"]
    print(f"\nLiDAR vs ground truth: {totals}")
    assert n > 90000
    assert totals["nearer"] == 0
    assert totals["within_tol"] / n > 0.94
    assert totals["edge"] / n < 0.05
    assert totals["occluded"] / n < 0.02
    assert totals["within_tol"] + totals["edge"] + totals["occluded"] == n


def test_a_wrong_calibration_is_caught_by_the_same_check(synth_drive):
    calib = synth_drive.calibration
    shifted = make_T(np.eye(3), [0.0, 0.02, 0.0]) @ calib.T_cam_velo  # 2 cm error in the camera height
    sd = sparse_depth(synth_drive.scan(0).xyz, shifted, calib.K, calib.image_size)
    c = compare_with_dense(sd, synth_drive.depth_gt(0))
    assert c["nearer"] + c["occluded"] > 0.2 * c["points"]


def test_scans_hold_64_beams_in_kitti_order(synth_drive):
    scan = synth_drive.scan(2)
    assert scan.num_rings == 64
    el = [np.degrees(np.arctan2(scan.xyz[scan.rings == r, 2],
                                np.hypot(*scan.xyz[scan.rings == r, :2].T))).mean() for r in (0, 31, 32, 63)]
    assert el[0] > el[1] > el[2] > el[3]  # top beam first
    assert abs(el[0] - 2.0) < 0.01 and abs(el[3] + 24.33) < 0.01
    r5 = azimuth_deg(scan.xyz[scan.rings == 5])
    assert np.all(np.diff(r5) > 0)  # each beam one counter-clockwise sweep


def test_oxts_and_poses_agree_below_a_millimetre(synth_drive):
    calib = synth_drive.calibration
    from_oxts = synth_drive.oxts().camera_poses(calib.T_cam_imu)
    gt = synth_drive.ground_truth_poses()
    exact = synthetic_ground_truth(synth_drive.path)["T_world_cam"]
    for f in synth_drive.frames:
        a = invert(from_oxts[0]) @ from_oxts[f]
        b = invert(gt[0]) @ gt[f]
        c = invert(exact[0]) @ exact[f]
        assert np.linalg.norm(a[:3, 3] - c[:3, 3]) < 1e-3
        assert np.linalg.norm(b[:3, 3] - c[:3, 3]) < 1e-6
        assert np.degrees(rotation_angle(a[:3, :3].T @ c[:3, :3])) < 1e-4
    # velocities in the records agree with the poses: 10 m/s at 10 Hz
    assert np.allclose(synth_drive.oxts().field("vf"), 10.0, atol=0.05)


def test_lead_vehicles_move_with_the_ego_vehicle(synth_drive):
    first, last = synth_drive.frames[0], synth_drive.frames[-1]
    meta = json.loads((synth_drive.path / "synth.json").read_text())
    assert meta["lead_vehicle_ids"] == [1, 2]
    depth_of = []
    for f in (first, last):
        inst, gt = synth_drive.instances(f), synth_drive.depth_gt(f)
        assert (inst == 1).sum() > 2000
        depth_of.append(np.median(gt[inst == 1]))
    # a lead vehicle stays ~10 m ahead while the street passes by (the "infinite depth" trap)
    assert 7.0 < depth_of[0] < 12.0 and abs(depth_of[0] - depth_of[1]) < 0.15
    parked = np.unique(synth_drive.instances(first))
    assert any(i >= 101 for i in parked)


def test_deterministic_for_a_seed_and_scaled_intrinsics(tmp_path):
    a = write_synthetic_drive(tmp_path / "a", frames=2, seed=5, width=320, height=96, workers=1)
    b = write_synthetic_drive(tmp_path / "b", frames=2, seed=5, width=320, height=96, workers=2)
    c = write_synthetic_drive(tmp_path / "c", frames=2, seed=6, width=320, height=96, workers=1)
    for sub in ("image_02/data/0000000001.png", "velodyne_points/data/0000000001.bin",
                "proj_depth/groundtruth/image_02/0000000001.png", "oxts/data/0000000001.txt"):
        assert (a / sub).read_bytes() == (b / sub).read_bytes()
    assert (a / "image_02/data/0000000001.png").read_bytes() != (c / "image_02/data/0000000001.png").read_bytes()
    d = open_drive(a)
    assert d.calibration.image_size == (320, 96)
    assert d.image(0).shape == (96, 320, 3)
    np.testing.assert_allclose(d.calibration.K[0, 0], 721.5377 * 320 / 1242)
